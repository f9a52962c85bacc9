"""What the v3 study's results say, in sentences generated from them: the outcome (the top of
REPORT.md and of ``docs/_generated/v3.md``) and "what it means for a user", one paragraph per
finished part."""
from __future__ import annotations

from typing import Any, Dict, List

from .compare import INCREMENTS, MARGIN, Res, convergence, decide, families, family_rows, fmt, fmt_p, interval, training_test
from .design import Design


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


def arms_reading(d: Design, res: Res) -> List[str]:
    """Family S once every secondary seed is in: each increment (ROS alone, DCB over ROS, the SRU
    over ROS + DCB) on the shifted-domain and in-domain ratios, with its interval, and what
    survives Holm within the family."""
    tests = families(d, res)["S"]
    if any(t["stat"]["n"] < len(d.secondary_seeds) for t in tests):
        return []
    family_rows(tests)
    said = []
    for (a, b), title in INCREMENTS.items():
        mine = [t for t in tests if t["arms"] == (a, b)]
        said.append(f"{title}: " + ", ".join(
            f"{t['set']} ratio Δ = {fmt(t['stat']['mean'], 3, True)} {interval(t['stat'])}" for t in mine))
    hits = [t for t in tests if t.get("holm") is not None and t["holm"] < 0.05]
    verdict = ("Significant after Holm: " + "; ".join(f"{t['name']} (Holm p = {fmt_p(t['holm'])})" for t in hits) + "."
               if hits else f"None of the {len(tests)} survives Holm: with {len(d.secondary_seeds)} seeds no increment "
               "is shown, and each interval is the range the data still leave open.")
    return [f"The secondary arms ({len(d.secondary_seeds)} seeds, paired; negative = the first arm better): "
            + "; ".join(said) + ". " + verdict]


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
    the primary reading; once the main comparison is complete, the secondary endpoints, the
    secondary arms (once all are in) and the convergence caveat; once every DAPE seed is in, the
    estimator's input."""
    out = meaning(primary, complete_main)
    if complete_main:
        out += secondary_reading(d, res) + arms_reading(d, res) + convergence_line(d, res)
    return out + dape_reading(d, res)
