"""Weights of the objective (docs/losses.md): the Disparity Clip-Balanced (DCB) weight, a
detached constant of each step, and the per-update sequence weights."""
from __future__ import annotations

import math
from typing import List

import torch

from ._checks import integer, non_negative, one_of, positive, real

__all__ = ["balanced_weight", "sequence_weights", "GAMMA_SCHEDULES"]

#: How the sequence weights decay: ``gamma ** (n - i - 1)`` ("power") or the same with gamma scaled to the number of updates ("normalized").
GAMMA_SCHEDULES = ("power", "normalized")


def balanced_weight(x: torch.Tensor, h: float = 0.5, max_weight: float = 1.5) -> torch.Tensor:
    """DCB weight ``clip(|x|^(-h), 0, max_weight)``, detached.

    Args:
        x: residual (pixels of disparity), any shape and floating dtype.
        h: exponent (>= 0); 0.5 in the paper. ``h = 0`` gives
            ``min(1, max_weight)`` everywhere, i.e. plain (unweighted) losses.
        max_weight: the cap (> 0); 1.5 in the paper.

    Returns:
        float32 tensor of ``x``'s shape, in ``(0, max_weight]`` for finite x:
        exactly ``max_weight`` for ``|x| <= max_weight^(-1/h)`` (x = 0 included,
        never NaN), non-increasing in ``|x|``, even in x. No gradient flows
        through it.

    Examples:
        >>> import torch
        >>> from stepreg import balanced_weight
        >>> balanced_weight(torch.tensor([0.0, 0.25, 4.0, -16.0]))  # 1.5 cap, then |x|^-0.5
        tensor([1.5000, 1.5000, 0.5000, 0.2500])
    """
    real("x", x)
    h = non_negative("h", h)
    max_weight = positive("max_weight", max_weight)
    ax = x.detach().float().abs()
    if h == 0.0:
        return torch.full_like(ax, min(1.0, max_weight))
    log_threshold = -math.log(max_weight) / h  # |x| at which |x|^(-h) == max_weight
    threshold = math.exp(min(max(log_threshold, -700.0), 700.0))
    w = ax.pow(-h).clamp_max(max_weight)
    return torch.where(ax <= threshold, torch.full_like(ax, max_weight), w)


def sequence_weights(n: int, gamma: float = 0.9, schedule: str = "power") -> List[float]:
    """Weights of the N per-update terms, oldest first (index i = 0 .. N-1).

    ``"power"`` (the paper): ``gamma^(N-1-i)``. ``"normalized"`` (RAFT-Stereo's,
    IGEV-Stereo's and SR-Stereo's code): ``gamma' = gamma^(15/(N-1))``,
    weight ``gamma'^(N-1-i)``, so the first update gets ``gamma^15`` whatever
    N. For N = 1 both give ``[1.0]`` (the published code divides by zero there).

    Examples:
        >>> from stepreg import sequence_weights
        >>> [round(w, 3) for w in sequence_weights(3, 0.9)]
        [0.81, 0.9, 1.0]
        >>> round(sequence_weights(3, 0.9, "normalized")[0], 4)  # 0.9^15 whatever N
        0.2059
    """
    n = integer("n", n, low=1)
    gamma = positive("gamma", gamma)
    one_of("schedule", schedule, GAMMA_SCHEDULES)
    if n == 1:
        return [1.0]
    base = gamma if schedule == "power" else gamma ** (15.0 / (n - 1))
    return [base ** (n - 1 - i) for i in range(n)]
