"""Comparisons of recorded estimates and updates, measured on a model's own tensors: whether
each update is additive on its estimate (:func:`first_nonadditive`, :func:`same_estimate`),
where an appended prediction sits (:func:`appended_last`), and the cosine they share
(:func:`cosine`). Used by the update hooks (:mod:`stepreg.hooks`, which re-exports them) and by
the adapters' probe and wrapper; torch only."""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

__all__ = ["first_nonadditive", "same_estimate", "cosine", "appended_last", "nonadditive_message"]


@torch.no_grad()
def first_nonadditive(prevs: Sequence[torch.Tensor], deltas: Sequence[torch.Tensor]) -> Optional[int]:
    """The first update ``k`` whose result is not the next estimate
    (``prevs[k] + deltas[k] != prevs[k + 1]`` beyond float tolerance, or another
    shape), or None when every update is additive. What a block returns in the
    position of the update must be the update *added* to the estimate (not, e.g.,
    a scale factor); one host sync per update."""
    for k in range(len(prevs) - 1):
        if not same_estimate(prevs[k + 1], prevs[k] + deltas[k].detach()):
            return k
    return None


@torch.no_grad()
def same_estimate(got: torch.Tensor, expected: torch.Tensor) -> bool:
    """Whether two estimates are the same (shape, and every value within 1e-3 relative,
    1e-3 absolute); non-finite values tell nothing and pass. One host sync."""
    if got.shape != expected.shape:
        return False
    got, expected = got.float(), expected.float()
    close = (got - expected).abs() <= 1e-3 * (1.0 + expected.abs())
    return bool((close | ~torch.isfinite(expected) | ~torch.isfinite(got)).all())


def cosine(pairs: Sequence[Tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """The cosine similarity of two sequences of tensors taken as one vector each:
    ``sum(a * b) / sqrt(sum(a * a) * sum(b * b))`` over every pair, float32, a 0-dim
    tensor (0 for empty or all-zero inputs, no host sync)."""
    num = den_a = den_b = torch.zeros(())
    for a, b in pairs:
        a, b = a.float(), b.float()
        num, den_a, den_b = num + (a * b).sum(), den_a + (a * a).sum(), den_b + (b * b).sum()
    return num / (den_a * den_b).sqrt().clamp_min(1e-12)


@torch.no_grad()
def appended_last(preds: Sequence[torch.Tensor], deltas: Sequence[torch.Tensor]) -> bool:
    """With one prediction more than updates (``len(preds) == len(deltas) + 1``): whether
    the extra one comes after the last update (a refinement step appended it, as DLNR's)
    rather than from an update no hook saw, earlier. The changes between consecutive
    predictions, averaged over every factor x factor cell, are compared with the updates
    under both alignments: update k made prediction k (the extra one last) or prediction
    k + 1; the one whose changes follow the updates better (the larger absolute cosine) decides; ties and a
    single update say "last". Either sign of the predictions. One host sync."""
    n = len(deltas)
    if n < 2:
        return True
    size = tuple(deltas[0].shape[-2:])

    def change(i: int) -> torch.Tensor:
        return F.adaptive_avg_pool2d((preds[i] - preds[i - 1])[:, :1].float(), size)

    def score(offset: int) -> torch.Tensor:
        return cosine([(change(k + offset), deltas[k][:, :1]) for k in range(1, n)]).abs()

    return bool(score(0) >= score(1))


def nonadditive_message(k: int, blocks: Sequence[str]) -> str:
    return (f"update {k} of the update block(s) {list(blocks)} is not additive: the estimate before update {k + 1} "
            f"is not the one before update {k} plus what the block returned as the update (a scale factor, "
            f"another resolution or another output layout?). Pass reader=UpdateReader(...) saying where the "
            f"additive update is, or update_blocks=[...] without that block")
