"""Paired t intervals and tests (Student's t from :mod:`scipy.stats`, the benchmarks' extra) and
Holm's step-down adjustment: what every family of comparisons in the study reports use; the
distribution-free checks of a paired difference (exact Wilcoxon, sign test, Hodges–Lehmann,
a bootstrap over the pairs) that the reports give as sensitivity checks."""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import numpy as np
from scipy import stats as _stats

__all__ = ["paired_t", "holm", "wilcoxon", "sensitivity"]


def paired_t(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Dict[str, Optional[float]]:
    """Paired differences ``a - b`` (same seed): mean, sample std, n, the two-sided ``level``
    t interval, t and the two-sided p-value (None where n < 2 or the spread is 0)."""
    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    n = int(diff.size)
    out: Dict[str, Optional[float]] = {"n": n, "mean": float(diff.mean()) if n else None, "std": None,
                                       "lo": None, "hi": None, "t": None, "p": None}
    if n < 2:
        return out
    std = float(diff.std(ddof=1))
    out["std"] = std
    if std == 0.0:
        return out
    se = std / math.sqrt(n)
    q = float(_stats.t.ppf(0.5 + level / 2.0, n - 1))
    t = out["mean"] / se
    out.update(lo=out["mean"] - q * se, hi=out["mean"] + q * se, t=t, p=float(2.0 * _stats.t.sf(abs(t), n - 1)))
    return out


def holm(pvalues: Sequence[Optional[float]]) -> List[Optional[float]]:
    """Holm's step-down adjusted p-values (family-wise error), in the input order; None stays
    None and does not count towards the family's size."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    m = len(idx)
    out: List[Optional[float]] = [None] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda i: pvalues[i])):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        out[i] = running
    return out


def wilcoxon(diffs: Sequence[float]) -> Optional[float]:
    """The exact two-sided Wilcoxon signed-rank p of paired differences (zeros dropped); None
    without a non-zero difference."""
    diffs = [float(x) for x in diffs if x != 0]
    return float(_stats.wilcoxon(diffs, method="exact").pvalue) if diffs else None


def sensitivity(diffs: Sequence[float], level: float = 0.95, resamples: int = 20000,
                seed: int = 0) -> Dict[str, Optional[float]]:
    """Distribution-free checks of paired differences ``diffs``: the exact Wilcoxon p; the sign
    test (``positive`` of ``n`` non-zero differences, exact binomial p); the Hodges–Lehmann
    estimate (median of the Walsh averages) with its exact ``level`` interval (order statistics
    of the Walsh averages at the Wilcoxon critical value); and a percentile bootstrap interval
    of the mean over the pairs (``resamples`` draws, fixed ``seed``)."""
    d = np.asarray([x for x in diffs if x != 0], dtype=np.float64)
    n = int(d.size)
    out: Dict[str, Optional[float]] = {"n": n, "wilcoxon": wilcoxon(d), "positive": int((d > 0).sum()),
                                       "sign_p": None, "hl": None, "hl_lo": None, "hl_hi": None,
                                       "boot_lo": None, "boot_hi": None}
    if n == 0:
        return out
    out["sign_p"] = float(_stats.binomtest(out["positive"], n, 0.5).pvalue)
    walsh = np.sort([(d[i] + d[j]) / 2.0 for i in range(n) for j in range(i, n)])
    out["hl"] = float(np.median(walsh))
    # the exact null distribution of the signed-rank statistic: counts of subsets of 1..n by rank sum
    counts = np.zeros(n * (n + 1) // 2 + 1)
    counts[0] = 1.0
    for r in range(1, n + 1):
        counts[r:] = counts[r:] + counts[:-r].copy()
    cdf = np.cumsum(counts) / counts.sum()
    k = int(np.searchsorted(cdf, (1.0 - level) / 2.0, side="right"))  # P(T <= k - 1) <= alpha / 2
    if 0 < k <= walsh.size // 2:
        out["hl_lo"], out["hl_hi"] = float(walsh[k - 1]), float(walsh[walsh.size - k])
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
    out["boot_lo"], out["boot_hi"] = (float(q) for q in np.quantile(means, [(1 - level) / 2, (1 + level) / 2]))
    return out
