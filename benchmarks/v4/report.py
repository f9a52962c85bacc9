"""``REPORT.md`` of the v4 study, built from the result JSONs alone (``python benchmarks/study_v4.py
report``): status, amendments, Part 1 (the v3 models on the real pairs) and Part 2 (DAPE's
fine-tuning), each with its primary endpoint, PLAN.md's decision, the stated sensitivity check,
the Holm families, per-seed and per-pair tables, and what the outcome means at this scale."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from benchmarks.v3.compare import FAMILY_HEAD, fmt, fmt_p, interval, load, survives
from benchmarks.v3.report import amendments
from benchmarks.v3.stats import holm, paired_t, wilcoxon
from benchmarks.v3.support import table, write_text

from . import runs as R
from .design import (MAIN_ARMS, SCORE_MAIN, SECONDARY_ARMS, Design, main_runs,
                     preparation_runs, secondary_runs, tuning_runs)

MARGIN = 0.015  # PLAN.md's "no effect" margin, both parts
Res = Dict[str, Dict[str, Any]]
Getter = Callable[[Dict[str, Any]], Optional[float]]
PAIR_METRICS = {"ratio": ("ratio", 3), "epe": ("EPE (px)", 2), "bad2": ("bad-2 (%)", 2), "bad3": ("bad-3 (%)", 2)}


# --------------------------------------------------------------------------- tests
def seed_rows(res: Res, a: str, b: str, seeds: Sequence[int], get: Getter) -> List[Tuple[int, float, float]]:
    """``(seed, value of a, value of b)`` for the seeds both folders (``<a>/seed<k>``) have."""
    out = []
    for seed in seeds:
        ra, rb = res.get(f"{a}/seed{seed}"), res.get(f"{b}/seed{seed}")
        va, vb = (get(ra) if ra else None), (get(rb) if rb else None)
        if va is not None and vb is not None:
            out.append((seed, va, vb))
    return out


def filled(rows: List[Tuple[int, float, float]]) -> Tuple[List[float], List[float], int]:
    """PLAN.md's failure rule: a non-finite endpoint counts as max(2.0, the worst finite value)."""
    fill = max([2.0] + [v for _, x, y in rows for v in (x, y) if math.isfinite(v)])
    a = [x if math.isfinite(x) else fill for _, x, _ in rows]
    b = [y if math.isfinite(y) else fill for _, _, y in rows]
    return a, b, sum(1 for _, x, y in rows for v in (x, y) if not math.isfinite(v))


def test(name: str, rows: List[Tuple[int, float, float]], digits: int = 3) -> Dict[str, Any]:
    a, b, replaced = filled(rows)
    stat = paired_t(a, b)
    return {"name": name, "rows": rows, "stat": stat, "digits": digits, "replaced": replaced,
            "wilcoxon": wilcoxon([x - y for x, y in zip(a, b)]) if rows else None,
            "favour": sum(1 for x, y in zip(a, b) if x < y)}


def one_sample(name: str, values: Sequence[Tuple[str, float]], digits: int = 3) -> Dict[str, Any]:
    rows = [(k, v, 0.0) for k, v in values]
    return {**test(name, rows, digits), "unit": "pairs"}


def family(tests: List[Dict[str, Any]]) -> List[List[str]]:
    """Holm within the family (members with >= 3 pairs), one table row per test."""
    tested = [t for t in tests if t["stat"]["n"] >= 3 and t["stat"]["p"] is not None]
    for t, p in zip(tested, holm([t["stat"]["p"] for t in tested])):
        t["holm"] = p
    rows = []
    for t in tests:
        s, held, k = t["stat"], t.get("holm"), t["digits"]
        rows.append([t["name"], str(s["n"]), fmt(s["mean"], k, True), fmt(s["std"], k), interval(s, k), fmt_p(s["p"]),
                     fmt_p(held) if held is not None else ("descriptive (< 3 pairs)" if s["n"] < 3 else "–"),
                     ("yes" if held < 0.05 else "no") if held is not None else "–"])
    return rows


def decide(t: Dict[str, Any], claim: str, opposite: str) -> str:
    """PLAN.md's decision rule on the primary interval."""
    lo, hi = t["stat"]["lo"], t["stat"]["hi"]
    if lo is None:
        return "no interval (fewer than 2 pairs or no spread)"
    if hi < 0:
        return f"**the claim holds here**: {claim}" + (f" (but by less than {MARGIN:g})" if lo > -MARGIN else "")
    if lo > 0:
        return f"**the opposite holds here**: {opposite}"
    if lo >= -MARGIN and hi <= MARGIN:
        return f"**no effect** of practical size (the interval lies inside ±{MARGIN:g})"
    side = ("almost wholly on the side of harm" if hi > -lo else "mostly on the side of a gain")
    return f"**inconclusive**: the interval contains 0 and reaches beyond ±{MARGIN:g} ({side})"


def primary_lines(t: Dict[str, Any], decision: str) -> List[str]:
    s = t["stat"]
    if not t["rows"]:
        return ["No pair is finished yet.", ""]
    return [f"Δ = {fmt(s['mean'], 3, True)}, 95 % t interval {interval(s)}, p = {fmt_p(s['p'])} "
            f"(n = {s['n']}; {t['favour']} of {s['n']} in favour of the method). Decision: {decision}.", "",
            f"Sensitivity (stated in the plan; it does not change the decision): exact Wilcoxon signed-rank "
            f"p = {fmt_p(t['wilcoxon'])}."
            + (f" {t['replaced']} non-finite value(s) replaced by the failure rule." if t["replaced"] else ""), ""]


# --------------------------------------------------------------------------- Part 1
def score_get(key: str, pair: Optional[str] = None) -> Getter:
    def get(rec: Dict[str, Any]) -> Optional[float]:
        v = rec["summary"][key] if pair is None else rec["pairs"].get(pair, {}).get(key)
        return None if v is None else float(v)
    return get


def part1(d: Design, res: Res) -> Tuple[List[str], Dict[str, Any]]:
    score = {k[len("score/"):]: v for k, v in res.items() if k.startswith("score/")}
    n_runs = len(R.score_runs(d))
    lines = ["## Part 1: the v3 models on eight real pairs", "",
             f"{len(score)} of {n_runs} models scored. Protocol (PLAN.md): each pair at the training scene width "
             f"({d.real_width} px), {d.valid_iters} updates, prediction upsampled and rescaled, metrics at native "
             "resolution over the known pixels; ratio = EPE / the EPE of the pair's own median.", ""]
    dev = [abs(r["pairs"]["motorcycle"]["ratio"] / r["v3_motorcycle_ratio"] - 1) for r in score.values()
           if r.get("v3_motorcycle_ratio")]
    if dev:
        lines += [f"Protocol check: the Motorcycle ratio of every model agrees with v3's `result.json` (fp32 weights "
                  f"then, fp16 `model.pt` now) within {100 * max(dev):.3f} % (the plan's bound: 1 %).", ""]
    primary = test("ros_dcb − baseline, mean ratio over the 8 pairs",
                   seed_rows(score, "ros_dcb", "baseline", d.v3_seeds, score_get("ratio")))
    lines += ["### Primary endpoint", "", *primary_lines(primary, decide(
        primary, "ROS + DCB transfers better to these real scenes at this scale",
        "ROS + DCB transfers worse to these real scenes at this scale"))]
    per_pair = []
    for p in d.pairs:
        rows = seed_rows(score, "ros_dcb", "baseline", d.v3_seeds, score_get("ratio", p))
        per_pair.append((p, float(np.mean([a - b for _, a, b in rows])) if rows else float("nan")))
    fam_r = [test(f"mean {PAIR_METRICS[m][0]} over the pairs", seed_rows(score, "ros_dcb", "baseline", d.v3_seeds,
                                                                        score_get(m)), PAIR_METRICS[m][1])
             for m in ("epe", "bad2", "bad3")]
    if all(math.isfinite(v) for _, v in per_pair):
        fam_r.append(one_sample("scene level: the 8 pairs' seed-mean Δ ratio (one-sample t over pairs)", per_pair))
    fam_p = [test(f"{p}: ratio", seed_rows(score, "ros_dcb", "baseline", d.v3_seeds, score_get("ratio", p)))
             for p in d.pairs]
    inc = (("ros_target", "baseline", "ROS targets alone (ros_target − baseline)"),
           ("ros_dcb", "ros_target", "ros_dcb − ros_target (DCB + power weights + low-res term + its lr)"),
           ("sru", "ros_dcb", "the SRU (sru − ros_dcb)"))
    fam_s = [test(name, seed_rows(score, a, b, d.v3_secondary_seeds, score_get("ratio"))) for a, b, name in inc]
    for title, tests in (("Family R (Holm over 4)", fam_r), ("Family P: each pair (Holm over 8)", fam_p),
                         ("Family S: the secondary arms, primary endpoint (Holm over 3; 3 seeds, df 2)", fam_s)):
        lines += [f"### {title}", "", table(FAMILY_HEAD, family(tests)), ""]
    favour = sum(1 for _, v in per_pair if v < 0)
    lines += [f"Pairs whose seed-mean Δ ratio favours ros_dcb: {favour} of {len(per_pair)}.", ""]
    loo = leave_one_out(score, d)
    if loo:
        lines += ["Post hoc (not in the plan; descriptive): the primary endpoint with one pair left out in turn: "
                  + "; ".join(f"without {p} {fmt(t['mean'], 3, True)} (p {fmt_p(t['p'])})" for p, t in loo) + ".", ""]
    lines += ["### Per pair (mean over the 8 seeds)", "",
              table(["pair", "baseline ratio", "ros_dcb ratio", "Δ ratio", "baseline EPE", "ros_dcb EPE", "Δ EPE (px)",
                     "Δ EPE (%)"], [pair_row(score, d, p) for p in d.pairs + ("motorcycle",)]), ""]
    lines += ["### Per seed (mean over the 8 pairs)", "",
              table(["seed", *[f"{a} ratio" for a in SCORE_MAIN], "Δ ratio", *[f"{a} EPE" for a in SCORE_MAIN]],
                    [[str(s), *[fmt(score_get("ratio")(score[f"{a}/seed{s}"])) if f"{a}/seed{s}" in score else "–"
                                for a in SCORE_MAIN],
                      fmt(next((x - y for k, x, y in primary["rows"] if k == s), None), 3, True),
                      *[fmt(score_get("epe")(score[f"{a}/seed{s}"]), 2) if f"{a}/seed{s}" in score else "–"
                        for a in SCORE_MAIN]] for s in d.v3_seeds]), ""]
    return lines, {"primary": primary, "complete": len(score) == n_runs, "favour_pairs": favour,
                   "pairs": len(per_pair), "R": fam_r, "P": fam_p, "S": fam_s, "per_pair": per_pair,
                   "loo": loo}


def leave_one_out(score: Res, d: Design) -> List[Tuple[str, Dict[str, Any]]]:
    """The primary test recomputed over seven pairs, each pair left out in turn (post hoc)."""
    out = []
    for drop in d.pairs:
        keep = [p for p in d.pairs if p != drop]

        def mean_ratio(rec: Dict[str, Any]) -> float:
            return float(np.mean([rec["pairs"][p]["ratio"] for p in keep]))

        rows = seed_rows(score, "ros_dcb", "baseline", d.v3_seeds, mean_ratio)
        if len(rows) == len(d.v3_seeds):
            out.append((drop, paired_t([a for _, a, _ in rows], [b for _, _, b in rows])))
    return out


def pair_row(score: Res, d: Design, pair: str) -> List[str]:
    vals = {a: [score[f"{a}/seed{s}"]["pairs"][pair] for s in d.v3_seeds if f"{a}/seed{s}" in score]
            for a in SCORE_MAIN}
    if not all(vals.values()):
        return [pair] + ["–"] * 7
    mean = {a: {k: float(np.mean([v[k] for v in vals[a]])) for k in ("ratio", "epe")} for a in SCORE_MAIN}
    b, r = mean["baseline"], mean["ros_dcb"]
    return [pair + (" (v3's, not tested)" if pair == "motorcycle" else ""), fmt(b["ratio"]), fmt(r["ratio"]),
            fmt(r["ratio"] - b["ratio"], 3, True), fmt(b["epe"], 2), fmt(r["epe"], 2),
            fmt(r["epe"] - b["epe"], 2, True), fmt(100 * (r["epe"] - b["epe"]) / b["epe"], 1, True)]


# --------------------------------------------------------------------------- Part 2
def final_get(key: str, metric: str) -> Getter:
    def get(rec: Dict[str, Any]) -> Optional[float]:
        v = rec.get("final", {}).get(key, {}).get(metric)
        return None if v is None else float(v)
    return get


def part2(d: Design, res: Res, results: Path) -> Tuple[List[str], Dict[str, Any]]:
    sel = R.read_json(results / R.SELECTION)
    lines = ["## Part 2: DAPE's fine-tuning (sparse ground truth, with or without the edge-aware loss)", ""]
    prep = preparation_runs(d)
    lines += [f"Preparation: {sum(r.folder in res for r in prep)} of {len(prep)} runs (pre-training of the tuning "
              f"seeds, estimators and labels); tuning: {sum(r.folder in res for r in tuning_runs(d))} of "
              f"{len(tuning_runs(d))}.", ""]
    label_rows = []
    for s in d.tune_seeds + d.study_seeds:
        rec = res.get(f"labels/seed{s}")
        if rec:
            q, pre = rec["target_quality"], rec["pretrained"]
            label_rows.append([str(s), fmt(q["precision"]), fmt(q["recall"]), fmt(q["f1"]),
                               fmt(pre["target"]["ratio"]), fmt(pre["target"]["epe"], 2)])
    if label_rows:
        lines += ["### The estimators' pseudo labels (edge ≥ 0.25 against the ground truth's edges) and the "
                  "pre-trained models", "", table(["seed", "precision", "recall", "F1", "pre-trained target ratio",
                                                   "target EPE (px)"], label_rows),
                  "", "(Tuning seeds' target numbers are on the tuning scenes, scene seed 8000.)", ""]
    if sel:
        rows = [[arm, f"{r['lr']:g}", ", ".join(fmt(x) for x in r["target"]), fmt(r["mean_target"]), str(r["failed"])]
                for arm, v in sel["arms"].items() for r in v["grid"]]
        lines += ["### Tuning and selection", "", table(["arm", "lr", "target ratio per tuning seed", "mean",
                                                        "failed"], rows), "",
                  "Selected (PLAN.md's rule): " + ", ".join(f"{a} lr {v['lr']:g}" for a, v in sel["arms"].items()), ""]
    if not sel:
        lines += ["The main runs wait for the tuning's selection.", ""]
        return lines, {"complete": False, "primary": None}
    main = main_runs(d, sel["arms"])
    sec = secondary_runs(d, sel["arms"])
    budget = R.read_json(results / R.BUDGET) or {"cut": []}
    cut = {c["run"] for c in budget["cut"]}
    done_main = sum(r.folder in res for r in main)
    lines += [f"Main runs: {done_main} of {len(main)}; secondary ({', '.join(a for a, _, _ in SECONDARY_ARMS)}): "
              f"{sum(r.folder in res for r in sec)} of {len(sec)}"
              + (f", cut by the budget rule: {', '.join(sorted(cut))}" if cut else "") + ".", ""]
    primary = test("edge − sparse, target ratio", seed_rows(res, "edge", "sparse", d.study_seeds,
                                                           final_get("target", "ratio")))
    decision = decide(primary, "the edge-aware loss lowers the shifted-domain error after fine-tuning on sparse "
                      "ground truth", "the edge-aware loss raises the shifted-domain error")
    lines += ["### Primary endpoint", "", *primary_lines(primary, decision)]
    fam_f = [test("target EPE on edge pixels (px)", seed_rows(res, "edge", "sparse", d.study_seeds,
                                                              final_get("target", "edge_epe")), 3),
             test("target EPE on flat pixels (px)", seed_rows(res, "edge", "sparse", d.study_seeds,
                                                              final_get("target", "flat_epe")), 3),
             test("real pairs: mean ratio", seed_rows(res, "edge", "sparse", d.study_seeds, final_get("real", "ratio"))),
             test("Motorcycle ratio", seed_rows(res, "edge", "sparse", d.study_seeds,
                                                final_get("motorcycle", "ratio")))]
    lines += ["### Family F (Holm over 4)", "", table(FAMILY_HEAD, family(fam_f)), ""]
    arm2 = SECONDARY_ARMS[0][0]
    fam_f2 = [test(f"{arm2} − sparse, {name}", seed_rows(res, arm2, "sparse", d.study_seeds, final_get("target", m)))
              for name, m in (("target ratio", "ratio"), ("edge-pixel EPE (px)", "edge_epe"),
                              ("flat-pixel EPE (px)", "flat_epe"))]
    lines += ["### Family F2: the authors' t = 0.25 (Holm over 3, if ≥ 3 seeds)", "", table(FAMILY_HEAD,
                                                                                          family(fam_f2)), ""]
    lines += ["### Does fine-tuning help at all? (descriptive: fine-tuned − pre-trained, same seed)", ""]
    rows, change = [], {}
    for arm in [a for a, _ in MAIN_ARMS] + [arm2]:
        for key, name in (("target", "target ratio"), ("in_domain", "in-domain ratio"), ("real", "real pairs ratio")):
            diffs = [res[f"{arm}/seed{s}"]["final"][key]["ratio"] - res[f"labels/seed{s}"]["pretrained"][key]["ratio"]
                     for s in d.study_seeds if f"{arm}/seed{s}" in res and f"labels/seed{s}" in res]
            if diffs:
                st = paired_t(diffs, [0.0] * len(diffs))
                rows.append([arm, name, str(len(diffs)), fmt(st["mean"], 3, True), interval(st)])
                change.setdefault(key, []).append(st)
    lines += [table(["arm", "endpoint", "seeds", "mean Δ", "95 % t interval"], rows), ""]
    arms = [a for a, _ in MAIN_ARMS] + [arm2]
    lines += ["### Per seed (step 800)", "", table(
        ["seed", *[f"{a} target ratio" for a in arms], "pre-trained", *[f"{a} real ratio" for a in arms]],
        [[str(s), *[fmt(final_get("target", "ratio")(res[f"{a}/seed{s}"])) if f"{a}/seed{s}" in res else "–"
                    for a in arms],
          fmt(res[f"labels/seed{s}"]["pretrained"]["target"]["ratio"]) if f"labels/seed{s}" in res else "–",
          *[fmt(final_get("real", "ratio")(res[f"{a}/seed{s}"])) if f"{a}/seed{s}" in res else "–" for a in arms]]
         for s in d.study_seeds]), ""]
    complete = done_main == len(main) and all(r.folder in res or r.folder in cut for r in sec)
    return lines, {"complete": complete, "primary": primary, "F": fam_f, "F2": fam_f2, "decision": decision,
                   "change": change, "main_done": done_main == len(main)}


def significant(tests: List[Dict[str, Any]]) -> List[str]:
    """``"name Δ (interval, Holm p)"`` for the members of a family that survive Holm."""
    return [f"{t['name']} {fmt(t['stat']['mean'], t['digits'], True)} {interval(t['stat'], t['digits'])} "
            f"(Holm p {fmt_p(t['holm'])})" for t in tests if survives(t)]


def span(stats: List[Dict[str, Any]]) -> str:
    """The range of the means of ``stats``, signed (``+0.096 to +0.100``)."""
    means = sorted(st["mean"] for st in stats)
    return fmt(means[0], 3, True) + ("" if len(means) == 1 else f" to {fmt(means[-1], 3, True)}")


# --------------------------------------------------------------------------- the report
def meaning(p1: Dict[str, Any], p2: Dict[str, Any]) -> List[str]:
    """One paragraph of what the outcome means at this scale, from the decisions."""
    out = ["## What it means", ""]
    t1 = p1["primary"]
    if t1["rows"] and p1["complete"]:
        s = t1["stat"]
        verdict = ("lower" if s["hi"] is not None and s["hi"] < 0 else
                   "higher" if s["lo"] is not None and s["lo"] > 0 else "not distinguishably different")
        scene = next((t for t in p1["R"] if t.get("unit") == "pairs"), None)
        against = [t["name"].split(":")[0] for t in p1["P"] if survives(t)
                   and t["stat"]["mean"] > 0]
        big = max(p1["per_pair"], key=lambda kv: abs(kv[1]))
        loo_big = dict(p1["loo"]).get(big[0])
        total = sum(abs(v) for _, v in p1["per_pair"])
        bad = [t for t in p1["R"] if "bad-" in t["name"]]
        bad_said = ("bad-2 / bad-3 are lower on average over the pairs" if bad and all(t["stat"]["mean"] < 0 for t in bad)
                    else "bad-2 / bad-3 are higher on average over the pairs" if bad and all(t["stat"]["mean"] > 0 for t in bad)
                    else "bad-2 / bad-3 do not move together")
        out.append(f"On {p1['pairs']} real Middlebury pairs no part of the project had seen, the v3 ros_dcb models' mean error "
                   f"ratio is {verdict} than the baseline's (Δ {fmt(s['mean'], 3, True)} {interval(s)}, p "
                   f"{fmt_p(s['p'])}; {t1['favour']} of {s['n']} seeds and {p1['favour_pairs']} of {p1['pairs']} pairs "
                   f"in favour), and {bad_said} (v3's in-domain and Motorcycle bad-2 / bad-3 were lower). The unit of "
                   "that test is the training seed: it says whether the difference is reproducible across seeds on "
                   "these scenes."
                   + (f" Across scenes it is not established: the scene-level test gives p {fmt_p(scene['stat']['p'])}"
                      if scene else "")
                   + (f", {', '.join(against)} goes the other way (Holm-significant)" if against else "")
                   + (f", and {big[0]} carries {100 * abs(big[1]) / total:.0f} % of the summed per-pair differences"
                      + (f" (without it, post hoc: Δ {fmt(loo_big['mean'], 3, True)}, p {fmt_p(loo_big['p'])})"
                         if loo_big else "") if total else "") + ". "
                   "v3's pre-registered result on the synthetic shifted domain stays as registered (inconclusive, "
                   "leaning against ROS + DCB): the synthetic shifted domain and these real pairs disagree in "
                   "direction at this scale, so the synthetic endpoint is a poor proxy for the real transfer.")
    t2 = p2.get("primary")
    if t2 and t2["rows"] and p2.get("main_done"):
        s = t2["stat"]
        verdict = ("lowers" if s["hi"] is not None and s["hi"] < 0 else
                   "raises" if s["lo"] is not None and s["lo"] > 0 else "does not measurably change")
        f_hits, f2_hits = significant(p2["F"]), significant(p2.get("F2", []))
        change = p2.get("change", {})
        out += ["", f"DAPE's edge-aware term (t = 1, the plan's primary arm) {verdict} the shifted-domain error after "
                f"sparse fine-tuning (Δ {fmt(s['mean'], 3, True)} {interval(s)}, p {fmt_p(s['p'])}, Wilcoxon p "
                f"{fmt_p(t2['wilcoxon'])}; {t2['favour']} of {s['n']} seeds in favour): by PLAN.md's rule, "
                f"{p2['decision']}" + ("; the paper's Tables VII–X report a gain from this term, which this scale does "
                                       "not reproduce" if s["hi"] is not None and s["hi"] >= 0 else "")
                + ". Its secondary endpoints (edge and flat pixels, the real pairs, Motorcycle): "
                + ("; ".join(f_hits) if f_hits else "none survives Holm") + ". "
                + ("The authors' t = 0.25 (secondary): " + "; ".join(f2_hits) + (
                    f" (the ratio's difference is smaller than the ±{MARGIN:g} the plan calls practical)" if all(
                        abs(t["stat"]["mean"]) < MARGIN for t in p2["F2"] if t["name"].endswith("ratio")) else "")
                   + "." if f2_hits else "The authors' t = 0.25 (secondary): no difference survives Holm.")
                + (f" Fine-tuning itself (descriptive, fine-tuned − pre-trained, every arm) moved the target ratio by "
                   f"{span(change['target'])}, the in-domain ratio by {span(change['in_domain'])} and the real pairs' "
                   f"by {span(change['real'])}" + (
                       ": the fine-tuning adapts to the synthetic target domain at the cost of the real pairs, with or "
                       "without the edge term." if all(st["mean"] < 0 for st in change["target"])
                       and all(st["mean"] > 0 for st in change["real"]) else ".")
                   if all(k in change for k in ("target", "in_domain", "real")) else "")]
    out += ["", "Scale: 265k-parameter RAFT-Stereos trained for 3,000 CPU steps on synthetic 64×128 windows "
            "(in-domain EPE 3.4–4.5 px, still improving), fine-tuned for 800 steps on 128 synthetic target scenes. "
            "The paper trains full models for 200k steps on SceneFlow and fine-tunes on KITTI: these results "
            "neither confirm nor contradict it at its scale.", ""]
    return out


def build(d: Design, results: Path) -> str:
    res = load(results)
    p1_lines, p1 = part1(d, res)
    p2_lines, p2 = part2(d, res, results)
    cpu = sum(float(r.get("cpu_seconds", 0.0)) for r in res.values())
    status = ("complete" if p1["complete"] and p2["complete"] else "NOT FINISHED")
    head = ["# Evidence v4: report (generated)", "",
            "Generated by `python benchmarks/study_v4.py report` from the result JSONs under "
            "`benchmarks/results/v4/`; do not edit by hand. The plan: `PLAN.md` beside this file (committed before any "
            "score or run).", "",
            f"**Status: {status}** — {len(res)} runs done, {cpu / 3600:.2f} CPU-hours recorded (budget "
            f"{d.budget_cpu_hours:g}). Part 1 {'complete' if p1['complete'] else 'not finished'}; Part 2 "
            f"{'complete' if p2['complete'] else 'not finished'}.", "",
            "Δ = the method's arm − the reference arm, paired by seed; negative = lower error. Intervals are paired "
            "95 % Student-t intervals, p two-sided, Holm within each family.", ""]
    return "\n".join(head + ["## Amendments to PLAN.md", ""] + amendments(results / "PLAN.md") + [""] + p1_lines + p2_lines + meaning(p1, p2)).rstrip() + "\n"


def write_report(d: Design, results: Path) -> Path:
    path = results / "REPORT.md"
    write_text(path, build(d, results))
    return path
