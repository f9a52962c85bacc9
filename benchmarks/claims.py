"""The past comparisons at their true strength (issue 19, part 1), recomputed from the files in
``benchmarks/results/``: paired 95 % t intervals, two-sided p-values and Holm's adjustment
within each family, the selection caveat, the increments (DCB over ROS, SRU over ROS + DCB),
what each arm contained, and the mismatches the audit found. Writes ``benchmarks/results/CLAIMS.md``.

    python benchmarks/claims.py            # rewrite benchmarks/results/CLAIMS.md
    python benchmarks/claims.py --check    # exit 1 if the file differs from what the JSONs give

Sources: the objectives study (360 steps, five seeds: ``benchmarks/results/objectives/*`` and
the ros_dcb runs of the warm-up study ``benchmarks/results/recipe/s?_2e3_w25``), the warm-up /
learning-rate study (``benchmarks/results/recipe/*``) and the v2 grid (``train__*`` and
``dape__*`` JSONs, 600 steps, three seeds).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

if not __package__:  # run as a path: make "benchmarks" importable, after site-packages
    sys.path.append(str(Path(__file__).resolve().parents[1]))

from benchmarks.experiments.tables import table  # noqa: E402
from benchmarks.v3.stats import holm, paired_t  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
OUT = RESULTS / "CLAIMS.md"
SETS = ("in_domain", "photo_val", "target")
GRID_SETS = ("source", "target", "motorcycle")
TITLES = {"in_domain": "in-domain", "photo_val": "held-out photos", "target": "shifted domain", "source": "in-domain",
          "motorcycle": "Motorcycle"}


# --------------------------------------------------------------------------- reading
def recipe_runs(results: Path = RESULTS) -> Dict[Tuple[str, float, float, int], Dict[int, Dict[str, Any]]]:
    """``(objective, lr, warmup, seed) -> {step: log line}`` of every finished benchmarks/recipe.py run
    (its args.json and log.jsonl) under ``recipe/`` and ``objectives/``."""
    out = {}
    for folder in sorted(list((results / "recipe").glob("*")) + list((results / "objectives").glob("*"))):
        args_path, log_path = folder / "args.json", folder / "log.jsonl"
        if not (args_path.is_file() and log_path.is_file()):
            continue
        args = json.loads(args_path.read_text())
        lines = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
        if not lines or lines[-1]["step"] != args["steps"]:
            continue
        out[(args["objective"], float(args["lr"]), float(args["warmup"]), int(args["seed"]))] = {
            ln["step"]: ln for ln in lines}
    return out


def grid_cells(results: Path = RESULTS) -> Dict[str, Dict[str, Any]]:
    out = {}
    for path in sorted(results.glob("*.json")):
        rec = json.loads(path.read_text())
        if isinstance(rec, dict) and "cell" in rec:
            out[rec["cell"]] = rec
    return out


# --------------------------------------------------------------------------- tests
def test(name: str, rows: Sequence[Tuple[int, float, float]]) -> Dict[str, Any]:
    return {"name": name, "rows": list(rows), "stat": paired_t([a for _, a, _ in rows], [b for _, _, b in rows])}


def with_holm(tests: List[Dict[str, Any]]) -> List[Dict[str, Any]]:
    for t, p in zip(tests, holm([t["stat"]["p"] for t in tests])):
        t["holm"] = p
    return tests


def rows_of(tests: Sequence[Dict[str, Any]], digits: int = 3) -> List[List[str]]:
    out = []
    for t in tests:
        s = t["stat"]
        ci = f"[{s['lo']:+.{digits}f}, {s['hi']:+.{digits}f}]" if s["lo"] is not None else "–"
        holm_p = t.get("holm")
        out.append([t["name"], str(s["n"]), f"{s['mean']:+.{digits}f} ± {s['std']:.{digits}f}", ci,
                    f"{s['p']:.3f}" if s["p"] is not None else "–",
                    f"{holm_p:.3f}" if holm_p is not None else "–",
                    "yes" if holm_p is not None and holm_p < 0.05 else "no"])
    return out


HEAD = ["comparison (variant − reference, same seed)", "seeds", "mean ± std", "95 % t interval", "p",
        "Holm p", "survives Holm (0.05)"]


def family_table(tests: List[Dict[str, Any]], digits: int = 3) -> str:
    return table(HEAD, rows_of(with_holm(tests), digits))


# --------------------------------------------------------------------------- the objectives study (360 steps)
def recipe_pairs(runs, a: Tuple[str, float, float], b: Tuple[str, float, float], step: int, dataset: str,
                 seeds: Sequence[int] = range(5)) -> List[Tuple[int, float, float]]:
    out = []
    for seed in seeds:
        ra, rb = runs.get((*a, seed)), runs.get((*b, seed))
        if ra and rb and step in ra and step in rb:
            out.append((seed, ra[step][dataset]["ratio"], rb[step][dataset]["ratio"]))
    return out


BASE = ("baseline", 2e-3, 0.25)
ROS = ("ros", 2e-3, 0.25)
ROS_DCB = ("ros_dcb", 2e-3, 0.25)
SRU = ("sru", 2e-3, 0.25)


def objectives_families(runs) -> Dict[str, List[Dict[str, Any]]]:
    """The nine tests of the v2 objectives study, and the increments it never reported."""
    nine = [test(f"{a[0]} − baseline, {TITLES[ds]} ratio", recipe_pairs(runs, a, BASE, 360, ds))
            for a in (ROS_DCB, ROS, SRU) for ds in SETS]
    increments = [test(f"{name}, {TITLES[ds]} ratio", recipe_pairs(runs, a, b, 360, ds))
                  for name, a, b in (("DCB over ROS: ros_dcb − ros", ROS_DCB, ROS),
                                     ("SRU over ROS + DCB: sru − ros_dcb", SRU, ROS_DCB)) for ds in SETS]
    return {"nine": nine, "increments": increments}


def descriptive_objectives(runs) -> Dict[str, Any]:
    """The selection caveat, the gap over training, the relative gains, the warm-up study's spread."""
    out: Dict[str, Any] = {}
    for w in (0.1, 0.25, 0.5):
        out[f"w{w:g}"] = {ds: paired_t(*zip(*[(a, b) for _, a, b in recipe_pairs(runs, ("ros_dcb", 2e-3, w), BASE,
                                                                                  360, ds)]))
                          for ds in ("in_domain", "target")}
    out["by_step"] = {step: {ds: paired_t(*zip(*[(a, b) for _, a, b in recipe_pairs(runs, ROS_DCB, BASE, step, ds)]))
                             for ds in ("in_domain", "target")} for step in (180, 360)}
    rel = {}
    for ds in SETS:
        rows = recipe_pairs(runs, ROS_DCB, BASE, 360, ds)
        rel[ds] = 100 * np.mean([a - b for _, a, b in rows]) / np.mean([b for _, _, b in rows])
    out["relative"] = rel
    spreads = {}
    for (obj, lr, w, seed), log in runs.items():
        if obj == "ros_dcb":
            spreads.setdefault((lr, w), []).append(log[max(log)]["in_domain"]["ratio"])
    five = {k: float(np.std(v, ddof=1)) for k, v in spreads.items() if len(v) == 5}
    failing = {k: s for k, s in five.items() if any(x >= 1 for x in spreads[k])}
    ok = [s for k, s in five.items() if k not in failing]
    out["std_range"] = (min(ok), max(ok), failing)
    return out


# --------------------------------------------------------------------------- the v2 grid (600 steps)
def grid_pairs(cells, variant: str, reference: str, dataset: str, key: str = "px/epe",
               seeds: Sequence[int] = (0, 1, 2)) -> List[Tuple[int, float, float]]:
    out = []
    for seed in seeds:
        a, b = cells.get(f"{variant}__seed{seed}"), cells.get(f"{reference}__seed{seed}")
        if a and b:
            out.append((seed, a["metrics"][dataset][key], b["metrics"][dataset][key]))
    return out


T = "train__raft_stereo__{}__m{}"
DAPE = "dape__raft_stereo__ros_dcb__{}"


def grid_families(cells) -> Dict[str, List[Dict[str, Any]]]:
    base = T.format("baseline", 5)
    objectives = [test(f"{ob} − baseline, {TITLES[ds]} EPE (px)", grid_pairs(cells, T.format(ob, 5), base, ds))
                  for ob in ("ros_dcb", "ros", "sru") for ds in GRID_SETS]
    increments = [test(f"{name}, {TITLES[ds]} EPE (px)", grid_pairs(cells, T.format(a, 5), T.format(b, 5), ds))
                  for name, a, b in (("DCB over ROS: ros_dcb − ros", "ros_dcb", "ros"),
                                     ("SRU over ROS + DCB: sru − ros_dcb", "sru", "ros_dcb")) for ds in GRID_SETS]
    clip = [test(f"ros_dcb m = {m} − baseline, {TITLES[ds]} EPE (px)",
                 grid_pairs(cells, T.format("ros_dcb", m), base, ds, seeds=(0, 1)))
            for m in (1, 2, 3) for ds in GRID_SETS]
    dape = [test(f"{name}, shifted-domain EPE (px){region_title}",
                 grid_pairs(cells, DAPE.format(a), DAPE.format(b), "target", f"px/{region}epe"))
            for name, a, b in (("edge-aware t = 0.25 − sparse only", "edge-t0.25", "sparse"),
                               ("edge-aware t = 0.5 − sparse only", "edge-t0.5", "sparse"),
                               ("edge-aware t = 1 − sparse only", "edge-t1", "sparse"),
                               ("oracle edges t = 0.25 − oracle sparse", "oracle-t0.25", "oracle-sparse"))
            for region, region_title in (("", ""), ("edge/", ", edge pixels"), ("flat/", ", flat pixels"))]
    return {"objectives": objectives, "increments": increments, "clip": clip, "dape": dape}


def dape_labels(cells) -> List[List[str]]:
    rows = []
    for seed in (0, 1, 2):
        choice = cells[DAPE.format(f"sparse__seed{seed}")]["label_choice"]
        est = cells[choice["chosen"]]["target_quality"]
        pre = cells[f"{T.format('ros_dcb', 5)}__seed{seed}"]["metrics"]
        rows.append([str(seed), choice["chosen"].split("__")[3], f"{est['precision']:.2f}", f"{est['recall']:.2f}",
                     "yes" if choice["meets_bar"] else "no", f"{pre['source']['ratio']:.2f}",
                     f"{pre['target']['ratio']:.2f}"])
    return rows


# --------------------------------------------------------------------------- the document
def build(results: Path = RESULTS) -> str:
    runs, cells = recipe_runs(results), grid_cells(results)
    of, desc = objectives_families(runs), descriptive_objectives(runs)
    gf = grid_families(cells)
    lo, hi, failing = desc["std_range"]
    fail_text = "; ".join(f"lr {k[0]:g}, warm-up {k[1]:g}: {v:.3f}" for k, v in failing.items())

    def ci(t):
        return f"{t['mean']:+.3f} ± {t['std']:.3f} (95 % interval [{t['lo']:+.3f}, {t['hi']:+.3f}], p = {t['p']:.3f})"

    nine = with_holm(of["nine"])
    survivors = sum(1 for t in nine if t["holm"] < 0.05)
    lines = [
        "# The past comparisons at their true strength (generated)", "",
        "Generated by `python benchmarks/claims.py` from `benchmarks/results/` (issue 19, part 1); do not edit by "
        "hand. Δ = variant − reference trained with the same seed; negative = lower error. Every interval is a "
        "paired 95 % Student-t interval, every p two-sided; Holm's adjustment is applied within each table (one "
        "family). \"Beyond the spread\" (|mean| > std), the wording the earlier documents used, is a paired "
        "t > √n: p < 0.09 at five seeds, p < 0.18 at three — a flag, not a test.", "",
        "## The objectives study (360 steps, five seeds, lr 2e-3, warm-up 0.25; ratio = EPE / best-constant EPE)", "",
        "What each arm contained (tiny RAFT-Stereo, m = 5): `baseline` = L1 to the ground truth, normalized "
        "sequence weights, no low-resolution term; `ros` = the paper's preset with DCB off: ROS targets **and** "
        "the power sequence weights **and** the low-resolution clip term (three changes from the baseline, not "
        "\"ROS alone\"); `ros_dcb` = `ros` + DCB's clip-balanced weights; `sru` = `ros_dcb` + the Stepwise "
        "Regression Unit. So ros_dcb − ros isolates DCB, and sru − ros_dcb isolates the SRU; ROS alone was never "
        "run (the v3 study's `ros_target` arm is it).", "",
        "### The nine tests as reported (each variant − baseline)", "", family_table(nine), "",
        f"{survivors} of the nine survive Holm's correction.", "",
        "### The increments (never reported before)", "", family_table(of["increments"]), "",
        "### Caveats the numbers carry", "",
        f"* **Selection**: the five ros_dcb runs are the warm-up study's, the runs that chose warm-up 0.25 (the "
        f"same seeds and the same 32 evaluation scenes); the baseline ran at that one setting. The same comparison "
        f"with ros_dcb at warm-up 0.1: in-domain {ci(desc['w0.1']['in_domain'])}; at warm-up 0.5: in-domain "
        f"{ci(desc['w0.5']['in_domain'])}; at the chosen 0.25: {ci(desc['w0.25']['in_domain'])}.",
        f"* **The gap shrinks with training**: ros_dcb − baseline in-domain {desc['by_step'][180]['in_domain']['mean']:+.3f} "
        f"at step 180 → {desc['by_step'][360]['in_domain']['mean']:+.3f} at 360; shifted domain "
        f"{desc['by_step'][180]['target']['mean']:+.3f} → {desc['by_step'][360]['target']['mean']:+.3f}. "
        "\"Learns faster early\" fits better than \"generalises better\".",
        f"* **The pattern is the paper's reversed**: the relative gain is larger in-domain "
        f"({desc['relative']['in_domain']:+.1f} %) than on the shifted domain ({desc['relative']['target']:+.1f} %; "
        f"held-out photos {desc['relative']['photo_val']:+.1f} %); the paper's RAFT-Stereo rows gain −14 % on "
        "SceneFlow and −19 % / −20 % cross-domain.",
        "* **Convergence**: the project's rule (a baseline must reach in-domain EPE ≤ 1 px with a flat learning "
        "curve before a comparison counts) was met by no run of any study: after 360 steps the in-domain EPE is "
        "~6 px.",
        f"* **Seed spread of the warm-up study** (in-domain ratio, sample std over five seeds per setting): "
        f"{lo:.3f}–{hi:.3f} for the settings that trained ({fail_text} for the setting with a failed seed).", "",
        "## The v2 grid (600 steps, three seeds, warm-up 0.01; EPE in px)", "",
        "Seed 1 failed to train under every objective (upstream's 1 % warm-up), which dominates every spread. No "
        "baseline met the convergence rule (in-domain EPE 6.9 / 15.6 / 7.0 px).", "",
        "### Objectives against the baseline", "", family_table(gf["objectives"], 2), "",
        "The SRU's earlier reading (\"the one consistent gain\") compares SRU + ROS + DCB with the baseline over "
        "three seeds, one pair of which is two failed models; its own increment is below.", "",
        "### The increments", "", family_table(gf["increments"], 2), "",
        "### The clip range m (the paper's Table IV; two seeds, so one degree of freedom)", "",
        family_table(gf["clip"], 2), "",
        "### DAPE: fine-tuning with the edge-aware loss (the paper's Tables VII–X)", "", family_table(gf["dape"], 3), "",
        "Which pseudo labels each seed's arms used, and the stereo model the estimator ran on:", "",
        table(["seed", "estimator", "precision", "recall", "meets the 0.6 / 0.6 bar", "stereo model in-domain ratio",
               "shifted-domain ratio"], dape_labels(cells)), "",
        "* The only estimator that met the bar ran on seed 1's stereo model, which had failed to train (ratio "
        "above 1: worse than a constant guess), so its edge signal may come from the RGB image rather than the "
        "disparity (the v3 study's RGB-only estimator arm tests this).",
        "* The edge-aware loss lowered the error about as much on flat pixels as on edges, and t = 1 (every pixel "
        "counts as background) did as well as t = 0.25. The paper's own RAFT-Stereo rows are best at t = 1, so "
        "this does not contradict it; it does not show the edge-focused mechanism either.", "",
    ]
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description="Recompute the past comparisons (CLAIMS.md).")
    p.add_argument("--check", action="store_true", help="exit 1 if CLAIMS.md differs from the JSONs' numbers")
    args = p.parse_args(argv)
    text = build()
    if args.check:
        same = OUT.exists() and OUT.read_text() == text
        print("CLAIMS.md is up to date" if same else "CLAIMS.md differs: run python benchmarks/claims.py")
        return 0 if same else 1
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
