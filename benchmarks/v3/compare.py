"""The v3 study's comparisons, from the result JSONs: reading them (``load``, ``value``,
``pairs``), PLAN.md's failure rule and decision rule, the paired tests of each family with Holm
within the family, the project's convergence rule, and the number formats every section shares."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from . import runs as R
from .design import SET_TITLES, Design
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


def survives(t: Dict[str, Any]) -> bool:
    """Whether a family member is significant after Holm (0.05)."""
    return t.get("holm") is not None and t["holm"] < 0.05


# Family S: the secondary arms' increments, each arm against the one it adds to
INCREMENTS = {("ros_target", "baseline"): "ROS targets alone over the baseline",
              ("ros_dcb", "ros_target"): "ros_dcb over ros_target (DCB and the rest of the paper's preset)",
              ("sru", "ros_dcb"): "the SRU's own increment (sru − ros_dcb)"}


# --------------------------------------------------------------------------- the families and the convergence rule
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
    fam_s = [{**training_test(res, f"{a} − {b}, {SET_TITLES[ds].split(' (')[0]} ratio", a, b, d.secondary_seeds,
                              final, ds, "ratio"), "arms": (a, b), "set": SET_TITLES[ds].split(" (")[0]}
             for a, b in INCREMENTS
             for ds in ("target", "in_domain")]
    fam_d = []
    for key in ("precision", "recall", "f1"):
        rows = pairs(res, "dape/rgb", "dape/rgb_disp", d.dape_seeds, lambda r: r["target_quality"][key])
        a, b = [x for _, x, _ in rows], [y for _, _, y in rows]
        fam_d.append({"name": f"rgb − rgb_disp: {key} at t = 0.25", "stat": paired_t(a, b), "rows": rows, "digits": 3})
    return {"M": fam_m, "T": fam_t, "S": fam_s, "D": fam_d}


def convergence(d: Design, rec: Dict[str, Any]) -> Tuple[Optional[float], Optional[float], bool]:
    """A run's final in-domain EPE, its relative improvement over the last third (steps 2,000 →
    3,000) and whether it meets the project's rule (EPE ≤ 1 px and < 5 % improvement)."""
    end, mid = value(rec, None, "in_domain", "epe"), value(rec, d.eval_at[-2], "in_domain", "epe")
    rel = (mid - end) / mid if mid and end is not None else None
    return end, rel, bool(end is not None and end <= 1.0 and rel is not None and rel < 0.05)
