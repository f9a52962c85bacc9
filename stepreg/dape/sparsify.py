"""Sparsification of dense target-domain ground truth for DAPE fine-tuning."""
from __future__ import annotations

from typing import Optional

import torch

from stepreg import _checks

__all__ = ["sparsify"]


def sparsify(
    valid: torch.Tensor,
    edge_map: torch.Tensor,
    *,
    t: float = 0.25,
    keep: float = 0.5,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Thin the target-domain ground truth for DAPE fine-tuning.

    A pixel stays valid when it is valid (``>= 0.5`` if float), its edge
    value is ``< t`` and a uniform draw ``torch.rand(valid.shape, generator=generator) < keep``
    accepts it (the authors: ``<= 0.5``; ``<`` here, so ``keep = 0`` keeps nothing).

    Args:
        valid: validity mask, bool or float, any shape (``[H, W]``,
            ``[B, H, W]``, ``[B, 1, H, W]``).
        edge_map: edge map of ``valid``'s shape, or of that shape with one
            size-1 dimension added or removed (``[1, H, W]`` vs ``[H, W]``,
            ``[B, 1, H, W]`` vs ``[B, H, W]``).
        keep: probability of keeping each remaining pixel, in ``[0, 1]``.
        generator: draws the random numbers (must live on ``valid``'s
            device); the result is deterministic for a given generator state.

    Returns:
        bool mask of ``valid``'s shape.

    Example:
        >>> import torch
        >>> valid = torch.ones(1, 1, 4, 4, dtype=torch.bool)
        >>> edge = torch.zeros(1, 1, 4, 4)
        >>> edge[..., 0] = 1.0                                    # the first column is an edge
        >>> kept = sparsify(valid, edge, keep=1.0)
        >>> kept[0, 0, 0]
        tensor([False,  True,  True,  True])
        >>> g = torch.Generator().manual_seed(0)
        >>> int(sparsify(valid, torch.zeros(1, 1, 4, 4), keep=0.5, generator=g).sum()) < 16
        True
    """
    t = _checks.number("t", t)
    keep = _checks.number("keep", keep, low=0.0, high=1.0)
    if edge_map.shape != valid.shape:
        if _checks.dropped_singleton(edge_map.shape, valid.shape) is None \
                and _checks.dropped_singleton(valid.shape, edge_map.shape) is None:
            raise ValueError(f"edge_map must have valid's shape {tuple(valid.shape)}, got {tuple(edge_map.shape)}")
        edge_map = edge_map.reshape(valid.shape)
    base = valid if valid.dtype == torch.bool else valid.float() >= 0.5
    draw = torch.rand(valid.shape, generator=generator, device=valid.device)
    return base & (edge_map.float() < t) & (draw < keep)
