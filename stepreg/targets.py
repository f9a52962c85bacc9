"""Regression Objective Segment (ROS): per-update regression targets (docs/losses.md), and the
ground truth brought to the update resolution. Disparities are positive, in pixels of the
map's own resolution."""
from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F

from ._checks import as_bool_mask, broadcasts_to, compute_dtype, image_map, one_of, positive, real, valid_mask

__all__ = ["segment_targets", "clip_targets", "downsample_disparity", "DOWNSAMPLE_MODES"]

#: How ground truth is brought to the low resolution: bilinear, or a mean over valid pixels.
DOWNSAMPLE_MODES = ("bilinear", "masked_mean")


def segment_targets(prev: torch.Tensor, gt: torch.Tensor, m: float, span: float = 6.0) -> torch.Tensor:
    """Full-resolution ROS target ``prev + clip(gt - prev, -span*m, span*m)``.

    Args:
        prev: the prediction before this update, any shape (e.g. [B,1,H,W]);
            it is detached (the target is a constant of the step).
        gt: ground-truth disparity, broadcastable to ``prev``'s shape without changing it
            (``[B,H,W]`` against ``[B,1,H,W]`` would give ``[B,B,H,W]``: ``ValueError``).
        m: clip-range unit (the paper's m; 5 for RAFT-Stereo, 2 for IGEV-Stereo).
        span: the step in units of m (6 in the paper).

    Returns:
        A detached float32 tensor (float64 when an input is float64) of ``prev``'s
        shape, the one the losses' plain formulation uses: equals ``gt`` wherever
        ``|gt - prev| <= span*m`` and lies exactly ``span*m`` from ``prev``
        towards ``gt`` elsewhere.

    Examples:
        >>> import torch
        >>> from stepreg import segment_targets
        >>> prev, gt = torch.zeros(3), torch.tensor([4.0, 12.0, -40.0])
        >>> segment_targets(prev, gt, m=2.0, span=6.0)  # each step at most 6m = 12 px towards gt
        tensor([  4.,  12., -12.])
    """
    reach = positive("m", m) * positive("span", span)
    broadcasts_to("gt", gt, "prev", real("prev", prev))
    dtype = compute_dtype(prev, gt)
    prev = prev.detach().to(dtype)
    return prev + torch.clamp(gt.detach().to(dtype) - prev, -reach, reach)


def clip_targets(prev_low: torch.Tensor, gt_low: torch.Tensor, m: float, span: float = 1.5) -> torch.Tensor:
    """Low-resolution ROS target of an update: ``clip(gt_low - prev_low, -span*m, span*m)``.

    Args:
        prev_low: the low-resolution disparity before the update [B,1,h,w]
            (low-resolution pixels); detached.
        gt_low: ground truth at the same resolution (see :func:`downsample_disparity`),
            broadcastable to ``prev_low``'s shape without changing it (else ``ValueError``).
        m: clip-range unit; span: bound in units of m (1.5 in the paper).

    Returns:
        The target for the update Δd (not for the disparity), detached float32
        (float64 when an input is float64) of ``prev_low``'s shape, bounded by
        ``span*m`` in absolute value; what the losses' low-resolution term uses.

    Examples:
        >>> import torch
        >>> from stepreg import clip_targets
        >>> clip_targets(torch.zeros(3), torch.tensor([1.0, 5.0, -5.0]), m=2.0)  # within 1.5m = 3 px
        tensor([ 1.,  3., -3.])
    """
    reach = positive("m", m) * positive("span", span)
    broadcasts_to("gt_low", gt_low, "prev_low", real("prev_low", prev_low))
    dtype = compute_dtype(prev_low, gt_low)
    return torch.clamp(gt_low.detach().to(dtype) - prev_low.detach().to(dtype), -reach, reach)


def downsample_disparity(
    gt: torch.Tensor,
    size: Tuple[int, int],
    valid: torch.Tensor | None = None,
    mode: str = "masked_mean",
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Ground truth at the update resolution, in low-resolution pixels.

    Args:
        gt: full-resolution disparity [B,1,H,W] (pixels at full resolution).
        size: ``(h, w)`` of the low-resolution grid, ints >= 0.
        valid: [B,1,H,W] or [B,H,W] mask (bool, or float where >= 0.5 is
            valid); None = every finite pixel is valid.
        mode: ``"bilinear"``: the authors' code (torchvision ``Resize``):
            ``F.interpolate(gt, size, mode="bilinear", align_corners=False,
            antialias=True)`` on the ground truth *as given*, invalid finite
            values included (non-finite ones are replaced by 0 first, which
            that code would turn into NaN); the valid mask is resized the same
            way as 0/1 floats and a low-res pixel is valid where the result is
            > 0. Right for dense ground truth. ``"masked_mean"``: area average
            over the valid pixels only (invalid ones neither count nor blur in);
            a low-res pixel is valid when any of its pixels is. Use it for
            sparse ground truth (KITTI's lidar, 0 = invalid).

    Returns:
        ``(gt_low, valid_low)``: gt_low float32 [B,1,h,w] divided by the width
        ratio ``W / w``; valid_low bool [B,1,h,w]. Where either grid is empty
        (B, H, W, h or w is 0) no pixel is valid: gt_low is 0 and valid_low false.
    """
    gt = image_map("gt", gt)
    one_of("mode", mode, DOWNSAMPLE_MODES)
    if (not isinstance(size, (tuple, list)) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in size)):
        raise ValueError(f"size must be (h, w) with ints >= 0, got {size!r}")
    valid = valid_mask(valid, gt)
    gt = gt.detach().float()
    if gt.numel() == 0 or size[0] * size[1] == 0:  # nothing to average from, or nothing to average into
        low = torch.zeros((gt.shape[0], 1) + tuple(size), device=gt.device)
        return low, low.bool()
    mask = as_bool_mask(valid, gt) & torch.isfinite(gt)
    gt = torch.nan_to_num(gt, nan=0.0, posinf=0.0, neginf=0.0)
    scale = gt.shape[-1] / size[1]
    mask_f = mask.float()
    if mode == "bilinear":
        resize = dict(size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
        gt_low = F.interpolate(gt, **resize) / scale
        valid_low = F.interpolate(mask_f, **resize) > 0
        return gt_low, valid_low
    num = F.adaptive_avg_pool2d(torch.where(mask, gt, torch.zeros((), device=gt.device)), size)
    den = F.adaptive_avg_pool2d(mask_f, size)
    valid_low = den > 0
    gt_low = torch.where(valid_low, num / den.clamp_min(1e-12), torch.zeros((), device=gt.device)) / scale
    return gt_low, valid_low
