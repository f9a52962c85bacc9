"""Flow fields of RAFT-Stereo: the pixel grid and the upsampling to full resolution.

Follows upstream's ``core/utils/utils.py`` (``coords_grid``, ``upflow8``) and
``RAFTStereo.upsample_flow`` (``core/raft_stereo.py``).  A flow is a
``[B, D, h, w]`` field in pixels of the resolution it lives at; for stereo its
x channel is ``-disparity`` and its y channel is 0.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["coords_grid", "convex_upsample", "bilinear_upsample_flow"]


def coords_grid(
    batch: int,
    height: int,
    width: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Pixel coordinate grid ``[batch, 2, height, width]`` (``dtype``, float32 by default).

    Channel 0 holds the column index x, channel 1 the row index y.
    """
    ys = torch.arange(height, dtype=dtype, device=device)
    xs = torch.arange(width, dtype=dtype, device=device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack((grid_x, grid_y), dim=0)
    return grid.unsqueeze(0).repeat(batch, 1, 1, 1)


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """Upsample a low-resolution field by a learned convex combination.

    Every full-resolution pixel is a softmax-weighted average of the 3x3
    low-resolution neighbourhood of its parent pixel, the field being scaled by
    ``factor`` first (so pixel units follow the resolution).

    Args:
        flow: ``[B, D, h, w]`` field in pixels at the low resolution.
        mask: ``[B, 9 * factor**2, h, w]`` logits (channel layout
            ``(neighbour, sub-row, sub-column)``, as produced by RAFT's mask head).
        factor: upsampling factor (``2 ** n_downsample``).

    Returns:
        ``[B, D, factor * h, factor * w]`` field in pixels at the full resolution.
    """
    batch, dim, height, width = flow.shape
    weights = mask.view(batch, 1, 9, factor, factor, height, width)
    weights = torch.softmax(weights, dim=2)

    # The 3x3 neighbourhood of every low-resolution pixel, as 9 channels.
    neighbours = F.unfold(factor * flow, kernel_size=(3, 3), padding=1)
    neighbours = neighbours.view(batch, dim, 9, 1, 1, height, width)

    up = torch.sum(weights * neighbours, dim=2)  # [B, D, f, f, h, w]
    # Interleave sub-pixels: [B, D, h, f, w, f] -> [B, D, h*f, w*f].
    up = up.permute(0, 1, 4, 2, 5, 3)
    return up.reshape(batch, dim, factor * height, factor * width)


def bilinear_upsample_flow(flow: torch.Tensor, factor: int) -> torch.Tensor:
    """Bilinear (``align_corners=True``) upsampling of a flow field by ``factor``.

    ``[B, D, h, w] -> [B, D, factor*h, factor*w]``; values are multiplied by
    ``factor`` so that they stay in pixels of the output resolution.
    """
    size = (factor * flow.shape[2], factor * flow.shape[3])
    return factor * F.interpolate(flow, size=size, mode="bilinear", align_corners=True)
