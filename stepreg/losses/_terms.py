"""The terms the losses are made of, shared by :mod:`.sequence` and :mod:`.stepwise`:
input checks, the combined valid mask, the full-resolution sequence terms, the
init term and the low-resolution terms, each in plain autograd (float32 inside, float64
for float64 predictions, autocast off; masks by ``torch.where``, so pixels off the mask
get an exact zero gradient whatever they hold)."""
from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F

from .. import _checks
from ..distributed import CountReduce, inverse_count
from ..targets import clip_targets, downsample_disparity, segment_targets
from ..weights import balanced_weight, sequence_weights
from .config import StepwiseConfig

Predictions = Union[torch.Tensor, Sequence[torch.Tensor]]


def as_sequence(name: str, preds: Predictions) -> List[torch.Tensor]:
    if isinstance(preds, torch.Tensor):
        _checks.real(name, preds)
        if preds.dim() != 5 or preds.shape[2] != 1:
            raise ValueError(f"{name} as one tensor must have shape [N,B,1,H,W], got {list(preds.shape)}")
        if preds.shape[0] == 0:
            raise ValueError(f"{name} must hold at least one prediction, got N = 0 (shape {list(preds.shape)})")
        return list(preds.unbind(0))
    preds = list(preds)
    if not preds:
        raise ValueError(f"{name} must hold at least one prediction, got an empty sequence")
    for i, p in enumerate(preds):
        _checks.image_map(f"{name}[{i}]", p)
        if p.shape != preds[0].shape:
            raise ValueError(f"{name}[{i}] has shape {list(p.shape)} but {name}[0] has {list(preds[0].shape)}")
    return preds


class FullResSpec(NamedTuple):
    span: Optional[float]  # span*m in pixels; None: no segmentation (target = gt)
    h: Optional[float]  # DCB exponent; None: no weight
    max_weight: float
    weight_from_target: bool  # residual to the segmented target (True) or to gt (False)
    coefs: Tuple[float, ...]  # sequence weight of each prediction


def full_resolution_terms(seq: Sequence[torch.Tensor], gt, mask, inv_count, start, spec: FullResSpec) -> torch.Tensor:
    """``sum_k coefs[k] * inv_count * sum_valid w_k * |p_k - target_k|``: ``gt`` finite, ``mask``
    bool, ``start`` the disparity before the first prediction (detached), ``seq`` the N predictions
    [B,1,H,W]; each enters through ``torch.where(mask, p, gt)``."""
    dtype = _checks.compute_dtype(*seq)
    gt, start = gt.to(dtype), start.to(dtype)
    total = torch.zeros((), dtype=dtype, device=gt.device)
    zero = torch.zeros((), dtype=dtype, device=gt.device)
    prev = torch.where(mask, start, gt)
    for coef, p in zip(spec.coefs, seq):
        p = torch.where(mask, p.to(dtype), gt)
        target = gt if spec.span is None else segment_targets(prev, gt, spec.span, 1.0)  # the public ROS target
        r = p - target
        elt = r.abs()
        if spec.h is not None:
            residual = r if (spec.weight_from_target or spec.span is None) else gt - p
            elt = balanced_weight(residual, spec.h, spec.max_weight).to(dtype) * elt
        total = total + coef * torch.where(mask, elt, zero).sum() * inv_count.to(dtype)
        prev = p.detach()
    return total


def smooth_l1_terms(beta: float, coefs: Sequence[float], input, target, inner, outer, select) -> torch.Tensor:
    """``sum_k coefs[k] * sum_px outer * SmoothL1_beta(inner*input - inner*target)`` (``inner``
    None: 1) over the pixels where ``select`` holds, of the N maps stacked along ``input``'s first
    dimension; the others are selected away on the way in (zero gradient) and out."""
    dtype = _checks.compute_dtype(input)
    x = torch.where(select, input.to(dtype), target.to(dtype))
    target, outer = target.to(dtype), outer.to(dtype)
    if inner is not None:
        x, target = inner.to(dtype) * x, inner.to(dtype) * target
    elt = F.smooth_l1_loss(x, target.expand_as(x), reduction="none", beta=beta)
    sums = torch.where(select, outer * elt, torch.zeros((), dtype=dtype, device=x.device))
    sums = sums.reshape(x.shape[0], -1).sum(1) if sums.numel() else sums.new_zeros(x.shape[0])
    return (sums * torch.tensor(coefs, dtype=dtype, device=x.device)).sum()


def valid_and_gt(gt: torch.Tensor, valid, max_disp: float, count_reduce: CountReduce = None):
    """Combined mask (valid >= 0.5, finite, |gt| < max_disp), finite gt, 1/count."""
    valid = _checks.valid_mask(valid, gt)
    gt_f = gt.detach().float()
    mask = _checks.as_bool_mask(valid, gt_f) & (gt_f.abs() < max_disp)
    # Only non-finite values need replacing: finite invalid ones are masked away.
    gt_safe = torch.nan_to_num(gt_f, nan=0.0, posinf=0.0, neginf=0.0)
    return mask, gt_safe, inverse_count(mask.sum(), count_reduce)


def init_smooth_l1(init, gt_safe, mask, inv_count, config: StepwiseConfig) -> torch.Tensor:
    """init_coef · mean_valid SmoothL1(w·init − w·gt) (w = DCB of gt − init, or 1)."""
    w = None
    if config.dcb_init and config.h is not None:
        w = balanced_weight(gt_safe - init.detach().float(), config.h, config.max_weight)
    outer = mask.float().mul_(inv_count * config.init_coef)
    return smooth_l1_terms(config.beta, (1.0,), init.unsqueeze(0), gt_safe, w, outer, mask)


def low_res_terms(prevs, deltas, gt, mask, config: StepwiseConfig, count_reduce: CountReduce) -> torch.Tensor:
    """sum_k coef_k · mean_valid_low [w ·] SmoothL1(delta_k − clip(gt_low − prev_k, ±low_span·m))."""
    d = deltas if isinstance(deltas, torch.Tensor) else torch.stack(list(deltas))
    p = prevs.detach() if isinstance(prevs, torch.Tensor) else torch.stack([x.detach() for x in prevs])
    p = p.float()
    gt_low, valid_low = downsample_disparity(gt, tuple(d.shape[-2:]), mask, config.downsample)
    to_gt = gt_low - p
    target = clip_targets(p, gt_low, config.m, config.low_span)  # the public ROS clip target
    outer = valid_low.float().mul_(inverse_count(valid_low.sum(), count_reduce))
    if config.dcb_low_res and config.h is not None:
        d_const = d.detach().float()
        residual = d_const - target if config.weight_residual == "target" else d_const - to_gt
        outer = balanced_weight(residual, config.h, config.max_weight).mul_(outer)
    coefs = tuple(sequence_weights(d.shape[0], config.gamma, config.gamma_schedule))
    return smooth_l1_terms(config.beta, coefs, d, target, None, outer, valid_low)


def check_low_res(name: str, xs, n: int, gt: torch.Tensor):
    if xs is None:
        raise ValueError(f"{name} is required when config.low_res is True (got None)")
    if isinstance(xs, torch.Tensor):
        _checks.real(name, xs)
        if xs.dim() != 5:
            raise ValueError(f"{name} as one tensor must have shape [N,B,1,h,w], got {list(xs.shape)}")
        shapes = [tuple(xs.shape[1:])] * xs.shape[0]
    else:
        shapes = [tuple(_checks.real(f"{name}[{i}]", x).shape) for i, x in enumerate(xs)]
    if len(shapes) != n:
        raise ValueError(f"{name} has {len(shapes)} entries but input has {n}")
    for i, s in enumerate(shapes):
        if len(s) != 4 or s[0] != gt.shape[0] or s[1] != 1 or s != shapes[0]:
            raise ValueError(f"{name}[{i}] must have shape [B={gt.shape[0]},1,h,w] like {name}[0], got {list(s)}")
    return shapes[0]
