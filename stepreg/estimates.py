"""Comparisons of a model's recorded estimates, updates and predictions (torch only): how a block's
output changes the estimate (:data:`RELATIONS`), and the tests on them; the ``bool`` ones read values
back, so they decide facts once, never a training step's path."""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

__all__ = ["RELATIONS", "additive_update", "block_output", "same_estimate", "cosine", "appended_last"]

#: How a block's output changes the estimate: next = estimate + out ("add"), estimate * out ("mul"),
#: out ("replace"); "effective" when none of them fits (the update is then the change of the estimate).
RELATIONS = ("add", "mul", "replace", "effective")
_SCALE_EPS = 1e-6  # |estimate| below it: a scale cannot move it (the scale is left alone there)


def additive_update(relation: str, prev: torch.Tensor, out: torch.Tensor,
                    next_prev: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The additive update of a call that read ``prev`` and returned ``out``: ``out`` ("add"),
    ``prev * (out - 1)`` ("mul"), ``out - prev`` ("replace"), or ``next_prev - prev`` with the gradient
    of ``out`` ("effective"; ``ValueError`` without ``next_prev``)."""
    if relation == "add":
        return out
    if relation == "mul":
        return prev * (out - 1)
    if relation == "replace":
        return out - prev
    if relation == "effective":
        if next_prev is None:
            raise ValueError("an effective update needs the next estimate")
        return out + (next_prev - prev - out).detach()
    raise ValueError(f"relation must be one of {RELATIONS}, got {relation!r}")


def block_output(relation: str, prev: torch.Tensor, update: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """What a block returns so that its call makes the additive ``update`` on ``prev``: the inverse
    of :func:`additive_update` ("add": ``update``; "mul": ``1 + update / prev``, where the estimate
    is ~0 the block's own ``out`` is kept; "replace": ``prev + update``)."""
    if relation == "add":
        return update
    if relation == "mul":
        safe = prev.abs() > _SCALE_EPS
        return torch.where(safe, 1 + update / torch.where(safe, prev, torch.ones_like(prev)), out)
    if relation == "replace":
        return prev + update
    raise ValueError(f"a block whose relation is {relation!r} has no output for a given update")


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
    """The cosine similarity of two sequences of tensors taken as one vector each, over every
    pair: a float32 0-dim tensor (0 for empty or all-zero inputs, no host sync)."""
    num = den_a = den_b = torch.zeros(())
    for a, b in pairs:
        a, b = a.float(), b.float()
        num, den_a, den_b = num + (a * b).sum(), den_a + (a * a).sum(), den_b + (b * b).sum()
    return num / (den_a * den_b).sqrt().clamp_min(1e-12)


@torch.no_grad()
def appended_last(preds: Sequence[torch.Tensor], deltas: Sequence[torch.Tensor]) -> bool:
    """With one prediction more than updates: whether the extra one comes after the last update
    (a refinement appended it, as DLNR's), by which alignment of the predictions' pooled changes
    with the updates has the larger absolute cosine; ties and a single update say "last"."""
    n = len(deltas)
    if n < 2:
        return True
    size = tuple(deltas[0].shape[-2:])

    def score(offset: int) -> torch.Tensor:  # the predictions' pooled changes against the updates
        return cosine([(F.adaptive_avg_pool2d((preds[i] - preds[i - 1])[:, :1].float(), size),
                        deltas[i - offset][:, :1]) for i in range(1 + offset, n + offset)]).abs()

    return bool(score(0) >= score(1))
