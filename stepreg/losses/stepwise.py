"""SR-Stereo's stepwise objective: :func:`stepwise_loss` and its module
:class:`StepwiseLoss`, returning the total (a Tensor) or, with ``return_terms=True``,
its parts as a :class:`StepwiseLossResult`."""
from __future__ import annotations

from typing import NamedTuple, Optional, Union

import torch
from torch import nn

from .. import _checks
from ..distributed import CountReduce
from .output import StepwiseOutput
from ..weights import sequence_weights
from ._terms import (FullResSpec, Predictions, as_sequence, check_low_res, full_resolution_terms, init_smooth_l1,
                     low_res_terms, valid_and_gt)
from .check import check_inputs
from .config import StepwiseConfig

__all__ = ["stepwise_loss", "StepwiseLoss", "StepwiseLossResult"]


class StepwiseLossResult(NamedTuple):
    """Parts of :func:`stepwise_loss`, float32 scalars: ``total = init + clip + full``."""

    total: torch.Tensor
    init: torch.Tensor  # SmoothL1 term on the full-resolution initial disparity
    clip: torch.Tensor  # low-resolution terms on the updates (ROS clip targets)
    full: torch.Tensor  # full-resolution terms on the predictions


def stepwise_loss(
    input: Union[Predictions, StepwiseOutput],
    target: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    init: Optional[torch.Tensor] = None,
    prevs: Optional[Predictions] = None,
    deltas: Optional[Predictions] = None,
    config: StepwiseConfig,
    count_reduce: CountReduce = None,
    return_terms: bool = False,
) -> Union[torch.Tensor, StepwiseLossResult]:
    r"""SR-Stereo's objective: init term + low-resolution clip terms + full-resolution terms.

    With the paper preset (``StepwiseConfig.paper(model)``):

    .. math::

        L = \mathrm{SmoothL1}(d_0 - d^{gt})
          + \sum_{k=1}^{N} \gamma^{N-k} \, \mathrm{CB\text{-}SmoothL1}\big(\Delta_k -
            \mathrm{clip}(d^{gt}_{low} - p_k, \pm 1.5 m)\big)
          + \sum_{k=1}^{N} \gamma^{N-k} \, \mathrm{CB\text{-}L1}\big(d_k -
            (d_{k-1} + \mathrm{clip}(d^{gt} - d_{k-1}, \pm 6 m))\big)

    each a mean over valid pixels, :math:`d_0` = init (zeros without init), :math:`p_k` the
    low-resolution estimate before update :math:`\Delta_k`, targets and DCB weights detached. See :class:`StepwiseConfig` for the other presets
    and every difference between the paper and the authors' code.

    Args:
        input: the N full-resolution predictions, a list of [B,1,H,W] or one
            [N,B,1,H,W]; or the :class:`~stepreg.StepwiseOutput` of
            :func:`stepreg.adapters.wrap`, which carries ``init``, ``prevs`` and
            ``deltas`` too (``stepwise_loss(out, gt, valid, config=...)``).
        target: ground truth [B,1,H,W] or [B,H,W] (full-resolution pixels, positive).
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
        return_terms: also return the parts (as ``F.max_pool2d``'s ``return_indices``).

    Shape:
        - input: :math:`N` tensors :math:`(B, 1, H, W)`, one :math:`(N, B, 1, H, W)`, or a
          :class:`~stepreg.StepwiseOutput`.
        - target, valid: :math:`(B, 1, H, W)` or :math:`(B, H, W)`; init: :math:`(B, 1, H, W)`.
        - prevs, deltas: :math:`N` tensors :math:`(B, 1, h, w)`, or one :math:`(N, B, 1, h, w)`.
        - output: a scalar.

    Returns:
        The total, a float32 scalar (float64 when the predictions are float64); with
        ``return_terms=True`` a :class:`StepwiseLossResult` ``(total, init, clip, full)`` of
        such scalars (``total = init + clip + full``).

    Examples:
        >>> import torch
        >>> from stepreg import StepwiseConfig, stepwise_loss
        >>> gt = torch.full((1, 1, 8, 16), 10.0)
        >>> preds = [torch.full((1, 1, 8, 16), d, requires_grad=True) for d in (4.0, 8.0, 9.5)]
        >>> config = StepwiseConfig.paper("raft_stereo", low_res=False)
        >>> loss = stepwise_loss(preds, gt, config=config)
        >>> loss.backward()
        >>> terms = stepwise_loss(preds, gt, config=config, return_terms=True)
        >>> bool(torch.equal(terms.total, loss)), float(terms.clip.detach())
        (True, 0.0)

    Pixels off the mask (and low-resolution pixels off its downsampled mask) never matter, as
    in :func:`sequence_loss`, whatever ``init``, ``prevs`` or ``deltas`` hold there; a NaN or
    inf prediction *on* the mask makes the loss non-finite. Empty batches and N = 0: as there.
    """
    preds, gt = input, target
    if isinstance(preds, StepwiseOutput):  # the adapters' output, as it is
        if init is not None or prevs is not None or deltas is not None:
            raise ValueError("pass a StepwiseOutput alone, or input with init/prevs/deltas, not both")
        preds, init, prevs, deltas = preds.preds, preds.init, preds.prevs, preds.deltas
    if not isinstance(config, StepwiseConfig):
        raise TypeError(f"config must be a StepwiseConfig (e.g. StepwiseConfig.paper('raft_stereo')), "
                        f"got {type(config).__name__}")
    _checks.boolean("return_terms", return_terms)
    seq = as_sequence("input", preds)
    n = len(seq)
    gt = _checks.target_map("target", gt)
    _checks.same_shape("input[0]", seq[0], "target", gt)
    if init is not None:
        _checks.image_map("init", init)
        _checks.same_shape("init", init, "target", gt)
    if config.low_res:
        pshape, dshape = check_low_res("prevs", prevs, n, gt), check_low_res("deltas", deltas, n, gt)
        if pshape != dshape:
            raise ValueError(f"prevs have shape {list(pshape)} but deltas have {list(dshape)}")
    with torch.autocast(gt.device.type, enabled=False):  # float32 inside, whatever autocast is on
        mask, gt_safe, inv_count = valid_and_gt(gt, valid, config.max_disp, count_reduce)
        zero = torch.zeros((), device=gt.device)
        init_term = zero
        if init is not None and config.init_coef > 0:
            init_term = init_smooth_l1(init, gt_safe, mask, inv_count, config)
        clip_term = zero
        if config.low_res:
            clip_term = low_res_terms(prevs, deltas, gt, mask, config, count_reduce)
        start = init.detach().float() if init is not None else torch.zeros_like(gt_safe)
        spec = FullResSpec(
            span=config.m * config.full_span if config.segment else None,
            h=config.h,
            max_weight=config.max_weight,
            weight_from_target=config.weight_residual == "target",
            coefs=tuple(sequence_weights(n, config.gamma, config.gamma_schedule)),
        )
        full_term = full_resolution_terms(seq, gt_safe, mask, inv_count, start, spec)
        total = init_term + clip_term + full_term
        return StepwiseLossResult(total, init_term, clip_term, full_term) if return_terms else total


class StepwiseLoss(nn.Module):
    r"""Module form of :func:`stepwise_loss` (same arguments in the same order);
    ``forward`` returns the total as a Tensor, or with ``return_terms=True`` the
    :class:`StepwiseLossResult`. Its first call runs :func:`stepreg.check_inputs` (one host
    sync: predictions of the target's sign, finite; ``check_first_call=False`` skips it),
    later calls never synchronise.

    .. math:: L = L_{init} + \sum_k \gamma^{N-k} L^{low}_k + \sum_k \gamma^{N-k} L^{full}_k

    (the terms of :func:`stepwise_loss`). Shape: as :func:`stepwise_loss`.

    Examples:
        >>> import torch
        >>> from stepreg import StepwiseConfig, StepwiseLoss
        >>> criterion = StepwiseLoss(StepwiseConfig.paper("raft_stereo", low_res=False))
        >>> gt = torch.full((1, 1, 8, 16), 10.0)
        >>> preds = [torch.full((1, 1, 8, 16), 9.0, requires_grad=True)]
        >>> loss = criterion(preds, gt)
        >>> loss.backward()
        >>> round(float(loss.detach()), 4)  # |9 - 10| with the DCB weight 1^-0.5 = 1
        1.0
    """

    def __init__(self, config: StepwiseConfig, *, count_reduce: CountReduce = None,
                 return_terms: bool = False, check_first_call: bool = True) -> None:
        super().__init__()
        if not isinstance(config, StepwiseConfig):
            raise TypeError(f"config must be a StepwiseConfig, got {type(config).__name__}")
        self.config, self.count_reduce = config, count_reduce
        self.return_terms = _checks.boolean("return_terms", return_terms)
        # the first call runs stepreg.check_inputs (signs, finiteness; one host sync), later calls never do
        self.check_pending = _checks.boolean("check_first_call", check_first_call)

    def extra_repr(self) -> str:
        return f"{self.config}"

    def forward(self, input: Union[Predictions, StepwiseOutput], target: torch.Tensor,
                valid: Optional[torch.Tensor] = None, *, init: Optional[torch.Tensor] = None,
                prevs: Optional[Predictions] = None,
                deltas: Optional[Predictions] = None) -> Union[torch.Tensor, StepwiseLossResult]:
        if self.check_pending:
            check_inputs(input, target, valid, init=init, max_disp=self.config.max_disp)
            self.check_pending = False
        return stepwise_loss(input, target, valid, init=init, prevs=prevs, deltas=deltas, config=self.config,
                             count_reduce=self.count_reduce, return_terms=self.return_terms)
