"""What the v3 study's results say, in sentences generated from them: the outcome (the top of
REPORT.md and of ``docs/_generated/v3.md``) and "what it means for a user", one paragraph per
finished part."""
from __future__ import annotations

from typing import Any, Dict, List

from .compare import (INCREMENTS, MARGIN, Res, convergence, decide, families, family_rows, fmt, fmt_p, interval,
                      survives, training_test, value)
from .design import Design
from .stats import sensitivity

PAPER_REGIME = "full-size models trained for 200k steps on SceneFlow"


def primary_test(d: Design, res: Res, step: int | None = None) -> Dict[str, Any]:
    """ros_dcb − baseline, shifted-domain ratio at ``step`` (the primary endpoint at the last)."""
    return training_test(res, "", "ros_dcb", "baseline", d.study_seeds, step or d.study_steps, "target", "ratio")


def direction_line(s: Dict[str, Any]) -> str:
    """Where an inconclusive interval lies: a higher ratio is worse, so an interval mostly above 0
    leans against ROS + DCB (said beside the plan's decision, which it does not change)."""
    lo, hi = s["lo"], s["hi"]
    if lo is None or not lo < 0 < hi:
        return ""
    above = hi / (hi - lo)
    if above >= 0.75:
        return (f"The interval lies almost wholly on the side of harm ({above:.0%} of it above 0; a higher ratio is "
                "worse): the data lean against ROS + DCB at this scale, as well as being inconclusive by the plan's rule.")
    if above <= 0.25:
        return (f"The interval lies almost wholly on the side of benefit ({1 - above:.0%} of it below 0): the data lean "
                "towards ROS + DCB at this scale, although the plan's rule calls it inconclusive.")
    return "The interval reaches well to both sides of 0: the data lean neither way."


def sensitivity_line(t: Dict[str, Any]) -> str:
    """Post hoc distribution-free checks of the primary differences (not in PLAN.md)."""
    v = sensitivity([a - b for _, a, b in t["rows"]])
    if v["n"] < 2:
        return ""
    hl = (f"Hodges–Lehmann {fmt(v['hl'], 3, True)} [{fmt(v['hl_lo'], 3, True)}, {fmt(v['hl_hi'], 3, True)}]"
          if v["hl_lo"] is not None else f"Hodges–Lehmann {fmt(v['hl'], 3, True)}")
    return (f"Post hoc (not in PLAN.md), distribution-free checks of the same {v['n']} differences: exact Wilcoxon "
            f"signed-rank p = {fmt_p(v['wilcoxon'])}, sign test {v['positive']} of {v['n']} above 0 "
            f"(p = {fmt_p(v['sign_p'])}), {hl}, a percentile bootstrap of the mean over the seeds "
            f"[{fmt(v['boot_lo'], 3, True)}, {fmt(v['boot_hi'], 3, True)}] (too narrow with {v['n']} pairs; the result "
            "files keep no per-scene values, so the scenes are not resampled). None of them is the plan's test, and "
            "the decision stands as the plan's rule gives it.")


def scale_line(d: Design, res: Res) -> str:
    """The distance from the paper's regime: the model's size, the training length, the error still
    falling, the gap's course over training."""
    runs = [r for r in res.values() if r.get("stage") == "main"]
    ends = [convergence(d, rec) for rec in runs]
    epe = [e for e, _, _ in ends if e is not None]
    rel = [r for _, r, _ in ends if r is not None]
    if not runs or not epe:
        return ""
    from stepreg.adapters.raft_stereo import RAFTStereo, RAFTStereoConfig

    config = runs[0]["settings"]["config"]
    params = sum(p.numel() for p in RAFTStereo(getattr(RAFTStereoConfig, config)()).parameters())
    gaps = ", ".join(f"{fmt(primary_test(d, res, step)['stat']['mean'], 3, True)} at step {step:,}"
                     for step in d.eval_at[1:])
    met = sum(m for _, _, m in ends)
    return (f"Scale: these are {params / 1e3:.0f}k-parameter RAFT-Stereos (the `{config}` configuration) after "
            f"{d.study_steps:,} CPU steps on synthetic scenes (in-domain EPE {min(epe):.1f}–{max(epe):.1f} px, still "
            f"improving {min(rel):.0%}–{max(rel):.0%} between steps {d.eval_at[-2]:,} and {d.eval_at[-1]:,}; {met} of "
            f"{len(runs)} met the project's convergence rule), and the primary gap changed with training: {gaps}. "
            f"The paper's regime is {PAPER_REGIME}: this result neither confirms nor contradicts the paper at its scale.")


def arm_lrs(res: Res, arm: str) -> List[float]:
    """The learning rates an arm's study runs (main and secondary) trained at: its tuned one."""
    return sorted({r["lr"] for r in res.values() if r.get("arm") == arm and r.get("stage") in ("main", "secondary")})


def learning_rates(res: Res, arms: tuple) -> str:
    """``"ros_dcb lr 0.003, baseline lr 0.002"``: each arm's tuned learning rate."""
    return ", ".join(f"{arm} lr {'/'.join(f'{x:g}' for x in arm_lrs(res, arm))}" for arm in arms if arm_lrs(res, arm))


def early_caveat(d: Design, res: Res) -> str:
    """Beside a lead at the first evaluation point: the arms were tuned apart, on that horizon."""
    return (f"The arms were tuned separately and train at different learning rates ({learning_rates(res, ('ros_dcb', 'baseline'))}), "
            f"each chosen for its ratio at step {d.tune_steps} of the tuning runs, close to the step-{d.eval_at[0]} "
            "point: an early lead may be the learning rate's as much as the objective's.")


def increment_changes(res: Res, a: str, b: str) -> str:
    """What arm ``a`` changes over arm ``b``: the objective's fields that differ, the SRU and the learning rate."""
    def one(arm):
        return next((r for r in res.values() if r.get("arm") == arm and r.get("stage") in ("main", "secondary")), None)
    ra, rb = one(a), one(b)
    if not ra or not rb:
        return ""
    ca, cb = ra["objective_config"], rb["objective_config"]
    changed = [f"{k} {cb[k]!s} → {ca[k]!s}" for k in ca if ca.get(k) != cb.get(k)]
    if ra.get("sru") != rb.get("sru"):
        changed.append("the SRU attached" if ra.get("sru") else "the SRU removed")
    if arm_lrs(res, a) != arm_lrs(res, b):
        changed.append(f"the learning rate ({learning_rates(res, (a, b))})")
    return "; ".join(changed)


def outcome(d: Design, res: Res, complete_main: bool) -> List[str]:
    """The study's result in a few lines (the top of REPORT.md and ``docs/_generated/v3.md``): the
    primary endpoint with its interval and the decision, then the secondary comparisons that
    survive Holm within their family."""
    t = primary_test(d, res)
    s, n_all = t["stat"], len(d.study_seeds)
    if s["n"] < 2:
        return ["No pair of the main comparison has finished yet."]
    state = "final" if complete_main else f"provisional, {s['n']} of {n_all} pairs"
    lines = [f"* Primary endpoint ({state}): ros_dcb − baseline, shifted-domain ratio at step {d.study_steps}: "
             f"Δ = {fmt(s['mean'], 3, True)}, 95 % paired t interval {interval(s)}, p = {fmt_p(s['p'])} "
             f"({s['n']} pairs). Decision by PLAN.md's rule: "
             + (decide(s) if complete_main else f"not made yet (it would read {decide(s)})") + "."]
    if complete_main:
        lines += [f"* {x}" for x in (direction_line(s), scale_line(d, res)) if x]
    for key, tests in families(d, res).items():
        family_rows(tests)  # sets each tested member's Holm p
        tested = [x for x in tests if x.get("holm") is not None]
        hits = [x for x in tested if x["holm"] < 0.05]
        if not tested:
            continue
        said = "; ".join(f"{x['name']} Δ = {fmt(x['stat']['mean'], x['digits'], True)} (Holm p = {fmt_p(x['holm'])})"
                         for x in hits) or "none"
        early = [x for x in hits if x["name"].endswith(f"at step {d.eval_at[0]}")]
        lines.append(f"* Family {key} ({len(tested)} tests): significant after Holm: {said}."
                     + (" " + early_caveat(d, res) if early else ""))
    return lines


def secondary_reading(d: Design, res: Res) -> List[str]:
    """Family M's members that survive Holm, by direction (secondary: they do not change the
    decision, which PLAN.md bases on the primary endpoint alone)."""
    tests = families(d, res)["M"]
    family_rows(tests)
    hits = [t for t in tests if survives(t)]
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
        changes = increment_changes(res, a, b)
        said.append(f"{title}" + (f" (which changes: {changes})" if changes else "") + ": " + ", ".join(
            f"{t['set']} ratio Δ = {fmt(t['stat']['mean'], 3, True)} {interval(t['stat'])}" for t in mine))
    hits = [t for t in tests if survives(t)]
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
    hits = [t for t in tests if survives(t)]
    if not hits:
        return [f"DAPE's estimator input ({len(d.dape_seeds)} seeds): no difference between image only and image + "
                "disparity survives Holm."]
    said = "; ".join(f"{t['name'].split(': ')[1]} {t['stat']['mean']:+.3f} (Holm p = {fmt_p(t['holm'])})" for t in hits)
    side = ("the image-only estimator (`EdgeEstimator('rgb')`) gave the better pseudo labels"
            if all(t["stat"]["mean"] > 0 for t in hits) else
            "image + disparity (`EdgeEstimator('rgb_disp')`, the paper's) gave the better pseudo labels"
            if all(t["stat"]["mean"] < 0 for t in hits) else "the inputs differ in opposite directions")
    epe = [value(res[r["stereo_model"].rsplit("/", 1)[0]], None, "target", "epe") for k, r in res.items()
           if r.get("stage") == "dape" and r.get("stereo_model", "").rsplit("/", 1)[0] in res]
    caveat = (f" This rests on {len(d.dape_seeds)} seeds (df = {len(d.dape_seeds) - 1}), and the disparities the "
              f"estimator read came from stereo models with a shifted-domain EPE of {min(epe):.1f}–{max(epe):.1f} px "
              "(far from the paper's fine-tuned models)" if epe else "")
    if "image-only" in side:
        return [f"DAPE's estimator input ({len(d.dape_seeds)} seeds, rgb − rgb_disp on the target scenes): {side}: "
                f"{said}: the reverse of the paper's Table VII.{caveat}{'; ' if caveat else ' '}with these "
                "early-training stereo models the disparity input did not help the edges."]
    return [f"DAPE's estimator input ({len(d.dape_seeds)} seeds): {side}: {said}.{caveat}{'.' if caveat else ''}"]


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
        out += [x for x in (direction_line(primary["stat"]), sensitivity_line(primary), scale_line(d, res)) if x]
        out += secondary_reading(d, res) + arms_reading(d, res)
    return out + dape_reading(d, res)
