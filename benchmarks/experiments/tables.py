"""The report's numbers: mean ± std over seeds, paired differences (variant − reference, same
seed) with the paired t-test's p-value, Markdown tables, and the issue's "does a comparison count" rule."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

if TYPE_CHECKING:  # annotations only: benchmarks/recipe.py uses these helpers without the grid
    from .grid import Cell

Res = Dict[str, Dict[str, Any]]  # cell id -> the cell's result JSON


def stats(values: Sequence[float]) -> Tuple[float, float, int]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), (float(v.std(ddof=1)) if v.size > 1 else float("nan")), int(v.size)


def ms(values: Sequence[float], digits: int = 3) -> str:
    if not values:
        return "pending"
    mean, std, n = stats(values)
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if n > 1 else f"{mean:.{digits}f} (1 seed)"


def flag(mean: float, std: float, n: int) -> str:
    """The paired two-sided t-test's p-value of a mean difference over ``n`` seeds (issue 19: the
    earlier "beyond the spread" flag, |mean| > std, is a t > √n, i.e. p < 0.09 at five seeds)."""
    if n < 2 or not np.isfinite(std):
        return "1 seed, spread unknown"
    if std == 0:
        return "no spread"
    from benchmarks.v3.stats import t_cdf

    p = 2.0 * (1.0 - t_cdf(abs(mean) / (std / np.sqrt(n)), n - 1))
    return f"p = {p:.2f}"


def diff(pairs: Sequence[Tuple[float, float]], digits: int = 3) -> str:
    """Paired differences (variant − reference, same seed): mean ± std over seeds and the paired t-test's p."""
    if not pairs:
        return "pending"
    mean, std, n = stats([a - b for a, b in pairs])
    if n < 2:
        return f"{mean:+.{digits}f} ({flag(mean, std, n)})"
    return f"{mean:+.{digits}f} ± {std:.{digits}f} ({flag(mean, std, n)})"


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
