"""EXPERIMENTS.md from the cell JSONs (and the pilot's): every number in it is computed here
from those files; nothing is typed by hand.

Paired differences: Δ = variant − reference trained with the same seed; mean ± sample std
over the seeds done; "within noise" when |mean| < std. A comparison *counts* (the issue's
rule) only when the reference's training cells of every seed involved learned: in-domain
held-out EPE <= 1.0 px and < 5 % improvement over the last 30 % of the learning curve; a DAPE
comparison also needs pseudo labels that met the estimator bar (oracle arms excepted).
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from stepreg import engine

from . import plots
from .grid import (SET_TITLES, STEP_CHOICE, Cell, Settings, dape_arms, dape_cell, dape_cells,
                   dape_comparisons, estimator_settings, fmt_m, grid, pretrained_cell, train_cells)
from .scheduler import RESULTS, ROOT, load_results, write_text

REPORT = ROOT / "EXPERIMENTS.md"
PILOT = RESULTS / "pilot"
Res = Dict[str, Dict[str, Any]]
SETS = ("source", "photo_val", "target", "motorcycle")
SHORT = {"source": "in-domain", "photo_val": "held-out photos", "target": "target", "motorcycle": "Motorcycle"}
SET_COLUMNS = (("EPE", "px/epe"), ("ratio", "ratio"), (">3px %", "px/bad3"), ("EPE edge", "px/edge/epe"),
               ("EPE flat", "px/flat/epe"), ("EPE nocc", "px/nocc/epe"))
GLANCE = (("source", "px/epe"), ("target", "px/epe"), ("motorcycle", "px/epe"),
          ("source", "ratio"), ("target", "ratio"), ("motorcycle", "ratio"))
DAPE_COLUMNS = (("EPE", "px/epe"), ("ratio", "ratio"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe"),
                (">3px %", "px/bad3"), (">3px % edge", "px/edge/bad3"))


# --------------------------------------------------------------------------- numbers
def stats(values: Sequence[float]) -> Tuple[float, float, int]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), (float(v.std(ddof=1)) if v.size > 1 else float("nan")), int(v.size)


def ms(values: Sequence[float], digits: int = 3) -> str:
    if not values:
        return "pending"
    mean, std, n = stats(values)
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if n > 1 else f"{mean:.{digits}f} (1 seed)"


def flag(mean: float, std: float) -> str:
    if not np.isfinite(std):
        return "1 seed, spread unknown"
    if abs(mean) < std:
        return "within noise"
    return "lower error, beyond the spread" if mean < 0 else "higher error, beyond the spread"


def diff(pairs: Sequence[Tuple[float, float]], digits: int = 3) -> str:
    """Paired differences (variant − reference, same seed): mean ± std over seeds and a noise flag."""
    if not pairs:
        return "pending"
    mean, std, n = stats([a - b for a, b in pairs])
    if n < 2:
        return f"{mean:+.{digits}f} ({flag(mean, std)})"
    return f"{mean:+.{digits}f} ± {std:.{digits}f} ({flag(mean, std)})"


def get(rec: Dict[str, Any], dataset: str, key: str) -> Optional[float]:
    return rec.get("metrics", {}).get(dataset, {}).get(key)


def values(recs: Iterable[Dict[str, Any]], dataset: str, key: str) -> List[float]:
    return [v for v in (get(r, dataset, key) for r in recs) if v is not None]


def recs(res: Res, cells: Iterable[Cell]) -> List[Dict[str, Any]]:
    return [res[c.id] for c in cells if c.id in res]


def paired(res: Res, cells_a: Sequence[Cell], cells_b: Sequence[Cell], dataset: str, key: str):
    by_seed = {c.seed: res[c.id] for c in cells_b if c.id in res}
    out = []
    for c in cells_a:
        if c.id in res and c.seed in by_seed:
            a, b = get(res[c.id], dataset, key), get(by_seed[c.seed], dataset, key)
            if a is not None and b is not None:
                out.append((a, b))
    return out


def table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def learned(rec: Optional[Dict[str, Any]]) -> Optional[bool]:
    return None if rec is None else bool(rec.get("convergence", {}).get("learned"))


def counts(res: Res, refs: Sequence[Cell], seeds: Sequence[int], labels_ok: Optional[bool] = None) -> str:
    """"counts" / "does not count (why)" / "pending" for a comparison against ``refs``
    (training cells whose convergence decides) over ``seeds``."""
    ref = [res.get(c.id) for c in refs if c.seed in seeds]
    if not ref or any(r is None for r in ref):
        return "pending"
    why = []
    bad = [r["seed"] for r in ref if not learned(r)]
    if bad:
        why.append("reference not learned (seed " + ", ".join(map(str, bad)) + ")")
    if labels_ok is False:
        why.append("pseudo labels below the estimator bar")
    return "does not count: " + "; ".join(why) if why else "counts"


def _fmt_pr(q: Optional[Dict[str, Any]]) -> str:
    return "pending" if not q else f"P {q['precision']:.2f} / R {q['recall']:.2f} (F1 {q['f1']:.2f})"


# --------------------------------------------------------------------------- the pilot
def load_pilot(folder: Path = PILOT) -> Dict[str, Any]:
    out: Dict[str, Any] = {"curves": {}}
    if (folder / "timing.json").is_file():
        out["timing"] = json.loads((folder / "timing.json").read_text())
    for path in sorted(folder.glob("curve__*.json")):
        rec = json.loads(path.read_text())
        out["curves"][rec["objective"]] = rec
    # Logs of curve runs that never wrote their JSON (stopped early): what they printed is kept.
    out["logs"] = {path.stem[len("curve__"):]: path.read_text() for path in sorted((folder / "logs").glob("curve__*.log"))
                   if path.stem[len("curve__"):] not in out["curves"]}
    return out


_LOG_STEP = re.compile(r"step\s+(\d+)/\d+ .*?\| ([0-9.]+) s/step")


def logged_seconds(log: str) -> float:
    """Training seconds a curve run's log accounts for: each printed interval's steps x its s/step."""
    total, prev = 0.0, 0
    for m in _LOG_STEP.finditer(log):
        step, sps = int(m.group(1)), float(m.group(2))
        total += (step - prev) * sps
        prev = step
    return total


def timing_by_kind(pilot: Dict[str, Any], workers: int) -> Dict[str, Dict[str, float]]:
    """Per cell type: mean over the two side-by-side jobs of the median wall and CPU s/step."""
    rows = pilot.get("timing", {}).get("rows", [])
    return {r["kind"]: {"wall": float(np.mean(r["median_seconds_per_step"])),
                        "cpu": float(np.mean(r["median_cpu_seconds_per_step"])), "batch": r["batch_size"]}
            for r in rows if r["workers"] == workers}


def curve_at(curve: Sequence[Dict[str, Any]], step: int) -> Optional[Dict[str, Any]]:
    pts = [p for p in curve if p["step"] > 0]
    return min(pts, key=lambda p: abs(p["step"] - step)) if pts else None


def tail_improvement(curve: Sequence[Dict[str, Any]], end: int, tail: float = 0.3) -> Optional[float]:
    """Relative EPE drop of ``curve`` from ``(1 - tail) * end`` to ``end`` (curve points nearest)."""
    a, b = curve_at(curve, round((1 - tail) * end)), curve_at(curve, end)
    return None if a is None or b is None or a["epe"] <= 0 else (a["epe"] - b["epe"]) / a["epe"]


def pilot_numbers(pilot: Dict[str, Any], s: Settings) -> Dict[str, Any]:
    """The values the step-count choice quotes (see ``grid.STEP_CHOICE``)."""
    w = s.num_workers
    t = timing_by_kind(pilot, w)
    t_other = timing_by_kind(pilot, 1 - w) if w in (0, 1) else {}
    out: Dict[str, Any] = {"timing": t, "timing_other": t_other}
    for ob, rec in pilot.get("curves", {}).items():
        curve = rec["history"]["curve"]
        last = curve[-1]
        out[ob] = {"steps": rec["steps"], "final": last["epe"], "final_ratio": last.get("ratio"),
                   "best": min(p["epe"] for p in curve if p["step"] > 0),
                   "tail_full": tail_improvement(curve, rec["steps"]),
                   "at_grid": curve_at(curve, s.steps)["epe"] if curve_at(curve, s.steps) else None,
                   "tail_grid": tail_improvement(curve, s.steps)}
    return out


def pilot_cpu_hours(pilot: Dict[str, Any]) -> Optional[float]:
    """CPU-hours the pilot took: its long runs (one thread each) and its timing jobs (two per row)."""
    if not pilot.get("curves") and not pilot.get("logs"):
        return None
    hours = sum(rec["history"]["seconds"] for rec in pilot["curves"].values())
    hours += sum(logged_seconds(log) for log in pilot.get("logs", {}).values())
    for r in pilot.get("timing", {}).get("rows", []):
        hours += sum(r["mean_seconds_per_step"]) * r["steps"]
    return hours / 3600


def budget(s: Settings, pilot: Dict[str, Any]) -> Dict[str, float]:
    """CPU-hours the grid should take by the pilot's CPU s/step (training + DAPE; evaluation not included)."""
    t = timing_by_kind(pilot, s.num_workers)
    if not t:
        return {}
    cells = grid(s)
    hours = 0.0
    for c in cells:
        if c.kind == "train":  # ros costs what ros_dcb does (not timed separately)
            hours += s.steps * t.get(f"train_{c.objective}", t["train_ros_dcb"])["cpu"]
        elif c.estimator is not None:
            hours += s.estimator_steps * t["estimator"]["cpu"]
        else:  # a sparse-only arm costs what an edge arm does (not timed separately)
            hours += s.finetune_steps * t.get("finetune_sparse", t["finetune_edge"])["cpu"]
    return {"cells": len(cells), "cpu_hours": hours / 3600}


# --------------------------------------------------------------------------- sections
def header(s: Settings, res: Res, cells: Sequence[Cell], results: Path) -> List[str]:
    done = [c for c in cells if c.id in res]
    cpu = sum(res[c.id].get("cpu_seconds", res[c.id]["wall_seconds"]) for c in done) / 3600
    lines = [f"# Experiments v2{' (quick grid)' if s.name != 'full' else ''}: does stepwise regression generalise "
             "better, and does DAPE sharpen edges?", "",
             f"Generated by `python -m benchmarks.experiments --report` from the JSONs in `{_show(results)}/` "
             "(issue 12, item 5). A small-scale test of the paper's claims (SR-Stereo & DAPE, Xiao & Zhao, IEEE T-ITS "
             "2025) with a tiny RAFT-Stereo on procedural scenes on a 2-core CPU: not a reproduction of the paper's "
             "numbers. Every cell that ran is reported, including those where the method does not help. It "
             "replaces the previous grid, whose models never learned (old synthetic data).", ""]
    if s.name != "full":
        lines += [f"This is the `{s.name}` grid, a smoke test of the pipeline: its numbers say nothing about the "
                  "methods.", ""]
    if len(done) == len(cells):
        first = min(res[c.id]["started_utc"] for c in done)[:16].replace("T", " ")
        last = max(res[c.id]["finished_utc"] for c in done)[:16].replace("T", " ")
        lines += [f"**Status: complete, {len(cells)} cells, {cpu:.2f} CPU-hours** (cells started {first} "
                  f"and the last finished {last} UTC).", ""]
    else:
        lines += [f"**Status: {len(done)} of {len(cells)} cells done, {cpu:.2f} CPU-hours so far** (pending cells "
                  "and how to continue: section 'Cells'). Tables say 'pending' where a cell has not run and 'n/N' "
                  "for the seeds done.", ""]
    return lines


def rule_section(s: Settings, res: Res) -> List[str]:
    base = train_cells(s, "baseline", s.seeds)
    rows = []
    for c in base + train_cells(s, s.dape_objective, s.seeds):
        r = res.get(c.id)
        if r is None:
            rows.append([f"`{c.objective}` seed {c.seed}"] + ["pending"] * 6)
            continue
        cv = r["convergence"]
        ratio = get(r, "source", "ratio")
        rows.append([f"`{c.objective}` seed {c.seed}", f"{cv['final_epe']:.3f}",
                     "-" if ratio is None else f"{ratio:.3f}", "yes" if cv["epe_ok"] else "no",
                     f"{100 * cv['last_tail_improvement']:.1f} % (step {cv['from_step']} → {r['steps']})",
                     "yes" if cv["flat"] else "no", "**yes**" if cv["learned"] else "**no**"])
    done = [res[c.id] for c in base if c.id in res]
    verdict = ("pending" if not done else
               "every baseline learned: the comparisons count" if all(learned(r) for r in done) and len(done) == len(base)
               else "the baselines did not learn by the issue's rule, so **no comparison below counts**; they are "
                    "reported anyway, flagged 'does not count'")
    return ["## Does a comparison count? (the issue's rule)", "",
            f"A comparison counts only when its baseline has learned: in-domain held-out EPE <= 1.0 px and a learning "
            f"curve that improves by < 5 % over the last 30 % of its steps (curve: in-domain EPE on the "
            f"{s.eval_samples} in-domain evaluation scenes at {s.curve_points} points). The reference models "
            f"(baseline; ros_dcb, which DAPE starts from):", "",
            table(["cell", "in-domain EPE (px)", "ratio", "<= 1.0 px", "improvement over the last 30 %", "< 5 %",
                   "learned"], rows), "", f"Verdict: {verdict}.", ""]


def glance_section(s: Settings, res: Res) -> List[str]:
    base = train_cells(s, "baseline", s.seeds)
    rows = []
    if "generalisation" in s.experiments:
        for ob in s.objectives:
            if ob == "baseline":
                continue
            cells = train_cells(s, ob, s.seeds)
            rows.append([f"{ob} − baseline"] + [diff(paired(res, cells, base, d, k), 3 if k == "ratio" else 2)
                                                 for d, k in GLANCE] + [counts(res, base, s.seeds)])
    if "clip_range" in s.experiments:
        cb = train_cells(s, "baseline", s.clip_seeds)
        for m in s.clip_ms:
            cells = train_cells(s, s.dape_objective, s.clip_seeds, m)
            rows.append([f"ros_dcb m = {fmt_m(m)} ({6 * m:g} px per update) − baseline"]
                        + [diff(paired(res, cells, cb, d, k), 3 if k == "ratio" else 2) for d, k in GLANCE]
                        + [counts(res, cb, s.clip_seeds)])
    head = ["comparison (tiny RAFT-Stereo)", "Δ EPE in-domain", "Δ EPE target", "Δ EPE Motorcycle", "Δ ratio in-domain",
            "Δ ratio target", "Δ ratio Motorcycle", "counts?"]
    lines = ["## At a glance", "",
             "Δ = variant − baseline trained with the same seed (same initial weights and data order), mean ± sample "
             "std over seeds; negative = lower error. EPE in px; ratio = EPE / EPE of the best constant guess "
             "(below 1: the model knows more than the disparity distribution). In-domain = held-out source scenes, "
             "target = the designed synthetic target domain, Motorcycle = the real pair (zero-shot, a test set).", "",
             table(head, rows), ""]
    if "dape" in s.experiments:
        pre = [pretrained_cell(s, sd) for sd in s.dape_seeds]
        drows = []
        for arm, ref, text in dape_comparisons(s):
            a, b = dape_cells(s, arm), dape_cells(s, ref)
            ok = None if arm.startswith("oracle") else _labels_ok(s, res)
            drows.append([text] + [diff(paired(res, a, b, "target", k), 3 if k == "ratio" else 2)
                                   for k in ("px/epe", "px/edge/epe", "px/flat/epe", "ratio")]
                         + [diff(paired(res, a, b, "motorcycle", "px/epe"), 2), counts(res, pre, s.dape_seeds, ok)])
        lines += ["DAPE (fine-tuning on sparse target ground truth; reference = the same fine-tuning without the "
                  "edge-aware loss, same seed, sparse mask, data order and starting weights):", "",
                  table(["comparison", "Δ EPE target", "Δ EPE target edge", "Δ EPE target flat", "Δ ratio target",
                         "Δ EPE Motorcycle", "counts?"], drows), ""]
    return lines


def _labels_ok(s: Settings, res: Res) -> Optional[bool]:
    """Whether every seed's pseudo-label arms used labels that met the bar (None: no arm done)."""
    flags = [r["label_choice"]["meets_bar"] for r in recs(res, dape_cells(s, "sparse")) if "label_choice" in r]
    return None if not flags else all(flags)


def settings_section(s: Settings, res: Res, plot_dir: Path, rel: str) -> List[str]:
    rs = list(res.values())
    machines = sorted({f"{r['machine']['cpu']} ({r['machine']['cores']} cores, {r['machine']['threads']} torch "
                       f"thread), {r['machine']['platform']}" for r in rs})
    versions = sorted({f"torch {r['machine']['torch']}, numpy {r['machine']['numpy']}, Python {r['machine']['python']}"
                       for r in rs})
    lines = ["## What was run, and how the settings were chosen", "",
             "* Machine: " + ("; ".join(machines) or "(no cell yet)") + ". Two cells ran side by side "
             "(`--jobs 2`, one torch thread each), sharing the machine with other work at times.",
             "* Software: " + ("; ".join(versions) or "(no cell yet)") + "; the grid ran from a frozen worktree "
             "with a non-editable install.",
             f"* Model: `engine.prepare_model(\"{s.model}\", \"{s.preset}\", objective, m)` (RAFT-Stereo, tiny preset, "
             "random initial weights). IGEV-Stereo is not in this grid: its tiny preset costs more per step and "
             "starts from random weights here, and the budget does not clearly allow a second family (see the "
             "choice below).",
             "* Objectives: " + "; ".join(f"`{k}` = {v}" for k, v in engine.OBJECTIVES.items() if k in s.objectives)
             + ". `ros_dcb` with m ≠ 5 is the clip-range sweep (clip span 6 m px per update).",
             f"* Data: `engine.build_dataset(\"synthetic\")` ({s.crop[0]}x{s.crop[1]} windows of 256-wide virtual "
             f"scenes, photo textures), {s.train_samples} scenes per run so that no run repeats one; no "
             "augmentation. Evaluation (held-out seeds, split \"val\", the same for every cell): "
             + ", ".join(f"{SET_TITLES[k]}" for k in SETS[:3]) + f", {s.eval_samples} scenes each; "
             f"and the Motorcycle pair by the real-pair protocol (`engine.evaluate(model, [motorcycle()], iters="
             f"{s.valid_iters}, width={s.real_width})`: the model sees it at the training scene width, metrics at "
             "native resolution).",
             f"* Recipe (the recipe study's, fixed): batch {s.batch_size}, AdamW lr {s.lr:g}, OneCycleLR over steps + "
             f"{s.extra_steps} (`engine.build_optimizer(..., extra_steps={s.extra_steps})`), {s.train_iters} training "
             f"/ {s.valid_iters} evaluation updates, gradient clipping 1.0, BatchNorm frozen, fp32, "
             f"{s.num_workers} DataLoader worker(s) per job, every training run through `engine.fit`.",
             "* Regions: edge / flat = ground-truth pixels on / off Prewitt disparity edges (> 5 px); nocc = visible "
             "in both views.", ""]
    lines += pilot_section(s, plot_dir, rel)
    rows = [[k, f"`{v}`"] for k, v in _settings_dict(s).items()]
    lines += ["Every setting (`benchmarks/experiments/grid.py`, `Settings`; identical for every objective and arm):",
              "", table(["setting", "value"], rows), ""]
    return lines


def _settings_dict(s: Settings) -> Dict[str, Any]:
    from dataclasses import asdict

    return {k: v for k, v in asdict(s).items() if k not in ("name", "notes")}


def pilot_section(s: Settings, plot_dir: Path, rel: str) -> List[str]:
    pilot = load_pilot()
    lines = ["### The pilot (in-domain only) and the step counts", ""]
    if "timing" not in pilot and not pilot["curves"] and not pilot["logs"]:
        return lines + ["(the pilot has not run)", ""]
    if "timing" in pilot:
        tm = pilot["timing"]
        rows = []
        for r in tm["rows"]:
            rows.append([r["kind"], r["workers"], r["batch_size"],
                         " / ".join(f"{x:.3f}" for x in r["median_seconds_per_step"]),
                         " / ".join(f"{x:.3f}" for x in r["median_cpu_seconds_per_step"])])
        lines += [f"Step cost ({tm['measured_utc']}, `{tm['command']}`): each cell type ran {tm['rows'][0]['steps']} "
                  "steps in two processes at once; median seconds per step after 5 warm-up steps, wall and CPU "
                  "of the training process (a DataLoader worker's CPU is not in the CPU column), each job / the "
                  "other. `estimator`: DAPE's estimator pre-training on memoised predictions of the frozen model.",
                  "", table(["cell type", "DataLoader workers", "batch", "wall s/step (job 1 / job 2)",
                             "CPU s/step (job 1 / job 2)"], rows), ""]
    if pilot["curves"]:
        steps = sorted({p["step"] for rec in pilot["curves"].values() for p in rec["history"]["curve"]})
        rows = []
        for st in steps:
            row = [st]
            for ob in CURVE_ORDER:
                rec = pilot["curves"].get(ob)
                p = next((q for q in rec["history"]["curve"] if q["step"] == st), None) if rec else None
                row += ["-" if p is None else f"{p['epe']:.3f}", "-" if p is None else f"{p['ratio']:.3f}"]
            rows.append(row)
        head = ["step"] + [f"{ob} {x}" for ob in CURVE_ORDER for x in ("EPE", "ratio")]
        any_rec = next(iter(pilot["curves"].values()))
        lines += [f"Learning curves of the long pilot runs (seed 0, {any_rec['steps']} steps, the recipe above, "
                  f"OneCycleLR over {any_rec['steps']} + {s.extra_steps} steps; in-domain EPE on the "
                  f"{s.eval_samples} in-domain evaluation scenes; `{any_rec['command']}`):", "",
                  table(head, rows), ""]
        name = "pilot_curves.png"
        series = {ob: ([p["step"] for p in rec["history"]["curve"] if p["step"] > 0],
                       [p["epe"] for p in rec["history"]["curve"] if p["step"] > 0])
                  for ob, rec in pilot["curves"].items()}
        plots.line_plot(plot_dir / name, series, "pilot: in-domain EPE during a long run (seed 0)", "step",
                        "EPE (px, log)", log_y=True)
        lines += [f"![pilot learning curves]({rel}/{name})", ""]
    for ob, log in pilot["logs"].items():
        lines += [f"Log of the pilot's `{ob}` curve run (stopped before it wrote its JSON; "
                  f"`benchmarks/results/pilot/logs/curve__{ob}.log`):", "", "```", log.rstrip(), "```", ""]
    lines += ["**The choice** (written before any cell's cross-domain number existed; the figures in it are "
              "computed from the pilot's JSONs):", "", STEP_CHOICE.format(**choice_values(s, pilot)), ""]
    return lines


CURVE_ORDER = ("baseline", "ros_dcb")


def choice_values(s: Settings, pilot: Dict[str, Any]) -> Dict[str, Any]:
    """The named values ``grid.STEP_CHOICE`` quotes, computed from the pilot's JSONs."""
    n = pilot_numbers(pilot, s)
    t = n["timing"]
    b = budget(s, pilot)
    fmt = lambda x, d=3: "n/a" if x is None else f"{x:.{d}f}"  # noqa: E731
    pct = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
    out = {"steps": s.steps, "finetune_steps": s.finetune_steps, "estimator_steps": s.estimator_steps,
           "estimator_batch": s.estimator_batch, "workers": s.num_workers, "cells": b.get("cells", "n/a"),
           "cpu_hours": fmt(b.get("cpu_hours"), 1), "pilot_cpu_hours": fmt(pilot_cpu_hours(pilot), 1)}
    for kind, v in t.items():
        out[f"cpu_{kind}"], out[f"wall_{kind}"] = fmt(v["cpu"]), fmt(v["wall"])
    for kind, v in n["timing_other"].items():
        out[f"wall_other_{kind}"] = fmt(v["wall"])
    base_steps = n.get("baseline", {}).get("steps")
    out["pilot_over_grid"] = "n/a" if not base_steps else f"{base_steps / s.steps:.1f}"
    for ob in CURVE_ORDER:
        v = n.get(ob, {})
        out[f"{ob}_pilot_steps"] = v.get("steps", "n/a")
        out[f"{ob}_final"] = fmt(v.get("final"))
        out[f"{ob}_best"] = fmt(v.get("best"))
        out[f"{ob}_tail_full"] = pct(v.get("tail_full"))
        out[f"{ob}_at_grid"] = fmt(v.get("at_grid"))
        out[f"{ob}_tail_grid"] = pct(v.get("tail_grid"))
    return out


def generalisation_section(s: Settings, res: Res, plot_dir: Path, rel: str) -> List[str]:
    lines = ["## 1. Generalisation: baseline vs ROS vs ROS + DCB vs + SRU (tiny RAFT-Stereo)", "",
             f"{s.steps} steps each, seeds {', '.join(map(str, s.seeds))}; mean ± sample std over seeds. Errors in "
             "px / %; lower is better.", ""]
    for dataset in SETS:
        rows = []
        for ob in s.objectives:
            cells = train_cells(s, ob, s.seeds)
            rs = recs(res, cells)
            rows.append([ob, f"{len(rs)}/{len(cells)}"] + [ms(values(rs, dataset, k)) for _, k in SET_COLUMNS])
        lines += [f"### {SET_TITLES[dataset]}", "", table(["objective", "seeds"] + [c for c, _ in SET_COLUMNS], rows), ""]
    base = train_cells(s, "baseline", s.seeds)
    rows = []
    for ob in s.objectives:
        if ob == "baseline":
            continue
        cells = train_cells(s, ob, s.seeds)
        for dataset in SETS:
            rows.append([ob, SHORT[dataset]] + [diff(paired(res, cells, base, dataset, k)) for _, k in SET_COLUMNS])
    lines += ["### Paired differences vs baseline, every set and region", "",
              "Δ = objective − baseline, same seed; ± = sample std of the per-seed differences.", "",
              table(["objective", "set"] + [f"Δ {c}" for c, _ in SET_COLUMNS], rows), ""]
    lines += clip_fraction_table(s, res, [(ob, 5.0, s.seeds) for ob in s.objectives])
    lines += curve_plots(s, res, plot_dir, rel, {ob: train_cells(s, ob, s.seeds) for ob in s.objectives},
                         "generalisation")
    lines += region_plot(s, res, plot_dir, rel, {ob: train_cells(s, ob, s.seeds) for ob in s.objectives},
                         "generalisation", SETS)
    return lines


def clip_fraction_table(s: Settings, res: Res, rows_spec: Sequence[Tuple[str, float, Sequence[int]]]) -> List[str]:
    rows = []
    for ob, m, seeds in rows_spec:
        fr = [r["clip_fraction"]["per_update"] for r in recs(res, train_cells(s, ob, seeds, m))]
        cells = ["pending"] * s.train_iters if not fr else [f"{100 * v:.2f}" for v in np.mean(fr, axis=0)]
        rows.append([ob, fmt_m(m), f"{len(fr)}/{len(seeds)}"] + cells)
    return ["### How often the ROS target was clipped", "",
            "Per update of the training forward (trained model, the first "
            f"{s.clip_batch} in-domain evaluation scenes): % of valid pixels whose full-resolution ROS target is "
            "clipped, |gt − prev| > 6 m px (mean over seeds). For baseline it is what ROS *would* clip.", "",
            table(["objective", "m", "seeds"] + [f"update {k + 1}" for k in range(s.train_iters)], rows), ""]


def curve_plots(s: Settings, res: Res, plot_dir: Path, rel: str, groups: Dict[str, List[Cell]], name: str,
                key: str = "epe") -> List[str]:
    series = {}
    for label, cells in groups.items():
        curves = [r["history"]["curve"] for r in recs(res, cells)]
        if curves:
            n = min(len(c) for c in curves)
            series[label] = ([p["step"] for p in curves[0][1:n]],
                             list(np.mean([[p[key] for p in c[1:n]] for c in curves], axis=0)))
    if not series:
        return []
    fname = f"curves_{s.name}_{name}.png"
    plots.line_plot(plot_dir / fname, series, f"{name}: in-domain EPE during training (mean over seeds)", "step",
                    "EPE (px, log)", log_y=True)
    return [f"![learning curves, {name}]({rel}/{fname})", ""]


def region_plot(s: Settings, res: Res, plot_dir: Path, rel: str, groups: Dict[str, List[Cell]], name: str,
                datasets: Sequence[str]) -> List[str]:
    labels, bars = [], {}
    for dataset in datasets:
        for region, key in (("all", "px/epe"), ("edge", "px/edge/epe"), ("flat", "px/flat/epe")):
            labels.append(f"{SHORT[dataset][:10]} {region}")
            for label, cells in groups.items():
                v = values(recs(res, cells), dataset, key)
                mean, std, n = stats(v) if v else (float("nan"), float("nan"), 0)
                means, stds = bars.setdefault(label, ([], []))
                means.append(mean)
                stds.append(std if n > 1 else 0.0)
    if not any(np.isfinite(x) for b in bars.values() for x in b[0]):
        return []
    fname = f"regions_{s.name}_{name}.png"
    plots.bar_plot(plot_dir / fname, labels, bars, f"{name}: EPE per set and region (± std over seeds)", "EPE (px)")
    return [f"![per-region errors, {name}]({rel}/{fname})", ""]


def clip_section(s: Settings, res: Res, plot_dir: Path, rel: str) -> List[str]:
    lines = ["## 2. Clip range m (ros_dcb, tiny RAFT-Stereo)", "",
             f"Seeds {', '.join(map(str, s.clip_seeds))}; m = 5 is experiment 1's ros_dcb cell (the same run). Clip "
             "span 6 m px per update.", ""]
    rows = []
    for m in s.clip_ms:
        cells = train_cells(s, s.dape_objective, s.clip_seeds, m)
        rs = recs(res, cells)
        rows.append([fmt_m(m), f"{6 * m:g}", f"{len(rs)}/{len(cells)}"]
                    + [ms(values(rs, d, k)) for d, k in GLANCE])
    lines += [table(["m", "span (px)", "seeds", "EPE in-domain", "EPE target", "EPE Motorcycle", "ratio in-domain",
                     "ratio target", "ratio Motorcycle"], rows), ""]
    lines += clip_fraction_table(s, res, [(s.dape_objective, m, s.clip_seeds) for m in s.clip_ms])
    groups = {f"m={fmt_m(m)}": train_cells(s, s.dape_objective, s.clip_seeds, m) for m in s.clip_ms}
    lines += curve_plots(s, res, plot_dir, rel, groups, "clip_range")
    return lines


def dape_section(s: Settings, res: Res, plot_dir: Path, rel: str) -> List[str]:
    lines = ["## 3. DAPE: fine-tuning on sparse target ground truth, without and with the edge-aware loss", "",
             f"Per seed: the pre-trained model is that seed's ros_dcb m = 5 cell (no extra source training). DAPE's "
             f"edge estimator is pre-trained separately on the frozen model's predictions ({s.train_iters} updates) "
             f"of {s.estimator_scenes} source scenes it never saw ({s.estimator_steps} steps of `engine.fit`, batch "
             f"{s.estimator_batch}, lr {s.estimator_lr:g}; only the estimator's parameters in the optimizer), with the "
             "authors' loss (`edge_estimator_loss`, the reference) and with the class-weighted "
             "`edge_estimator_bce_loss`, whose `positive_share` is chosen on held-out **source** scenes "
             f"({s.estimator_select} of them, seed {s.share_seed}'s estimators: the candidate with the best F1 of "
             f"its labels at t = {s.label_t:g}) and then fixed for every seed. Pseudo labels = estimator edge "
             f">= {s.label_t:g}, written by `engine.label_dataset` for {s.dape_target_samples} target scenes and "
             f"scored by `engine.label_quality` against the ground truth's edges (Prewitt > 5). The bar: precision "
             f">= {s.label_bar[0]:g} and recall >= {s.label_bar[1]:g} on those target scenes. The arms use the "
             "authors' estimator's labels if they meet the bar, else the class-weighted one's (also when neither "
             "meets it: then the DAPE rows do not count).", ""]
    rows = []
    for sd in s.dape_seeds:
        for e in estimator_settings(s, sd):
            r = res.get(dape_cell(s, e, sd).id)
            share = "-" if r is None else ("-" if r["positive_share"] is None else f"{r['positive_share']:g}")
            tq = r["target_quality"] if r else None
            best = tq["best_f1"] if tq else None
            rows.append([sd, e[4:], share, _fmt_pr(r["source_quality"] if r else None), _fmt_pr(tq),
                         "pending" if not best else f"t = {best['t']:g}: P {best['precision']:.2f} / R "
                                                    f"{best['recall']:.2f}",
                         "pending" if not tq else ("yes" if tq["precision"] >= s.label_bar[0]
                                                   and tq["recall"] >= s.label_bar[1] else "no")])
    lines += ["### The edge estimator", "",
              table(["seed", "loss", "share", f"held-out source, t = {s.label_t:g}", f"target, t = {s.label_t:g}",
                     "target, best-F1 threshold", "meets the bar"], rows), ""]
    choices = [(sd, r["label_choice"]) for sd in s.dape_seeds
               for r in [res.get(dape_cell(s, "sparse", sd).id)] if r and "label_choice" in r]
    if choices:
        ch = choices[0][1]["share"]
        lines += [f"Share chosen: **{ch['share']:g}** ({ch['by']}; F1 per candidate: "
                  + ", ".join(f"{k}: {v:.3f}" for k, v in ch["f1"].items()) + ").", ""]
        lines += ["Labels used by the pseudo-label arms: " + "; ".join(
            f"seed {sd}: `{c['chosen'].split('__')[3]}`" + ("" if c["meets_bar"] else " (**below the bar**)")
            for sd, c in choices) + ".", ""]
    lines += [f"Fine-tuning: {s.finetune_steps} steps at lr {s.finetune_lr:g} (OneCycleLR over steps + "
              f"{s.extra_steps}), batch {s.batch_size}, low-resolution ROS term off (as the authors when fine-tuning), "
              f"on the {s.dape_target_samples} target scenes with their ground truth sparsified by "
              f"`stepreg.dape.sparsify` (label edge >= {s.sparsify_t:g} dropped, each other pixel kept with p = "
              f"{s.sparsify_keep:g}; one fixed mask per scene). The pseudo-label arms share one mask (from the "
              "chosen pseudo labels), data order and starting weights; 'edge t' adds `edge_aware_loss` (weight "
              f"{s.dape_edge_weight:g}) with background threshold t (label <= t supervised; t = 1: every pixel). "
              "The oracle arms use the ground truth's own soft edge map (`edge_target`) as the labels, for their "
              "mask and their edge-aware term: `oracle-t` vs `oracle-sparse` is DAPE with a perfect estimator. "
              f"'pretrained' = the ros_dcb cell itself. Evaluated on the {s.eval_samples} target evaluation scenes "
              "(dense ground truth) and the other sets.", ""]
    arms = ["pretrained"] + dape_arms(s)

    def arm_recs(arm: str):
        cells = [pretrained_cell(s, sd) for sd in s.dape_seeds] if arm == "pretrained" else dape_cells(s, arm)
        return cells, recs(res, cells)

    rows = []
    for arm in arms:
        cells, rs = arm_recs(arm)
        dens = [r["sparse_density"] for r in rs if "sparse_density" in r]
        rows.append([arm, f"{len(rs)}/{len(cells)}"] + [ms(values(rs, "target", k)) for _, k in DAPE_COLUMNS]
                    + [ms(values(rs, "source", "px/epe")), ms(values(rs, "motorcycle", "px/epe")),
                       ms(dens, 2) if dens else "-"])
    lines += ["### Target domain after fine-tuning", "",
              table(["arm", "seeds"] + [f"target {c}" for c, _ in DAPE_COLUMNS]
                    + ["in-domain EPE", "Motorcycle EPE", "GT density kept"], rows), ""]
    rows = []
    for arm, ref, _ in dape_comparisons(s):
        a, b = dape_cells(s, arm), dape_cells(s, ref)
        rows.append([arm, ref] + [diff(paired(res, a, b, "target", k)) for _, k in DAPE_COLUMNS]
                    + [diff(paired(res, a, b, "source", "px/epe")), diff(paired(res, a, b, "motorcycle", "px/epe"))])
    for arm in ("sparse", "oracle-sparse"):
        if arm in dape_arms(s):
            a = dape_cells(s, arm)
            b = [pretrained_cell(s, sd) for sd in s.dape_seeds]
            rows.append([arm, "pretrained"] + [diff(paired(res, a, b, "target", k)) for _, k in DAPE_COLUMNS]
                        + [diff(paired(res, a, b, "source", "px/epe")),
                           diff(paired(res, a, b, "motorcycle", "px/epe"))])
    lines += ["### Paired differences", "", "Δ = arm − reference arm, same seed.", "",
              table(["arm", "vs"] + [f"Δ target {c}" for c, _ in DAPE_COLUMNS] + ["Δ in-domain EPE",
                                                                                   "Δ Motorcycle EPE"], rows), ""]
    groups = {}
    for arm in arms:
        groups[arm] = arm_recs(arm)[0]
    lines += region_plot(s, res, plot_dir, rel, groups, "dape", ("target",))
    return lines


def failed_cells(s: Settings, res: Res) -> List[Cell]:
    """Training cells that ended worse than the best constant guess in-domain (ratio >= 1)."""
    return [c for c in grid(s) if c.kind == "train" and c.id in res
            and (get(res[c.id], "source", "ratio") or 0.0) >= 1.0]


def findings_section(s: Settings, res: Res) -> List[str]:
    """What the numbers show, sentence by sentence, generated from the same paired differences."""
    out = ["## What the results show, and what they do not", ""]
    base = train_cells(s, "baseline", s.seeds)
    done_base = recs(res, base)
    if done_base:
        epe = [r["convergence"]["final_epe"] for r in done_base]
        ok = all(learned(r) for r in done_base) and len(done_base) == len(base)
        out.append(f"* **Did the baselines learn?** In-domain EPE {ms(epe, 2)} px after {s.steps} steps "
                   + ("— the rule is met; the comparisons count." if ok else
                      "— the rule (<= 1.0 px, < 5 % over the last 30 %) is **not** met, so by the issue's rule none of "
                      "the comparisons counts; they describe models that are still far from converged."))
    failed = failed_cells(s, res)
    if failed:
        out.append(f"* **Some cells failed to train**: after {s.steps} steps their in-domain EPE is above the best "
                   "constant guess's (ratio >= 1): " + ", ".join(f"`{c.id}` ({get(res[c.id], 'source', 'ratio'):.2f})"
                                                                 for c in failed) + ".")
    dropped = sorted({c.seed for c in failed if c.objective == "baseline" and c.setting == "m5"})
    for ob in s.objectives:
        if ob == "baseline":
            continue
        cells = train_cells(s, ob, s.seeds)
        for label, seeds in (("", s.seeds), (" (post hoc, seeds whose baseline failed left out: "
                                             + ", ".join(map(str, dropped)) + ")", [x for x in s.seeds
                                                                                  if x not in dropped])):
            if label and not dropped:
                continue
            keep = [c for c in cells if c.seed in seeds]
            parts = []
            for d, k in GLANCE[:3]:
                pr = paired(res, keep, base, d, k)
                if pr:
                    mean, std, n = stats([a - b for a, b in pr])
                    parts.append(f"{SHORT[d]} {mean:+.2f} px ({flag(mean, std)})")
            if parts:
                out.append(f"* `{ob}` vs baseline (EPE){label}: " + "; ".join(parts) + ".")
    if "clip_range" in s.experiments:
        cb = train_cells(s, "baseline", s.clip_seeds)
        parts = []
        for m in s.clip_ms:
            pr = paired(res, train_cells(s, s.dape_objective, s.clip_seeds, m), cb, "target", "px/epe")
            if pr:
                mean, std, _ = stats([a - b for a, b in pr])
                parts.append(f"m = {fmt_m(m)}: {mean:+.2f} px ({flag(mean, std)})")
        if parts:
            out.append("* Clip range, target EPE vs baseline: " + "; ".join(parts) + ".")
    if "dape" in s.experiments:
        ests = [r for sd in s.dape_seeds for r in [res.get(dape_cell(s, "est-authors", sd).id)] if r]
        if ests:
            q = [r["target_quality"] for r in ests]
            out.append(f"* The authors' estimator loss on target scenes: precision "
                       f"{ms([x['precision'] for x in q], 2)}, recall {ms([x['recall'] for x in q], 2)} at "
                       f"t = {s.label_t:g}" + (" (meets the bar)" if all(x["precision"] >= s.label_bar[0] and
                                                                       x["recall"] >= s.label_bar[1] for x in q)
                                               else " (below the bar)") + ".")
        used = [(sd, r["label_choice"]) for sd in s.dape_seeds
                for r in [res.get(dape_cell(s, "sparse", sd).id)] if r and "label_choice" in r]
        for sd, ch in used:
            q = res.get(f"{ch['chosen']}", {}).get("target_quality")
            if q:
                out.append(f"* Pseudo labels used by the seed-{sd} arms (`{ch['chosen'].split('__')[3]}`): precision "
                           f"{q['precision']:.2f}, recall {q['recall']:.2f} on the target scenes"
                           + (" (meets the bar)." if ch["meets_bar"] else " (**below the bar**)."))
        for arm, ref, text in dape_comparisons(s):
            parts = []
            for key, name in (("px/epe", "all"), ("px/edge/epe", "edge"), ("px/flat/epe", "flat")):
                pr = paired(res, dape_cells(s, arm), dape_cells(s, ref), "target", key)
                if pr:
                    mean, std, _ = stats([a - b for a, b in pr])
                    parts.append(f"{name} {mean:+.3f} px ({flag(mean, std)})")
            if parts:
                out.append(f"* DAPE, {text}, target EPE: " + "; ".join(parts) + ".")
    out += ["",
            "What these numbers do not show: anything at the paper's scale (a 0.26 M-parameter model, minutes of "
            "training, 64x128 procedural scenes); a real target domain (the target is a designed shift of the same "
            f"renderer; Motorcycle is one real image, whose only uncertainty here is the spread over "
            f"{len(s.seeds)} training seeds); significance (with so few seeds 'beyond the spread' is a plain flag, "
            "not a test).", ""]
    return out


def cells_section(s: Settings, res: Res, results: Path, cells: Sequence[Cell]) -> List[str]:
    done = [c for c in cells if c.id in res]
    pending = [c for c in cells if c.id not in res]
    wall = sum(res[c.id]["wall_seconds"] for c in done)
    cpu = sum(res[c.id].get("cpu_seconds", 0.0) for c in done)
    lines = [f"## Cells ({len(done)} of {len(cells)} done; {wall / 3600:.2f} h of cell wall time, {cpu / 3600:.2f} "
             "CPU-hours)", ""]
    flag_ = " --quick" if s.name == "quick" else ""
    if pending:
        lines += [f"**Pending ({len(pending)})**: " + ", ".join(f"`{c.id}`" for c in pending), "",
                  f"Continue with `OMP_NUM_THREADS=1 python -m benchmarks.experiments{flag_} --jobs 2` (finished "
                  "cells are skipped; `--list` shows the grid). For long runs use a frozen worktree with a "
                  "non-editable install and start it as `python benchmarks/experiments --jobs 2` there (see "
                  "`benchmarks/experiments/__main__.py`).", ""]
    rows = []
    for c in done:
        r = res[c.id]
        h = r.get("history", {})
        cv = r.get("convergence")
        rows.append([f"`{c.id}`", r.get("steps", ""), f"{r['wall_seconds']:.0f}", f"{r.get('cpu_seconds', 0):.0f}",
                     f"{h.get('seconds_per_step', float('nan')):.3f}",
                     "-" if not cv else f"{cv['from_epe']:.2f} → {cv['final_epe']:.2f}",
                     "-" if not cv else ("yes" if cv["learned"] else "no"), r.get("started_utc", ""),
                     f"`{r.get('command', '')}`"])
    if rows:
        lines += ["'in-domain EPE 70 % → end': the learning curve at the point nearest 70 % of the steps and at "
                  "the end.", "",
                  table(["cell", "steps", "wall s", "CPU s", "s/step", "in-domain EPE 70 % → end", "learned",
                         "started (UTC)", "command"], rows), "",
                  f"Each cell's JSON (`{_show(results)}/<cell>.json`) holds its settings, machine, command, learning "
                  "curve, training-loss windows, every metric of the four sets (`px/...` pixel-weighted, `img/...` "
                  "per-image means; regions all / nocc / edge / flat), clip fractions, the convergence check and "
                  "the `reproduce` command of that cell.", ""]
    if s.name == "full":
        lines += ["## Quick grid", "", "`python -m benchmarks.experiments --quick` (a smoke test of the pipeline, "
                  "under ~4 minutes) writes its JSONs and report to `benchmarks/results/quick/`, which is not "
                  "committed and never mixes with the full grid.", ""]
    return lines


def _show(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def report_text(s: Settings, results: Path, target: Path) -> str:
    res = load_results(results)
    cells = grid(s)
    plot_dir = results / "plots"
    rel = os.path.relpath(plot_dir, target.parent)
    lines = header(s, res, cells, results)
    lines += rule_section(s, res) + glance_section(s, res) + findings_section(s, res)
    lines += settings_section(s, res, plot_dir, rel)
    if "generalisation" in s.experiments:
        lines += generalisation_section(s, res, plot_dir, rel)
    if "clip_range" in s.experiments:
        lines += clip_section(s, res, plot_dir, rel)
    if "dape" in s.experiments:
        lines += dape_section(s, res, plot_dir, rel)
    lines += cells_section(s, res, results, cells)
    return "\n".join(lines).rstrip() + "\n"


def write_report(s: Settings, results: Path, target: Optional[Path] = None) -> Path:
    """The report of grid ``s`` from the JSONs in ``results``: EXPERIMENTS.md at the repository
    root for the full grid in ``benchmarks/results``, else ``results/EXPERIMENTS.md``."""
    if target is None:
        target = REPORT if (s.name == "full" and results.resolve() == RESULTS.resolve()) else results / "EXPERIMENTS.md"
    write_text(target, report_text(s, results, target))
    return target
