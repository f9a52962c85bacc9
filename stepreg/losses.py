"""Losses: clip-balanced L1/SmoothL1, the plain sequence loss and SR-Stereo's
stepwise objective with its presets.

Conventions: disparities are positive, in pixels; full-resolution maps
[B,1,H,W] are in full-resolution pixels, low-resolution ones [B,1,h,w] in
low-resolution pixels (full-resolution disparity / (W/w)). Every loss computes in
float32 and returns float32, whatever the input dtype (fp16/bf16 under autocast
included). Invalid pixels (mask false, non-finite ground truth, |gt| >=
max_disp) are selected away with ``torch.where`` and contribute nothing, not
even NaN. Means are over all valid pixels of the batch (pixel-weighted), as the
published code's boolean indexing gives; a batch without valid pixels gives 0
and zero gradients. Nothing here synchronises with the device (no ``.item()``,
no boolean indexing, no branch on tensor values).

SmoothL1 is the standard, continuous one: ``0.5 x^2 / beta`` for ``|x| < beta``,
else ``|x| - 0.5 beta`` (beta = 1). The paper prints it without the ``-0.5``
offset, which would make the loss jump at ``|x| = 1``; the authors' code uses
the continuous ``F.smooth_l1_loss``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

from . import _checks
from ._fused import (IMPLEMENTATIONS, FullResSpec, FusedFullResLoss, FusedSmoothL1, full_res_plain,
                     smooth_l1_plain, use_fused)
from .distributed import CountReduce, inverse_count
from .targets import DOWNSAMPLE_MODES, downsample_disparity
from .weights import GAMMA_SCHEDULES, balanced_weight, sequence_weights

__all__ = [
    "cb_l1_loss",
    "cb_smooth_l1_loss",
    "CBL1Loss",
    "CBSmoothL1Loss",
    "sequence_loss",
    "StepwiseConfig",
    "StepwiseLoss",
    "stepwise_loss",
    "MODEL_DEFAULTS",
    "IMPLEMENTATIONS",
]

Predictions = Union[torch.Tensor, Sequence[torch.Tensor]]
REDUCTIONS = ("mean", "sum", "none")
WEIGHT_RESIDUALS = ("target", "gt")


# --------------------------------------------------------------------------
# Clip-balanced losses
# --------------------------------------------------------------------------
def _reduce(elt: torch.Tensor, mask: torch.Tensor, reduction: str) -> torch.Tensor:
    elt = torch.where(mask, elt, torch.zeros((), dtype=elt.dtype, device=elt.device))
    if reduction == "none":
        return elt
    total = elt.sum()
    if reduction == "sum":
        return total
    return total / mask.sum().clamp_min(1).to(total.dtype)


def _cb_loss(kind, input, target, h, max_weight, valid, weight_from, reduction, beta):
    _checks.one_of("reduction", reduction, REDUCTIONS)
    for name, x in (("input", input), ("target", target)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a tensor, got {type(x).__name__}")
    if input.shape != target.shape:
        raise ValueError(f"input has shape {list(input.shape)} but target has shape {list(target.shape)}")
    if kind == "smooth_l1":
        _checks.positive("beta", beta)
    dtype = torch.float64 if input.dtype == torch.float64 else torch.float32
    target = target.to(dtype)
    # Selected: valid (if given) and a finite target. Excluded pixels are zeroed
    # *before* anything is differentiated, so NaN/inf there reach neither the
    # loss nor the gradient (0 * NaN would be NaN in the backward of |x|).
    mask = torch.isfinite(target.detach())
    if valid is not None:
        if not isinstance(valid, torch.Tensor):
            raise TypeError(f"valid must be a tensor or None, got {type(valid).__name__}")
        if valid.shape != input.shape:
            raise ValueError(f"valid has shape {list(valid.shape)} but input has shape {list(input.shape)}")
        mask = mask & (valid if valid.dtype == torch.bool else valid >= 0.5)
    zero = torch.zeros((), dtype=dtype, device=input.device)
    x = torch.where(mask, input.to(dtype) - torch.where(mask, target, zero), zero)
    if weight_from is None:
        residual = x
    else:
        if not isinstance(weight_from, torch.Tensor):
            raise TypeError(f"weight_from must be a tensor or None, got {type(weight_from).__name__}")
        if weight_from.shape != input.shape:
            raise ValueError(
                f"weight_from has shape {list(weight_from.shape)} but input has shape {list(input.shape)}"
            )
        residual = torch.where(mask, weight_from.detach().to(dtype), zero)
    w = balanced_weight(residual, h, max_weight).to(dtype)
    if kind == "l1":
        elt = w * x.abs()
    else:
        elt = w * F.smooth_l1_loss(x, torch.zeros_like(x), reduction="none", beta=beta)
    return _reduce(elt, mask, reduction)


def cb_l1_loss(
    input: torch.Tensor,
    target: torch.Tensor,
    *,
    h: float = 0.5,
    max_weight: float = 1.5,
    valid: Optional[torch.Tensor] = None,
    weight_from: Optional[torch.Tensor] = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Clip-balanced L1: ``w · |input − target|`` with ``w = clip(|r|^(−h), 0, max_weight)``.

    Args:
        input, target: same shape, any floating dtype (computed in float32).
        h, max_weight: DCB exponent and cap (see :func:`stepreg.balanced_weight`).
        valid: optional mask of input's shape (bool, or float with >= 0.5 valid).
            Elements are selected where ``valid`` holds *and* the target is
            finite: "mean" averages over the selected elements only, "none"
            puts 0 elsewhere; NaN/inf targets at unselected elements reach
            neither the loss nor the gradient.
        weight_from: the residual r the weight is computed from when it is not
            ``input − target`` (SR-Stereo's code weights by the residual to the
            true ground truth while regressing to the segmented target).
        reduction: ``"mean" | "sum" | "none"``.

    The weight is detached: no gradient flows through it. Returns float32
    (float64 for float64 input).
    """
    return _cb_loss("l1", input, target, h, max_weight, valid, weight_from, reduction, 1.0)


def cb_smooth_l1_loss(
    input: torch.Tensor,
    target: torch.Tensor,
    *,
    h: float = 0.5,
    max_weight: float = 1.5,
    valid: Optional[torch.Tensor] = None,
    weight_from: Optional[torch.Tensor] = None,
    reduction: str = "mean",
    beta: float = 1.0,
) -> torch.Tensor:
    """Clip-balanced SmoothL1: ``w · SmoothL1_beta(input − target)``; arguments as :func:`cb_l1_loss`.

    SmoothL1 is the continuous one (``0.5x²/β`` below β, ``|x| − 0.5β`` above).
    """
    return _cb_loss("smooth_l1", input, target, h, max_weight, valid, weight_from, reduction, beta)


class CBL1Loss(nn.Module):
    """Module form of :func:`cb_l1_loss`; ``forward(input, target, valid=None, weight_from=None)``."""

    def __init__(self, h: float = 0.5, max_weight: float = 1.5, reduction: str = "mean") -> None:
        super().__init__()
        self.h, self.max_weight, self.reduction = h, max_weight, reduction

    def forward(self, input, target, valid=None, weight_from=None):
        return cb_l1_loss(input, target, h=self.h, max_weight=self.max_weight, valid=valid,
                          weight_from=weight_from, reduction=self.reduction)


class CBSmoothL1Loss(nn.Module):
    """Module form of :func:`cb_smooth_l1_loss`; ``forward(input, target, valid=None, weight_from=None)``."""

    def __init__(self, h: float = 0.5, max_weight: float = 1.5, reduction: str = "mean", beta: float = 1.0) -> None:
        super().__init__()
        self.h, self.max_weight, self.reduction, self.beta = h, max_weight, reduction, beta

    def forward(self, input, target, valid=None, weight_from=None):
        return cb_smooth_l1_loss(input, target, h=self.h, max_weight=self.max_weight, valid=valid,
                                 weight_from=weight_from, reduction=self.reduction, beta=self.beta)


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------
# Per-model values of the fields that depend on the model (the paper's m; the
# ground-truth limit of each model's published loss).
MODEL_DEFAULTS: Dict[str, Dict[str, float]] = {
    "raft_stereo": {"m": 5.0, "max_disp": 700.0},
    "igev_stereo": {"m": 2.0, "max_disp": 192.0},
}


@dataclass(frozen=True, kw_only=True)
class StepwiseConfig:
    """Every choice of the stepwise objective; presets :meth:`paper`, :meth:`reference`,
    :meth:`baseline` and :meth:`dape` (fine-tuning with DAPE's edge-aware loss).

    The two fields that depend on the model have no default: name the model in
    a preset, ``StepwiseConfig.paper("raft_stereo")`` (m = 5, max_disp = 700) or
    ``StepwiseConfig.paper("igev_stereo")`` (m = 2, max_disp = 192), or give
    both for another model (``StepwiseConfig.paper(m=3.0, max_disp=400.0)``;
    ``StepwiseConfig(m=..., max_disp=...)`` is the paper's objective).
    Per-model values: :data:`MODEL_DEFAULTS`.

    Fields (keyword-only; every numeric field is checked: a bool or non-number
    raises ``TypeError``, a NaN, infinite or out-of-range value ``ValueError``):
        m: clip-range unit in pixels, finite > 0 (paper: 5 for RAFT-Stereo, 2 for IGEV-Stereo).
        full_span: full-resolution step bound in units of m (6), finite > 0.
        low_span: low-resolution update bound in units of m (1.5), finite > 0.
        h: DCB exponent, finite >= 0; ``None`` = no DCB weight anywhere.
        max_weight: DCB cap (1.5), finite > 0.
        gamma: sequence decay (0.9), in (0, 1].
        gamma_schedule: ``"power"``: ``gamma^(N-k)`` (paper); ``"normalized"``:
            ``(gamma^(15/(N-1)))^(N-k)`` (the published code of RAFT-Stereo, IGEV-Stereo, SR-Stereo).
        segment: ROS on (targets ``prev + clip(gt − prev)``) or off (targets = gt).
        low_res: the low-resolution term on each update (needs prevs/deltas).
        init_coef: coefficient of the SmoothL1 term on the full-resolution
            initial disparity (used when ``init`` is given; 0 switches it off), finite >= 0.
        dcb_init: DCB weight on the init term, as the authors' code applies it:
            ``SmoothL1(w·init − w·gt)`` (paper: no weight on init).
        dcb_low_res: DCB weight on the low-resolution term (paper: yes; code: no).
        weight_residual: the residual the DCB weight is computed from:
            ``"target"`` = to the segmented target (paper), ``"gt"`` = to the true
            ground truth (the authors' code). For the low-res term "gt" means the
            unclipped ``gt_low − prev``.
        downsample: ground truth to the update resolution, ``"bilinear"`` (the
            paper and code) or ``"masked_mean"`` (sparse ground truth); see
            :func:`stepreg.downsample_disparity`.
        max_disp: pixels with ``|gt| >= max_disp`` are invalid, > 0, ``inf``
            allowed (RAFT-Stereo 700, IGEV-Stereo and SR-Stereo 192).
        beta: SmoothL1 transition point (1), finite > 0.
    """

    m: float
    full_span: float = 6.0
    low_span: float = 1.5
    h: Optional[float] = 0.5
    max_weight: float = 1.5
    gamma: float = 0.9
    gamma_schedule: str = "power"
    segment: bool = True
    low_res: bool = True
    init_coef: float = 1.0
    dcb_init: bool = False
    dcb_low_res: bool = True
    weight_residual: str = "target"
    downsample: str = "bilinear"
    max_disp: float
    beta: float = 1.0

    def __post_init__(self) -> None:
        numbers = {
            "m": _checks.positive("m", self.m),
            "full_span": _checks.positive("full_span", self.full_span),
            "low_span": _checks.positive("low_span", self.low_span),
            "max_weight": _checks.positive("max_weight", self.max_weight),
            "gamma": _checks.number("gamma", self.gamma, low=0.0, low_open=True, high=1.0),
            "init_coef": _checks.non_negative("init_coef", self.init_coef),
            "max_disp": _checks.positive("max_disp", self.max_disp, allow_inf=True),
            "beta": _checks.positive("beta", self.beta),
        }
        if self.h is not None:
            numbers["h"] = _checks.non_negative("h", self.h)
        for name in ("segment", "low_res", "dcb_init", "dcb_low_res"):
            _checks.boolean(name, getattr(self, name))
        _checks.one_of("gamma_schedule", self.gamma_schedule, GAMMA_SCHEDULES)
        _checks.one_of("weight_residual", self.weight_residual, WEIGHT_RESIDUALS)
        _checks.one_of("downsample", self.downsample, DOWNSAMPLE_MODES)
        for name, value in numbers.items():  # stored as floats (m=5 -> 5.0)
            object.__setattr__(self, name, value)

    @classmethod
    def _preset(cls, preset: str, model: Optional[str], base: dict, overrides: dict) -> "StepwiseConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown StepwiseConfig field(s) {unknown}; fields are {sorted(names)}")
        values: Dict[str, Any] = {}
        if model is not None:
            if not isinstance(model, str):
                raise TypeError(f"model must be a model name (str), got {type(model).__name__}")
            if model not in MODEL_DEFAULTS:
                raise ValueError(f"model must be one of {tuple(MODEL_DEFAULTS)}, got {model!r}; "
                                 f"for another model give m= and max_disp= instead")
            values.update(MODEL_DEFAULTS[model])
        values.update(base)
        values.update(overrides)
        missing = [name for name in ("m", "max_disp") if name not in values]
        if missing:
            raise TypeError(
                f"StepwiseConfig.{preset}() needs the model: {preset}('raft_stereo') (m=5, max_disp=700) or "
                f"{preset}('igev_stereo') (m=2, max_disp=192), or {' and '.join(n + '=' for n in missing)} "
                f"for another model"
            )
        return cls(**values)

    @classmethod
    def paper(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The paper's objective: ROS, DCB on both sequence terms (weight from the
        residual to the segmented target), no DCB on init, power schedule;
        ``model`` gives m and max_disp (:data:`MODEL_DEFAULTS`)."""
        return cls._preset("paper", model, {}, overrides)

    @classmethod
    def reference(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The authors' released code (train_stereo.py): weight from the residual to
        the true gt, DCB inside the init SmoothL1, no DCB on the low-res term,
        normalized schedule, max_disp 192 (their loss's limit, whatever the
        model); ``model`` gives m."""
        base = dict(gamma_schedule="normalized", dcb_init=True, dcb_low_res=False,
                    weight_residual="gt", max_disp=192.0)
        return cls._preset("reference", model, base, overrides)

    @classmethod
    def dape(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The authors' fine-tuning recipe for DAPE: ``reference(model)`` with the
        low-resolution clip term off (their code switches it off whenever the
        edge-aware loss is on, and on any KITTI set); add
        :func:`stepreg.dape.edge_aware_loss` to the total. Pass
        ``low_res=True, downsample="masked_mean"`` to keep the low-res term on
        sparse ground truth instead."""
        base = dict(gamma_schedule="normalized", dcb_init=True, dcb_low_res=False,
                    weight_residual="gt", max_disp=192.0, low_res=False)
        return cls._preset("dape", model, base, overrides)

    @classmethod
    def baseline(cls, model: Optional[str] = None, **overrides) -> "StepwiseConfig":
        """The plain upstream objective (A/B control): L1 to gt with the normalized
        schedule, no ROS, no DCB, no low-res term; ``baseline("raft_stereo")`` is
        RAFT-Stereo's loss (max_disp 700), ``baseline("igev_stereo")`` with
        ``init`` IGEV-Stereo's (+ SmoothL1 on init, max_disp 192)."""
        base = dict(gamma_schedule="normalized", segment=False, h=None, low_res=False,
                    dcb_init=False, dcb_low_res=False)
        return cls._preset("baseline", model, base, overrides)


class StepwiseLoss(NamedTuple):
    """Parts of :func:`stepwise_loss`, float32 scalars: ``total = init + clip + full``."""

    total: torch.Tensor
    init: torch.Tensor  # SmoothL1 term on the full-resolution initial disparity
    clip: torch.Tensor  # low-resolution terms on the updates (ROS clip targets)
    full: torch.Tensor  # full-resolution terms on the predictions


# --------------------------------------------------------------------------
# Full-resolution terms
# --------------------------------------------------------------------------
def _as_sequence(name: str, preds: Predictions) -> List[torch.Tensor]:
    if isinstance(preds, torch.Tensor):
        if preds.dim() != 5 or preds.shape[2] != 1:
            raise ValueError(f"{name} as one tensor must have shape [N,B,1,H,W], got {list(preds.shape)}")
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


def _full_resolution_terms(preds, seq, gt, mask, inv_count, start, spec: FullResSpec, fused: bool):
    """Sum over k of coef_k · mean_valid(w_k · |p_k − target_k|) (see FullResSpec)."""
    if not fused:
        return full_res_plain(spec, gt, mask, inv_count, start, seq)
    args = (preds,) if isinstance(preds, torch.Tensor) else tuple(seq)
    if len({p.dtype for p in args}) > 1:
        args = tuple(p.float() for p in args)
    return FusedFullResLoss.apply(spec, gt, mask, inv_count, start, *args)


def _valid_and_gt(gt: torch.Tensor, valid, max_disp: float, count_reduce: CountReduce = None):
    """Combined mask (valid >= 0.5, finite, |gt| < max_disp), finite gt, 1/count."""
    valid = _checks.valid_mask(valid, gt)
    gt_f = gt.detach().float()
    mask = _checks.as_bool_mask(valid, gt_f) & (gt_f.abs() < max_disp)
    # Only non-finite values need replacing: finite invalid ones are masked away.
    gt_safe = torch.nan_to_num(gt_f, nan=0.0, posinf=0.0, neginf=0.0)
    return mask, gt_safe, inverse_count(mask.sum(), count_reduce)


def sequence_loss(
    preds: Predictions,
    gt: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    gamma: float = 0.9,
    max_disp: float = 700.0,
    count_reduce: CountReduce = None,
    implementation: str = "auto",
) -> torch.Tensor:
    """The plain RAFT-Stereo / IGEV-Stereo sequence loss (without init term):
    ``sum_k gamma'^(N-1-k) · mean_valid |pred_k − gt|``, ``gamma' = gamma^(15/(N-1))``.

    Args:
        preds: N tensors [B,1,H,W] or one [N,B,1,H,W] (positive disparity, pixels).
        gt: [B,1,H,W]; valid: [B,1,H,W] or [B,H,W], bool or float (>= 0.5), or None.
        gamma: decay; max_disp: pixels with |gt| >= max_disp are ignored
            (700 for RAFT-Stereo, 192 for IGEV-Stereo).
        count_reduce: applied to the valid-pixel count before dividing;
            :func:`stepreg.distributed.mean_count` under DDP (see there).
        implementation: ``"auto"`` | ``"fused"`` | ``"autograd"``, see :func:`stepwise_loss`.

    Returns a float32 scalar (float64 for float64 predictions).
    """
    seq = _as_sequence("preds", preds)
    _checks.disparity_map("gt", gt)
    _checks.same_shape("preds[0]", seq[0], "gt", gt)
    fused = use_fused(implementation, seq)
    mask, gt_safe, inv_count = _valid_and_gt(gt, valid, _checks.positive("max_disp", max_disp), count_reduce)
    spec = FullResSpec(None, None, 1.0, True, tuple(sequence_weights(len(seq), gamma, "normalized")))
    return _full_resolution_terms(preds, seq, gt_safe, mask, inv_count, gt_safe, spec, fused)


# --------------------------------------------------------------------------
# The stepwise objective
# --------------------------------------------------------------------------
def _init_term(init, gt_safe, mask, inv_count, config: StepwiseConfig, fused: bool) -> torch.Tensor:
    """init_coef · mean_valid SmoothL1(w·init − w·gt) (w = DCB of gt − init, or 1)."""
    w = None
    if config.dcb_init and config.h is not None:
        w = balanced_weight(gt_safe - init.detach().float(), config.h, config.max_weight)
    outer = mask.float().mul_(inv_count * config.init_coef)
    fn = FusedSmoothL1.apply if fused else smooth_l1_plain
    return fn(config.beta, (1.0,), init.unsqueeze(0), gt_safe, w, outer)


def _low_res_terms(prevs, deltas, gt, mask, config: StepwiseConfig, count_reduce: CountReduce,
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
    return fn(config.beta, coefs, d, target, None, outer)


def _check_low_res(name: str, xs, n: int, gt: torch.Tensor):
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


def stepwise_loss(
    preds: Predictions,
    gt: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    init: Optional[torch.Tensor] = None,
    prevs: Optional[Predictions] = None,
    deltas: Optional[Predictions] = None,
    config: StepwiseConfig,
    count_reduce: CountReduce = None,
    implementation: str = "auto",
) -> StepwiseLoss:
    """SR-Stereo's objective: init term + low-resolution clip terms + full-resolution terms.

    With the paper preset (``StepwiseConfig.paper(model)``)::

        SmoothL1(init − gt)
        + sum_k gamma^(N-k) · CB-SmoothL1(delta_k − clip(gt_low − prev_k, ±1.5m))
        + sum_k gamma^(N-k) · CB-L1(pred_k − (pred_{k-1} + clip(gt − pred_{k-1}, ±6m)))

    each a mean over valid pixels, pred_0 = init (zeros without init), targets
    and DCB weights detached. See :class:`StepwiseConfig` for the other presets
    and every difference between the paper and the authors' code.

    Args:
        preds: N full-resolution predictions, a list of [B,1,H,W] or one [N,B,1,H,W].
        gt: ground truth [B,1,H,W] (full-resolution pixels, positive).
        valid: [B,1,H,W] or [B,H,W], bool or float (>= 0.5 valid), or None.
        init: full-resolution initial disparity [B,1,H,W] (IGEV-Stereo's
            init_disp) or None (RAFT-Stereo starts from zero: no init term).
        prevs: N low-resolution disparities before each update [B,1,h,w]
            (detached inside); required when ``config.low_res``.
        deltas: the N low-resolution updates [B,1,h,w] (with their graph).
        config: a :class:`StepwiseConfig`.
        count_reduce: applied to every valid-pixel count before dividing;
            pass :func:`stepreg.distributed.mean_count` under DDP so that a step on
            N ranks equals one process on the whole batch.
        implementation: ``"auto"`` (default): the hand-fused sweeps with
            hand-written backward where they can serve, else the plain autograd
            formulation; ``"fused"``: the sweeps, raising ``ValueError`` where
            they cannot serve; ``"autograd"``: always the plain formulation.
            "auto" takes the plain one under ``torch.compile`` tracing, inside
            ``torch.func`` transforms, with forward-mode AD tangents, for tensor
            subclasses and for float64 inputs. Both give the same loss and
            gradients (tested over layouts, dtypes and options); double backward
            (``create_graph=True``) works with both; a second backward through
            the same graph (``retain_graph=True``) only with "autograd".

    Returns:
        :class:`StepwiseLoss` ``(total, init, clip, full)``, float32 scalars.
    """
    if not isinstance(config, StepwiseConfig):
        raise TypeError(f"config must be a StepwiseConfig (e.g. StepwiseConfig.paper('raft_stereo')), "
                        f"got {type(config).__name__}")
    seq = _as_sequence("preds", preds)
    n = len(seq)
    _checks.disparity_map("gt", gt)
    _checks.same_shape("preds[0]", seq[0], "gt", gt)
    if init is not None:
        _checks.disparity_map("init", init)
        _checks.same_shape("init", init, "gt", gt)
    if config.low_res:
        _check_low_res("prevs", prevs, n, gt)
        dshape = _check_low_res("deltas", deltas, n, gt)
        pshape = tuple(prevs.shape[1:]) if isinstance(prevs, torch.Tensor) else tuple(prevs[0].shape)
        if pshape != dshape:
            raise ValueError(f"prevs have shape {list(pshape)} but deltas have {list(dshape)}")
    low = (list(deltas) if not isinstance(deltas, torch.Tensor) else [deltas]) if config.low_res else []
    fused = use_fused(implementation, list(seq) + [init] + low)
    mask, gt_safe, inv_count = _valid_and_gt(gt, valid, config.max_disp, count_reduce)
    zero = torch.zeros((), device=gt.device)

    init_term = zero
    if init is not None and config.init_coef > 0:
        init_term = _init_term(init, gt_safe, mask, inv_count, config, fused)

    clip_term = zero
    if config.low_res:
        clip_term = _low_res_terms(prevs, deltas, gt, mask, config, count_reduce, fused)

    start = init.detach().float() if init is not None else torch.zeros_like(gt_safe)
    spec = FullResSpec(
        span=config.m * config.full_span if config.segment else None,
        h=config.h,
        max_weight=config.max_weight,
        weight_from_target=config.weight_residual == "target",
        coefs=tuple(sequence_weights(n, config.gamma, config.gamma_schedule)),
    )
    full_term = _full_resolution_terms(preds, seq, gt_safe, mask, inv_count, start, spec, fused)
    return StepwiseLoss(init_term + clip_term + full_term, init_term, clip_term, full_term)
