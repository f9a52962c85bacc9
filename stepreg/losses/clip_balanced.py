"""Clip-balanced losses: ``w · |x|`` and ``w · SmoothL1(x)`` with the DCB weight
``w = clip(|r|^(−h), 0, max_weight)`` (:func:`stepreg.balanced_weight`), functional
and module forms."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from .. import _checks
from ..weights import balanced_weight

__all__ = ["cb_l1_loss", "cb_smooth_l1_loss", "CBL1Loss", "CBSmoothL1Loss", "REDUCTIONS"]

#: The ``reduction`` values, as in :mod:`torch.nn.functional`.
REDUCTIONS = ("mean", "sum", "none")


@_checks.float32_inside
def _cb_loss(kind, input, target, h, max_weight, valid, weight_from, reduction, beta):
    _checks.one_of("reduction", reduction, REDUCTIONS)
    for name, x in (("input", input), ("target", target)):
        _checks.real(name, x)
    _checks.same_shape("input", input, "target", target)
    if kind == "smooth_l1":
        _checks.positive("beta", beta)
    dtype = _checks.compute_dtype(input)
    target = target.to(dtype)
    # Selected: valid (if given) and a finite target. Excluded pixels are zeroed
    # *before* anything is differentiated, so NaN/inf there reach neither the
    # loss nor the gradient (0 * NaN would be NaN in the backward of |x|).
    mask = torch.isfinite(target.detach()) & _checks.as_bool_mask(_checks.valid_mask(valid, input), input)
    zero = torch.zeros((), dtype=dtype, device=input.device)
    x = torch.where(mask, input.to(dtype) - torch.where(mask, target, zero), zero)
    residual = x
    if weight_from is not None:
        _checks.real("weight_from", weight_from, "a tensor or None")
        _checks.same_shape("weight_from", weight_from, "input", input)
        residual = torch.where(mask, weight_from.detach().to(dtype), zero)
    w = balanced_weight(residual, h, max_weight).to(dtype)
    if kind == "l1":
        elt = w * x.abs()
    else:
        elt = w * F.smooth_l1_loss(x, torch.zeros_like(x), reduction="none", beta=beta)
    elt = torch.where(mask, elt, zero)
    if reduction == "none":
        return elt
    total = elt.sum()
    return total if reduction == "sum" else total / mask.sum().clamp_min(1).to(total.dtype)


def cb_l1_loss(
    input: torch.Tensor,
    target: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    h: float = 0.5,
    max_weight: float = 1.5,
    weight_from: Optional[torch.Tensor] = None,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""Clip-balanced L1: ``w · |input − target|`` with ``w = clip(|r|^(−h), 0, max_weight)``.

    .. math::

        \ell_i = w_i \, |x_i - y_i|, \qquad w_i = \min\big(|r_i|^{-h},\ \mathrm{max\_weight}\big)

    with :math:`r = x - y` (or ``weight_from``), averaged over the selected elements ("mean").

    Shape:
        - input, target: any shape, the same for both.
        - valid: input's shape, or :math:`(B, H, W)` for a :math:`(B, 1, H, W)` input.
        - output: a scalar; input's shape for ``reduction="none"``.

    Args:
        input, target: same shape, any floating dtype (computed in float32).
        h, max_weight: DCB exponent and cap (see :func:`stepreg.balanced_weight`).
        valid: optional mask of input's shape, or [B,H,W] for a [B,1,H,W] input
            (bool, or float with >= 0.5 valid), as every stepreg loss takes it.
            Elements are selected where ``valid`` holds *and* the target is
            finite: "mean" averages over the selected elements only, "none"
            puts 0 elsewhere; NaN/inf targets at unselected elements reach
            neither the loss nor the gradient.
        weight_from: the residual r the weight is computed from when it is not
            ``input − target`` (SR-Stereo's code weights by the residual to the
            true ground truth while regressing to the segmented target).
        reduction: ``"mean" | "sum" | "none"``.

    The weight is detached: no gradient flows through it. Returns float32
    (float64 for float64 input); "mean" over no selected element (a mask that
    selects nothing, or empty tensors) is 0 with zero gradients, not the NaN of
    ``F.l1_loss``.

    Examples:
        >>> import torch
        >>> from stepreg import cb_l1_loss
        >>> x, target = torch.tensor([4.0, 0.25]), torch.zeros(2)
        >>> cb_l1_loss(x, target, reduction="none")  # weights 4^-0.5 = 0.5 and min(0.25^-0.5, 1.5) = 1.5
        tensor([2.0000, 0.3750])
    """
    return _cb_loss("l1", input, target, h, max_weight, valid, weight_from, reduction, 1.0)


def cb_smooth_l1_loss(
    input: torch.Tensor,
    target: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    h: float = 0.5,
    max_weight: float = 1.5,
    weight_from: Optional[torch.Tensor] = None,
    reduction: str = "mean",
    beta: float = 1.0,
) -> torch.Tensor:
    r"""Clip-balanced SmoothL1: ``w · SmoothL1_beta(input − target)``; arguments as :func:`cb_l1_loss`.

    .. math::

        \ell_i = w_i \, \mathrm{SmoothL1}_\beta(x_i - y_i), \qquad
        \mathrm{SmoothL1}_\beta(x) = \begin{cases} x^2 / (2\beta) & |x| < \beta \\ |x| - \beta / 2 & \text{else}
        \end{cases}

    Shape: as :func:`cb_l1_loss`.
    """
    return _cb_loss("smooth_l1", input, target, h, max_weight, valid, weight_from, reduction, beta)


class CBL1Loss(nn.Module):
    r"""Module form of :func:`cb_l1_loss`; ``forward(input, target, valid=None, *, weight_from=None)`` → Tensor.

    .. math:: \ell_i = \min\big(|r_i|^{-h}, \mathrm{max\_weight}\big) \, |x_i - y_i|

    Shape: as :func:`cb_l1_loss`.
    """

    def __init__(self, h: float = 0.5, max_weight: float = 1.5, reduction: str = "mean") -> None:
        super().__init__()
        self.h, self.max_weight, self.reduction = h, max_weight, _checks.one_of("reduction", reduction, REDUCTIONS)

    def forward(self, input: torch.Tensor, target: torch.Tensor, valid: Optional[torch.Tensor] = None, *,
                weight_from: Optional[torch.Tensor] = None) -> torch.Tensor:
        return cb_l1_loss(input, target, valid, h=self.h, max_weight=self.max_weight, weight_from=weight_from,
                          reduction=self.reduction)


class CBSmoothL1Loss(nn.Module):
    r"""Module form of :func:`cb_smooth_l1_loss`; ``forward(input, target, valid=None, *, weight_from=None)`` → Tensor.

    .. math:: \ell_i = \min\big(|r_i|^{-h}, \mathrm{max\_weight}\big) \, \mathrm{SmoothL1}_\beta(x_i - y_i)

    Shape: as :func:`cb_l1_loss`.
    """

    def __init__(self, h: float = 0.5, max_weight: float = 1.5, reduction: str = "mean", beta: float = 1.0) -> None:
        super().__init__()
        self.h, self.max_weight, self.beta = h, max_weight, beta
        self.reduction = _checks.one_of("reduction", reduction, REDUCTIONS)

    def forward(self, input: torch.Tensor, target: torch.Tensor, valid: Optional[torch.Tensor] = None, *,
                weight_from: Optional[torch.Tensor] = None) -> torch.Tensor:
        return cb_smooth_l1_loss(input, target, valid, h=self.h, max_weight=self.max_weight, weight_from=weight_from,
                                 reduction=self.reduction, beta=self.beta)
