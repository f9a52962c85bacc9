"""From IGEV-Stereo's volumes and low-resolution maps to disparities.

Follows upstream's ``disparity_regression`` (soft-argmin over the volume's
planes) and ``context_upsample`` (the learned x4 upsampling), both in
``core/submodule.py``.  Disparities are positive, in pixels of the resolution
they live at.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["disparity_regression", "context_upsample"]


def disparity_regression(prob: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Soft-argmin: expected disparity ``sum_d d * prob[:, d]``.

    ``[B, D, H, W]`` probabilities -> ``[B, 1, H, W]`` disparity (pixels of this
    resolution).
    """
    values = torch.arange(max_disp, dtype=prob.dtype, device=prob.device).view(1, max_disp, 1, 1)
    return torch.sum(prob * values, dim=1, keepdim=True)


def context_upsample(disp_low: torch.Tensor, up_weights: torch.Tensor) -> torch.Tensor:
    """Upsample x4 as a weighted sum over each pixel's 3x3 low-resolution neighbourhood.

    Args:
        disp_low: ``[B, 1, h, w]`` (already scaled to full-resolution pixels).
        up_weights: ``[B, 9, 4h, 4w]`` weights (a softmax over the 9 neighbours).

    Returns:
        ``[B, 4h, 4w]`` (no channel dimension, as upstream).
    """
    b, c, h, w = disp_low.shape
    neighbours = F.unfold(disp_low, kernel_size=3, stride=1, padding=1).reshape(b, -1, h, w)
    neighbours = F.interpolate(neighbours, size=(4 * h, 4 * w), mode="nearest").reshape(b, 9, 4 * h, 4 * w)
    return (neighbours * up_weights).sum(dim=1)
