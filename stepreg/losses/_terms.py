"""The terms the losses are made of, shared by :mod:`.sequence` and :mod:`.stepwise`:
input checks, the combined valid mask, the full-resolution sequence terms, the
init term and the low-resolution terms; each runs the fused sweep of
:mod:`._fused` or its plain autograd formulation (``fused`` argument)."""
from __future__ import annotations

from typing import List, Sequence, Union

import torch

from .. import _checks
from ..distributed import CountReduce, inverse_count
from ..targets import downsample_disparity
from ..weights import balanced_weight, sequence_weights
from ._fused import FullResSpec, FusedFullResLoss, FusedSmoothL1, full_res_plain, smooth_l1_plain
from .config import StepwiseConfig

Predictions = Union[torch.Tensor, Sequence[torch.Tensor]]


def as_sequence(name: str, preds: Predictions) -> List[torch.Tensor]:
    if isinstance(preds, torch.Tensor):
        if preds.dim() != 5 or preds.shape[2] != 1:
            raise ValueError(f"{name} as one tensor must have shape [N,B,1,H,W], got {list(preds.shape)}")
        if preds.shape[0] == 0:
            raise ValueError(f"{name} must hold at least one prediction, got N = 0 (shape {list(preds.shape)})")
        return list(preds.unbind(0))
    preds = list(preds)
    if not preds:
        raise ValueError(f"{name} must hold at least one prediction, got an empty sequence")
    for i, p in enumerate(preds):
        if not isinstance(p, torch.Tensor) or p.dim() != 4 or p.shape[1] != 1:
            shape = list(p.shape) if isinstance(p, torch.Tensor) else type(p).__name__
            raise ValueError(f"{name}[{i}] must have shape [B,1,H,W], got {shape}")
        if p.shape != preds[0].shape:
            raise ValueError(f"{name}[{i}] has shape {list(p.shape)} but {name}[0] has {list(preds[0].shape)}")
    return preds


def full_resolution_terms(preds, seq, gt, mask, inv_count, start, spec: FullResSpec, fused: bool):
    """Sum over k of coef_k · mean_valid(w_k · |p_k − target_k|) (see FullResSpec)."""
    if not fused:
        return full_res_plain(spec, gt, mask, inv_count, start, seq)
    args = (preds,) if isinstance(preds, torch.Tensor) else tuple(seq)
    if len({p.dtype for p in args}) > 1:
        args = tuple(p.float() for p in args)
    return FusedFullResLoss.apply(spec, gt, mask, inv_count, start, *args)


def valid_and_gt(gt: torch.Tensor, valid, max_disp: float, count_reduce: CountReduce = None):
    """Combined mask (valid >= 0.5, finite, |gt| < max_disp), finite gt, 1/count."""
    valid = _checks.valid_mask(valid, gt)
    gt_f = gt.detach().float()
    mask = _checks.as_bool_mask(valid, gt_f) & (gt_f.abs() < max_disp)
    # Only non-finite values need replacing: finite invalid ones are masked away.
    gt_safe = torch.nan_to_num(gt_f, nan=0.0, posinf=0.0, neginf=0.0)
    return mask, gt_safe, inverse_count(mask.sum(), count_reduce)


def init_smooth_l1(init, gt_safe, mask, inv_count, config: StepwiseConfig, fused: bool) -> torch.Tensor:
    """init_coef · mean_valid SmoothL1(w·init − w·gt) (w = DCB of gt − init, or 1)."""
    w = None
    if config.dcb_init and config.h is not None:
        w = balanced_weight(gt_safe - init.detach().float(), config.h, config.max_weight)
    outer = mask.float().mul_(inv_count * config.init_coef)
    fn = FusedSmoothL1.apply if fused else smooth_l1_plain
    return fn(config.beta, (1.0,), init.unsqueeze(0), gt_safe, w, outer, mask)


def low_res_terms(prevs, deltas, gt, mask, config: StepwiseConfig, count_reduce: CountReduce,
                   fused: bool) -> torch.Tensor:
    """sum_k coef_k · mean_valid_low [w ·] SmoothL1(delta_k − clip(gt_low − prev_k, ±low_span·m))."""
    d = deltas if isinstance(deltas, torch.Tensor) else torch.stack(list(deltas))
    p = prevs.detach() if isinstance(prevs, torch.Tensor) else torch.stack([x.detach() for x in prevs])
    p = p.float()
    n = d.shape[0]
    gt_low, valid_low = downsample_disparity(gt, tuple(d.shape[-2:]), mask, config.downsample)
    reach = config.m * config.low_span
    to_gt = gt_low - p
    target = torch.clamp(to_gt, -reach, reach)
    outer = valid_low.float().mul_(inverse_count(valid_low.sum(), count_reduce))
    if config.dcb_low_res and config.h is not None:
        d_const = d.detach().float()
        residual = d_const - target if config.weight_residual == "target" else d_const - to_gt
        outer = balanced_weight(residual, config.h, config.max_weight).mul_(outer)
    coefs = tuple(sequence_weights(n, config.gamma, config.gamma_schedule))
    fn = FusedSmoothL1.apply if fused else smooth_l1_plain
    return fn(config.beta, coefs, d, target, None, outer, valid_low)


def check_low_res(name: str, xs, n: int, gt: torch.Tensor):
    if xs is None:
        raise ValueError(f"{name} is required when config.low_res is True (got None)")
    if isinstance(xs, torch.Tensor):
        if xs.dim() != 5:
            raise ValueError(f"{name} as one tensor must have shape [N,B,1,h,w], got {list(xs.shape)}")
        shapes = [tuple(xs.shape[1:])] * xs.shape[0]
    else:
        shapes = [tuple(x.shape) for x in xs]
    if len(shapes) != n:
        raise ValueError(f"{name} has {len(shapes)} entries but preds has {n}")
    for i, s in enumerate(shapes):
        if len(s) != 4 or s[0] != gt.shape[0] or s[1] != 1 or s != shapes[0]:
            raise ValueError(f"{name}[{i}] must have shape [B={gt.shape[0]},1,h,w] like {name}[0], got {list(s)}")
    return shapes[0]
