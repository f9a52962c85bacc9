"""``REPORT.md`` of the v3 study, built from the result JSONs alone (``python benchmarks/study_v3.py
report``): status and what is not finished, the amendments to PLAN.md, the tuning and its
selection, the primary endpoint and the decision by PLAN.md's rule, the secondary families with
Holm-adjusted p-values, per-seed tables, learning curves (a PNG when Pillow is installed, else a
table) and what the outcome means for a user. Every number comes from ``result.json`` files."""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from benchmarks.experiments.scheduler import write_text
from benchmarks.experiments.tables import table

from . import runs as R
from . import tails
from .design import DAPE_INPUTS, MAIN_ARMS, SET_TITLES, Design, dape_runs, main_runs, secondary_runs, tuning_runs
from .stats import holm, paired_t

MARGIN = 0.015  # PLAN.md's "no effect" margin on the primary endpoint
METRIC_TITLES = {"ratio": "ratio", "epe": "EPE (px)", "bad2": "bad-2 (%)", "bad3": "bad-3 (%)"}
Res = Dict[str, Dict[str, Any]]


# --------------------------------------------------------------------------- reading
def load(results: Path) -> Res:
    """Every ``result.json`` under ``results``, by run folder."""
    out = {}
    for path in sorted(results.glob("**/result.json")):
        rec = R.read_json(path)
        if rec:
            out[str(path.parent.relative_to(results))] = rec
    return out


def value(rec: Dict[str, Any], step: Optional[int], dataset: str, metric: str) -> Optional[float]:
    """A training run's ``metric`` on ``dataset`` at ``step`` (None: the final point)."""
    points = rec.get("points", [])
    pt = points[-1] if step is None and points else next((p for p in points if p["step"] == step), None)
    v = None if pt is None else pt["metrics"].get(dataset, {}).get(metric)
    return None if v is None else float(v)


def pairs(res: Res, arm_a: str, arm_b: str, seeds: Sequence[int], get) -> List[Tuple[int, float, float]]:
    """``(seed, a, b)`` for the seeds both arms have finished; ``get(rec) -> value``."""
    out = []
    for seed in seeds:
        a, b = res.get(f"{arm_a}/seed{seed}"), res.get(f"{arm_b}/seed{seed}")
        if a and b:
            va, vb = get(a), get(b)
            if va is not None and vb is not None:
                out.append((seed, va, vb))
    return out


def finite_for_test(rows: List[Tuple[int, float, float]], worst: float) -> Tuple[List[float], List[float], int]:
    """PLAN.md's failure rule: a non-finite endpoint counts as max(2.0, the worst finite value)."""
    fill = max(2.0, worst)
    a = [x if math.isfinite(x) else fill for _, x, _ in rows]
    b = [y if math.isfinite(y) else fill for _, _, y in rows]
    replaced = sum(1 for _, x, y in rows for v in (x, y) if not math.isfinite(v))
    return a, b, replaced


# --------------------------------------------------------------------------- formatting
def fmt(x: Optional[float], digits: int = 3, sign: bool = False) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–" if x is None else str(x)
    return f"{x:+.{digits}f}" if sign else f"{x:.{digits}f}"


def fmt_p(p: Optional[float]) -> str:
    if p is None:
        return "–"
    return f"{p:.4f}" if p >= 1e-4 else f"{p:.1e}"


def interval(t: Dict[str, Any], digits: int = 3) -> str:
    if t["lo"] is None:
        return "–"
    return f"[{t['lo']:+.{digits}f}, {t['hi']:+.{digits}f}]"


def decide(t: Dict[str, Any], margin: float = MARGIN) -> str:
    """PLAN.md's decision rule on the primary interval."""
    lo, hi = t["lo"], t["hi"]
    if lo is None:
        return "no interval (fewer than 2 pairs or no spread)"
    if hi < 0:
        return ("**the claim holds here**: ROS + DCB has a lower shifted-domain ratio"
                + (f" (but by less than {margin:g})" if lo > -margin else ""))
    if lo > 0:
        return "**the opposite holds here**: ROS + DCB has a higher shifted-domain ratio"
    if lo >= -margin and hi <= margin:
        return f"**no effect** of practical size (the interval lies inside ±{margin:g})"
    return "**inconclusive**: the interval contains 0 and reaches beyond the ±{:g} margin".format(margin)


# --------------------------------------------------------------------------- families
def family_rows(tests: List[Dict[str, Any]]) -> List[List[str]]:
    """Holm within the family (members with ≥ 3 pairs), one table row per test."""
    tested = [t for t in tests if t["stat"]["n"] >= 3 and t["stat"]["p"] is not None]
    adjusted = holm([t["stat"]["p"] for t in tested])
    for t, p in zip(tested, adjusted):
        t["holm"] = p
    rows = []
    for t in tests:
        s = t["stat"]
        held = t.get("holm")
        rows.append([t["name"], str(s["n"]), fmt(s["mean"], t.get("digits", 3), True), fmt(s["std"], t.get("digits", 3)),
                     interval(s, t.get("digits", 3)), fmt_p(s["p"]),
                     fmt_p(held) if held is not None else ("descriptive (< 3 pairs)" if s["n"] < 3 else "–"),
                     ("yes" if held is not None and held < 0.05 else "no") if held is not None else "–"])
    return rows


FAMILY_HEAD = ["comparison", "pairs", "mean Δ", "std", "95 % t interval", "p", "Holm p", "significant (Holm, 0.05)"]


def training_test(res: Res, name: str, arm_a: str, arm_b: str, seeds: Sequence[int], step: Optional[int],
                  dataset: str, metric: str, digits: int = 3) -> Dict[str, Any]:
    rows = pairs(res, arm_a, arm_b, seeds, lambda r: value(r, step, dataset, metric))
    worst = max([v for _, a, b in rows for v in (a, b) if math.isfinite(v)], default=2.0)
    a, b, replaced = finite_for_test(rows, worst)
    return {"name": name, "stat": paired_t(a, b), "rows": rows, "replaced": replaced, "digits": digits}


# --------------------------------------------------------------------------- sections
def status_section(d: Design, res: Res, results: Path) -> Tuple[List[str], Dict[str, Any]]:
    sel = R.read_json(results / R.SELECTION)
    chosen = sel["arms"] if sel else None
    parts = {"tuning": tuning_runs(d)}
    if chosen:
        parts.update(main=main_runs(d, chosen), dape=dape_runs(d), secondary=secondary_runs(d, chosen))
    budget = R.read_json(results / R.BUDGET) or {"cut": []}
    cut = {c["run"] for c in budget["cut"]}
    lines, counts = [], {}
    for part, runs in parts.items():
        done = [r for r in runs if r.folder in res]
        counts[part] = (len(done), len(runs))
        lines.append(f"| {part} | {len(done)} of {len(runs)} |"
                     + (" cut by the budget rule: " + ", ".join(r.folder for r in runs if r.folder in cut) + " |"
                        if any(r.folder in cut for r in runs) else " |"))
    if not chosen:
        lines.append("| main, DAPE, secondary | not started: they wait for the tuning's selection |")
    cpu = sum(float(r.get("cpu_seconds", 0.0)) for r in res.values())
    complete = chosen is not None and all(r.folder in res or r.folder in cut for rs in parts.values() for r in rs)
    head = ["**Status: " + ("complete" if complete else "NOT FINISHED") + f"** — {len(res)} runs done, "
            f"{cpu / 3600:.2f} CPU-hours recorded (budget {d.budget_cpu_hours:g}).", "",
            "| part | runs done | |", "|---|---|---|", *lines, ""]
    if not complete:
        main_done = chosen is not None and counts["main"][0] == counts["main"][1]
        head.append("The main comparison is complete: its decision below is final. The other parts' numbers are "
                    "provisional until they are finished." if main_done else
                    "Every number below is provisional until its part is finished; the decision is made only "
                    "when all 8 pairs of the main comparison are done.")
        head.append("")
    return head, {"selection": sel, "complete": complete, "counts": counts}


def amendments(plan: Path) -> List[str]:
    """Dated sections after PLAN.md's "## Amendments" heading."""
    if not plan.exists():
        return ["PLAN.md not found."]
    text = plan.read_text()
    tail = text.split("## Amendments", 1)[1] if "## Amendments" in text else ""
    dated = re.findall(r"^### (.+)$", tail, flags=re.M)
    return [f"* {h}" for h in dated] or ["None: the study runs as registered in PLAN.md."]


def tuning_section(d: Design, res: Res, sel: Optional[Dict[str, Any]]) -> List[str]:
    out = [f"Grid lr {{{', '.join(f'{x:g}' for x in d.grid_lr)}}} × warm-up {{{', '.join(f'{x:g}' for x in d.grid_warmup)}}}, "
           f"seeds {', '.join(map(str, d.tune_seeds))}, {d.tune_steps} steps, evaluated on scene seed "
           f"{d.tune_scene_seed} (not the study's {d.study_scene_seed}). Final in-domain ratio per seed; "
           "failed = ratio ≥ 1.", ""]
    rows = []
    for arm in MAIN_ARMS:
        for lr in d.grid_lr:
            for w in d.grid_warmup:
                recs = [res.get(r.folder) for r in tuning_runs(d) if r.arm == arm and r.lr == lr and r.warmup == w]
                vals = [value(r, None, "in_domain", "ratio") if r else None for r in recs]
                photo = [value(r, None, "photo_val", "ratio") if r else None for r in recs]
                done = [v for v in vals if v is not None]
                mark = ""
                if sel and sel["arms"][arm]["lr"] == lr and sel["arms"][arm]["warmup"] == w:
                    mark = " **selected**"
                rows.append([arm + mark, f"{lr:g}", f"{w:g}", " / ".join(fmt(v) for v in vals),
                             fmt(float(np.mean(done))) if len(done) == len(vals) else "pending",
                             fmt(float(np.mean([p for p in photo if p is not None]))) if all(p is not None for p in photo) else "pending",
                             str(sum(1 for v in done if not (math.isfinite(v) and v < 1)))
                             + ("" if len(done) == len(vals) else " so far")])
    out.append(table(["arm", "lr", "warm-up", "in-domain ratio by seed", "mean", "photo-val mean", "failed"], rows))
    out.append("")
    if sel:
        out.append("Selection (`tuning/selection.json`, written by the runner by PLAN.md's rule): " + "; ".join(
            f"{a}: lr {v['lr']:g}, warm-up {v['warmup']:g} (tied: {', '.join(v['tied'])})" for a, v in sel["arms"].items())
            + ".")
    else:
        out.append("Selection: not yet (written automatically when all tuning runs are done).")
    return out + [""]


def primary_section(d: Design, res: Res, counts) -> Tuple[List[str], Dict[str, Any]]:
    t = training_test(res, "ros_dcb − baseline, shifted-domain ratio, final step", "ros_dcb", "baseline",
                      d.study_seeds, d.study_steps, "target", "ratio")
    s = t["stat"]
    rows = [[str(seed), fmt(b), fmt(a), fmt(a - b, 3, True)] for seed, a, b in t["rows"]]
    out = [table(["seed", "baseline", "ros_dcb", "Δ"], rows) if rows else "No pair finished yet.", ""]
    n_all = len(d.study_seeds)
    if s["n"] >= 2:
        out.append(f"Δ = {fmt(s['mean'], 4, True)} ± {fmt(s['std'], 4)} (mean ± std, {s['n']} pairs), 95 % paired t "
                   f"interval {interval(s, 4)}, t = {fmt(s['t'], 2)}, p = {fmt_p(s['p'])}.")
    decision = decide(s) if s["n"] == n_all else f"not decided yet ({s['n']} of {n_all} pairs)"
    if s["n"] < n_all and s["n"] >= 2:
        decision += f"; on the pairs so far the rule would read: {decide(s)}"
    out += ["", f"**Decision (PLAN.md's rule)**: {decision}.", ""]
    if t["replaced"]:
        out.append(f"{t['replaced']} non-finite endpoint(s) replaced by PLAN.md's failure rule.")
    return out, t


def families(d: Design, res: Res) -> Dict[str, List[Dict[str, Any]]]:
    final, seeds = d.study_steps, d.study_seeds
    fam_m = [training_test(res, f"{SET_TITLES[ds].split(' (')[0]}: {METRIC_TITLES[m]}", "ros_dcb", "baseline", seeds,
                           final, ds, m, 3 if m == "ratio" else 2)
             for m, sets in (("ratio", ("in_domain", "photo_val", "motorcycle")),
                             ("bad2", ("in_domain", "target", "motorcycle")),
                             ("bad3", ("in_domain", "target", "motorcycle"))) for ds in sets]
    fam_t = [training_test(res, f"{SET_TITLES[ds].split(' (')[0]} ratio at step {step}", "ros_dcb", "baseline", seeds,
                           step, ds, "ratio")
             for step in d.eval_at[:-1] for ds in ("target", "in_domain")]
    fam_s = [training_test(res, f"{a} − {b}, {SET_TITLES[ds].split(' (')[0]} ratio", a, b, d.secondary_seeds, final,
                           ds, "ratio")
             for a, b in (("ros_target", "baseline"), ("ros_dcb", "ros_target"), ("sru", "ros_dcb"))
             for ds in ("target", "in_domain")]
    fam_d = []
    for key in ("precision", "recall", "f1"):
        rows = pairs(res, "dape/rgb", "dape/rgb_disp", d.dape_seeds, lambda r: r["target_quality"][key])
        a, b = [x for _, x, _ in rows], [y for _, _, y in rows]
        fam_d.append({"name": f"rgb − rgb_disp: {key} at t = 0.25", "stat": paired_t(a, b), "rows": rows, "digits": 3})
    return {"M": fam_m, "T": fam_t, "S": fam_s, "D": fam_d}


def relative_section(d: Design, res: Res) -> List[str]:
    """Relative differences (descriptive): mean Δ / mean baseline, per set, at each point: the
    paper's pattern is a larger relative gain cross-domain than in-domain."""
    rows = []
    for step in d.eval_at:
        cells = []
        for ds in d.study_sets:
            rows_ = pairs(res, "ros_dcb", "baseline", d.study_seeds, lambda r: value(r, step, ds, "ratio"))
            base = [b for _, _, b in rows_]
            diff = [a - b for _, a, b in rows_]
            cells.append(f"{100 * np.mean(diff) / np.mean(base):+.1f} %" if rows_ else "–")
        rows.append([str(step), *cells])
    return [table(["step", *[SET_TITLES[s].split(" (")[0] for s in d.study_sets]], rows), ""]


def identical_note(d: Design, res: Res) -> List[str]:
    """Seeds whose ros_target model is bitwise the baseline's (same parameter digest): with an L1
    loss and no DCB, ROS targets change the gradient only where an update steps past 6m."""
    both = [s for s in d.secondary_seeds if f"ros_target/seed{s}" in res and f"baseline/seed{s}" in res]
    same = [s for s in both if res[f"ros_target/seed{s}"]["digest"] == res[f"baseline/seed{s}"]["digest"]]
    if not both:
        return []
    return [f"ros_target and baseline ended with bitwise identical parameters (equal digests) at {len(same)} of "
            f"{len(both)} seeds" + (f" ({', '.join(map(str, same))})" if same else "") + ".", ""]


def per_seed_section(d: Design, res: Res) -> List[str]:
    out = []
    for dataset in d.study_sets:
        rows = []
        for seed in d.study_seeds:
            cells = []
            for arm in (*MAIN_ARMS, "ros_target", "sru"):
                rec = res.get(f"{arm}/seed{seed}")
                cells.append("–" if rec is None else
                             f"{fmt(value(rec, None, dataset, 'ratio'))} / {fmt(value(rec, None, dataset, 'epe'), 2)} / "
                             f"{fmt(value(rec, None, dataset, 'bad3'), 1)}")
            rows.append([str(seed), *cells])
        out += [f"**{SET_TITLES[dataset]}** at step {d.study_steps}: ratio / EPE px / bad-3 %", "",
                table(["seed", *MAIN_ARMS, "ros_target", "ros_dcb + SRU"], rows), ""]
    return out


def curves_section(d: Design, res: Res, results: Path) -> List[str]:
    """Mean ratio over the finished seeds at each evaluation point; a PNG per set when Pillow is there."""
    arms = [a for a in (*MAIN_ARMS, "ros_target", "sru") if any(k.startswith(a + "/seed") for k in res)]
    out, rows = [], []
    series_by_set: Dict[str, Dict[str, Tuple[List[float], List[float]]]] = {}
    for dataset in d.study_sets:
        for arm in arms:
            recs = [res[k] for k in res if k.startswith(arm + "/seed")]
            xs, ys = [], []
            for step in d.eval_at:
                vals = [v for v in (value(r, step, dataset, "ratio") for r in recs) if v is not None and math.isfinite(v)]
                if vals:
                    xs.append(step)
                    ys.append(float(np.mean(vals)))
            series_by_set.setdefault(dataset, {})[f"{arm} ({len(recs)} seeds)"] = (xs, ys)
            rows.append([SET_TITLES[dataset].split(" (")[0], arm, str(len(recs)), *[fmt(y) for y in ys],
                         *["–"] * (len(d.eval_at) - len(ys))])
    plotted = []
    try:
        from benchmarks.experiments.plots import line_plot

        for dataset, series in series_by_set.items():
            if any(len(xs) for xs, _ in series.values()):
                path = results / "plots" / f"curve_{dataset}.png"
                line_plot(path, series, f"mean ratio, {SET_TITLES[dataset]}", "training step", "EPE / const")
                plotted.append(path)
    except ImportError:  # no Pillow: the table below is the curve
        pass
    for path in plotted:
        out.append(f"![{path.stem}](plots/{path.name})")
    out += ["", table(["set", "arm", "seeds", *[f"step {s}" for s in d.eval_at]], rows) if rows else "No run yet.", ""]
    return out


def delta_section(d: Design, res: Res, results: Path) -> List[str]:
    """The paired difference ros_dcb − baseline of the ratio at every evaluation point, per set,
    with its 95 % t interval (descriptive here; the tests are the primary endpoint and families M
    and T): does the gap open, stay or close with training? A PNG when Pillow is installed."""
    series, rows = {}, []
    for dataset in d.study_sets:
        xs, ms, los, his = [], [], [], []
        for step in d.eval_at:
            t = training_test(res, "", "ros_dcb", "baseline", d.study_seeds, step, dataset, "ratio")["stat"]
            if t["n"]:
                xs.append(step)
                ms.append(t["mean"])
                los.append(t["lo"] if t["lo"] is not None else float("nan"))
                his.append(t["hi"] if t["hi"] is not None else float("nan"))
            rows.append([SET_TITLES[dataset].split(" (")[0], str(step), str(t["n"]), fmt(t["mean"], 3, True),
                         interval(t)])
        series[SET_TITLES[dataset].split(" (")[0]] = (xs, ms, los, his)
    out = []
    try:
        from benchmarks.experiments.plots import interval_plot

        if any(xs for xs, *_ in series.values()):
            path = results / "plots" / "delta_ratio.png"
            interval_plot(path, series, "ratio, ros_dcb - baseline (paired by seed), mean and 95 % t interval",
                          "training step", "delta ratio")
            out.append(f"![{path.stem}](plots/{path.name})")
            out.append("")
    except ImportError:  # no Pillow: the table is the plot
        pass
    return out + [table(["set", "step", "pairs", "mean Δ", "95 % t interval"], rows), ""]


def dape_section(d: Design, res: Res) -> List[str]:
    rows = []
    for seed in d.dape_seeds:
        for inputs in DAPE_INPUTS:
            rec = res.get(f"dape/{inputs}/seed{seed}")
            if rec:
                q = rec["target_quality"]
                rows.append([str(seed), inputs, fmt(q["precision"]), fmt(q["recall"]), fmt(q["f1"]),
                             f"{fmt(q['best_f1']['f1'])} at t = {q['best_f1']['t']:g}"])
    return [table(["seed", "estimator input", "precision", "recall", "F1", "best F1"], rows) if rows
            else "No DAPE run yet.", ""]


def convergence(d: Design, rec: Dict[str, Any]) -> Tuple[Optional[float], Optional[float], bool]:
    """A run's final in-domain EPE, its relative improvement over the last third (steps 2,000 →
    3,000) and whether it meets the project's rule (EPE ≤ 1 px and < 5 % improvement)."""
    end, mid = value(rec, None, "in_domain", "epe"), value(rec, d.eval_at[-2], "in_domain", "epe")
    rel = (mid - end) / mid if mid and end is not None else None
    return end, rel, bool(end is not None and end <= 1.0 and rel is not None and rel < 0.05)


def convergence_section(d: Design, res: Res) -> List[str]:
    """The project's rule, descriptively: in-domain EPE ≤ 1 px and < 5 % relative improvement over
    the last third (steps 2,000 → 3,000)."""
    rows = []
    for key, rec in sorted(res.items()):
        if rec.get("stage") not in ("main", "secondary"):
            continue
        end, rel, met = convergence(d, rec)
        rows.append([key, fmt(end, 2), fmt(rel * 100 if rel is not None else None, 1), "yes" if met else "no",
                     fmt(rec["s_per_step"], 3), fmt(rec["cpu_seconds"] / 3600, 2)])
    return [table(["run", "in-domain EPE px", f"improvement {d.eval_at[-2]} → {d.eval_at[-1]} (%)", "converged",
                   "wall s/step (training)", "CPU h (all)"], rows) if rows else "No run yet.", ""]


LOGS = {"runner": "logs/runner.log", "second worker": "logs/second_worker.log"}


def workers(results: Path) -> Dict[str, str]:
    """Which worker ran each run (PLAN.md's amendment of 2026-12-16), read from the two workers'
    logs committed under ``logs/``: the log whose lines are prefixed with the run's folder;
    ``"both"`` if the two logs name it (a run one left partial and the other ran)."""
    seen: Dict[str, set] = {}
    for who, name in LOGS.items():
        path = results / name
        if path.exists():
            for line in path.read_text().splitlines():
                m = re.match(r"^\s*\[([^\]]+)\] ", line)
                if m:
                    seen.setdefault(m.group(1), set()).add(who)
    return {run: next(iter(who)) if len(who) == 1 else "both" for run, who in seen.items()}


def execution_section(d: Design, res: Res, results: Path) -> List[str]:
    by = workers(results)
    if not by:
        return ["The workers' logs are not committed (`logs/`): which worker ran each run is not listed."]
    counts: Dict[str, List[str]] = {}
    for run in sorted(res):
        if res[run].get("stage") != "tuning":
            counts.setdefault(by.get(run, "not in the logs"), []).append(run)
    tuning = sorted(r for r in res if res[r].get("stage") == "tuning")
    lines = [f"Every tuning run ({len(tuning)}) ran in the runner." if all(by.get(r) == "runner" for r in tuning)
             else "Tuning runs: " + ", ".join(f"{r} ({by.get(r, 'not in the logs')})" for r in tuning) + ".", ""]
    lines += [f"* {who} ({len(runs)}): " + ", ".join(f"`{r}`" for r in runs) for who, runs in sorted(counts.items())]
    if "both" in counts:
        lines += ["", "`both`: the two logs name the run (one worker started it while the other was running or had "
                      "left it partial); the run has one `result.json`, and its numbers do not depend on which "
                      "worker wrote it. NOTES.md says what happened."]
    return lines + [""]


def outcome(d: Design, res: Res, complete_main: bool) -> List[str]:
    """The study's result in a few lines (the top of REPORT.md and ``docs/_generated/v3.md``): the
    primary endpoint with its interval and the decision, then the secondary comparisons that
    survive Holm within their family."""
    t = training_test(res, "", "ros_dcb", "baseline", d.study_seeds, d.study_steps, "target", "ratio")
    s, n_all = t["stat"], len(d.study_seeds)
    if s["n"] < 2:
        return ["No pair of the main comparison has finished yet."]
    state = "final" if complete_main else f"provisional, {s['n']} of {n_all} pairs"
    lines = [f"* Primary endpoint ({state}): ros_dcb − baseline, shifted-domain ratio at step {d.study_steps}: "
             f"Δ = {fmt(s['mean'], 3, True)}, 95 % paired t interval {interval(s)}, p = {fmt_p(s['p'])} "
             f"({s['n']} pairs). Decision by PLAN.md's rule: "
             + (decide(s) if complete_main else f"not made yet (it would read {decide(s)})") + "."]
    for key, tests in families(d, res).items():
        family_rows(tests)  # sets each tested member's Holm p
        tested = [x for x in tests if x.get("holm") is not None]
        hits = [x for x in tested if x["holm"] < 0.05]
        if not tested:
            continue
        said = "; ".join(f"{x['name']} Δ = {fmt(x['stat']['mean'], x['digits'], True)} (Holm p = {fmt_p(x['holm'])})"
                         for x in hits) or "none"
        lines.append(f"* Family {key} ({len(tested)} tests): significant after Holm: {said}.")
    return lines


def secondary_reading(d: Design, res: Res) -> List[str]:
    """Family M's members that survive Holm, by direction (secondary: they do not change the
    decision, which PLAN.md bases on the primary endpoint alone)."""
    tests = families(d, res)["M"]
    family_rows(tests)
    hits = [t for t in tests if t.get("holm") is not None and t["holm"] < 0.05]
    if not hits:
        return ["No secondary endpoint of the main comparison (family M) survives Holm's correction."]
    better = [t["name"] for t in hits if t["stat"]["mean"] < 0]
    worse = [t["name"] for t in hits if t["stat"]["mean"] > 0]
    parts = []
    if better:
        parts.append("lower with ROS + DCB: " + ", ".join(better))
    if worse:
        parts.append("higher with ROS + DCB: " + ", ".join(worse))
    return [f"Secondary endpoints of the main comparison that survive Holm ({len(hits)} of {len(tests)}): "
            + "; ".join(parts) + ". They are secondary: PLAN.md's decision rests on the primary endpoint alone."]


def dape_reading(d: Design, res: Res) -> List[str]:
    """Family D once every DAPE seed is in: which estimator input gave the better target pseudo
    labels, by the members that survive Holm (the paper's Table VII feeds it image + disparity)."""
    tests = families(d, res)["D"]
    if any(t["stat"]["n"] < len(d.dape_seeds) for t in tests):
        return []
    family_rows(tests)
    hits = [t for t in tests if t.get("holm") is not None and t["holm"] < 0.05]
    if not hits:
        return [f"DAPE's estimator input ({len(d.dape_seeds)} seeds): no difference between image only and image + "
                "disparity survives Holm."]
    said = "; ".join(f"{t['name'].split(': ')[1]} {t['stat']['mean']:+.3f} (Holm p = {fmt_p(t['holm'])})" for t in hits)
    side = ("the image-only estimator (`EdgeEstimator('rgb')`) gave the better pseudo labels"
            if all(t["stat"]["mean"] > 0 for t in hits) else
            "image + disparity (`EdgeEstimator('rgb_disp')`, the paper's) gave the better pseudo labels"
            if all(t["stat"]["mean"] < 0 for t in hits) else "the inputs differ in opposite directions")
    return [f"DAPE's estimator input ({len(d.dape_seeds)} seeds, rgb − rgb_disp on the target scenes): {side}: "
            f"{said}. With these early-training stereo models the disparity input did not help the edges."
            if "image-only" in side else f"DAPE's estimator input ({len(d.dape_seeds)} seeds): {side}: {said}."]


def convergence_line(d: Design, res: Res) -> List[str]:
    """How many main runs met the project's convergence rule (the scale caveat of every reading)."""
    runs = [r for r in res.values() if r.get("stage") == "main"]
    met = sum(convergence(d, rec)[2] for rec in runs)
    epe = [e for e in (convergence(d, rec)[0] for rec in runs) if e is not None]
    if not runs or not epe:
        return []
    return [f"{met} of {len(runs)} main runs met the project's convergence rule (in-domain EPE ≤ 1 px and < 5 % "
            f"improvement over the last third; their in-domain EPE was {min(epe):.2f}–{max(epe):.2f} px): these are "
            f"models early in training, and the reading may change with longer training."]


def meaning(primary: Dict[str, Any], complete_main: bool) -> List[str]:
    s = primary["stat"]
    if not complete_main:
        return ["Not yet: the main comparison is not finished. Until it is, the library's claim stays as "
                "README states it: at this scale, no test has shown that ROS + DCB generalises better."]
    lo, hi = s["lo"], s["hi"]
    if hi is not None and hi < 0:
        return ["With the tiny RAFT-Stereo on these synthetic domains, training with `--objective ros_dcb` gave a "
                "lower error on the shifted domain than the baseline loss after 3,000 steps, each with its own tuned "
                "recipe: use it. Whether the size carries over to full-size models and real data is not tested here."]
    if lo is not None and lo > 0:
        return ["Here the paper's objective was worse on the shifted domain than the baseline loss: do not expect "
                "a generalisation gain from `--objective ros_dcb` at this scale."]
    if lo is not None and lo >= -MARGIN and hi <= MARGIN:
        return [f"At this scale the two objectives ended within ±{MARGIN:g} of each other on the shifted domain "
                "(no effect of practical size): choose `ros_dcb` or `baseline` for other reasons, not for "
                "generalisation."]
    if lo is not None and lo > -MARGIN:  # inconclusive, but a gain of practical size is ruled out
        return [f"ROS + DCB did not generalise better here. The decision is inconclusive only because the interval "
                f"reaches beyond +{MARGIN:g}: it rules out a shifted-domain gain larger than {-lo:.3f} in ratio (less "
                f"than the {MARGIN:g} margin) but not a loss of up to {hi:.3f}, and the mean difference "
                f"({s['mean']:+.3f}) favours the baseline loss. Do not expect a generalisation gain from "
                "`--objective ros_dcb` at this scale; `ros_dcb` is the paper's objective, not a measured improvement."]
    if hi is not None and hi < MARGIN:  # inconclusive, but a loss of practical size is ruled out
        return [f"The interval rules out that ROS + DCB is worse on the shifted domain by more than {hi:.3f} in ratio, "
                f"but not a gain of up to {-lo:.3f}; the mean difference is {s['mean']:+.3f}. At this scale "
                "`--objective ros_dcb` costs nothing measurable and may help; the gain is not shown."]
    return ["At this scale the study could neither show a generalisation gain of ROS + DCB nor rule out one of "
            f"practical size (more than {MARGIN:g} in ratio): the library's claim stays unproven here; "
            "`ros_dcb` is the paper's objective, not a measured improvement."]


def reading(d: Design, res: Res, primary: Dict[str, Any], complete_main: bool) -> List[str]:
    """"What it means for a user", one paragraph per item (REPORT.md and ``docs/_generated/v3.md``):
    the primary reading; once the main comparison is complete, the secondary endpoints and the
    convergence caveat; once every DAPE seed is in, the estimator's input."""
    out = meaning(primary, complete_main)
    if complete_main:
        out += secondary_reading(d, res) + convergence_line(d, res)
    return out + dape_reading(d, res)


# --------------------------------------------------------------------------- the report
def build(d: Design, results: Path) -> str:
    res = load(results)
    head, info = status_section(d, res, results)
    primary, t = primary_section(d, res, info["counts"])
    fams = families(d, res)
    complete_main = info["counts"].get("main", (0, 1))[0] == info["counts"].get("main", (0, 1))[1]
    lines = ["# Evidence v3: REPORT", "",
             "Generated by `python benchmarks/study_v3.py report` from the `result.json` files under "
             "`benchmarks/results/v3/` (nothing typed by hand). The plan, fixed before the first run: "
             "`PLAN.md` (beside this file).", "", *head,
             "## Outcome", "", *outcome(d, res, complete_main), "",
             "## Amendments to the plan", "", *amendments(results / "PLAN.md"), "",
             "## Execution (which worker ran each run)", "",
             "Two workers ran the study (PLAN.md's amendment of 2026-12-16): the runner, walking the run list from "
             "the front, and the second worker, from the end; a run's numbers do not depend on the worker.", "",
             *execution_section(d, res, results),
             "## Tuning (the same grid, seeds and rule for both arms)", "", *tuning_section(d, res, info["selection"]),
             "## Primary endpoint", "",
             f"Paired difference ros_dcb − baseline of the shifted-domain ratio at step {d.study_steps}, "
             f"{len(d.study_seeds)} study seeds; negative = ROS + DCB better.", "", *primary,
             "## Secondary endpoints (Holm within each family)", ""]
    titles = {"M": f"Family M: the main comparison at step {d.study_steps} (ros_dcb − baseline)",
              "T": "Family T: the course of training (ros_dcb − baseline)",
              "S": "Family S: the secondary training arms (paired on shared seeds)",
              "D": "Family D: DAPE's estimator input (target pseudo labels, t = 0.25)"}
    for key, tests in fams.items():
        lines += [f"### {titles[key]}", "", table(FAMILY_HEAD, family_rows(tests)), ""]
        if key == "S":
            lines += identical_note(d, res)
    lines += ["### Relative differences (descriptive)", "",
              "Mean Δ / mean baseline ratio, per set and evaluation point (the paper's pattern: a larger relative "
              "gain cross-domain than in-domain).", "", *relative_section(d, res),
              "## Learning curves", "", *curves_section(d, res, results),
              "### The gap over training (ros_dcb − baseline)", "", *delta_section(d, res, results),
              "## Per seed", "", *per_seed_section(d, res),
              "## DAPE estimator runs", "", *dape_section(d, res),
              "## Convergence (the project's rule, descriptive) and cost", "", *convergence_section(d, res),
              *tails.section(d, results), "## What it means for a user", ""]
    for paragraph in reading(d, res, t, complete_main):
        lines += [paragraph, ""]
    return "\n".join(lines)


def write_report(d: Design, results: Path) -> Path:
    path = results / "REPORT.md"
    write_text(path, build(d, results))
    return path
