"""The plain RAFT-Stereo / IGEV-Stereo sequence loss (the A/B baseline)."""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from .. import _checks
from ..distributed import CountReduce
from .output import StepwiseOutput
from ..weights import sequence_weights
from .check import check_inputs
from ._terms import FullResSpec, Predictions, as_sequence, full_resolution_terms, valid_and_gt

__all__ = ["sequence_loss", "SequenceLoss"]


def sequence_loss(
    input: Predictions,
    target: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    gamma: float = 0.9,
    max_disp: float = 700.0,
    count_reduce: CountReduce = None,
) -> torch.Tensor:
    r"""The plain RAFT-Stereo / IGEV-Stereo sequence loss (without init term).

    .. math::

        L = \sum_{k=1}^{N} \gamma'^{\,N-k} \, \frac{1}{|V|} \sum_{p \in V} \big|d_k(p) - d^{gt}(p)\big|,
        \qquad \gamma' = \gamma^{15/(N-1)}

    over the valid pixels :math:`V` (``valid``, finite ground truth, :math:`|d^{gt}| <` ``max_disp``).

    Shape:
        - input: :math:`N` tensors :math:`(B, 1, H, W)`, or one :math:`(N, B, 1, H, W)`.
        - target, valid: :math:`(B, 1, H, W)` or :math:`(B, H, W)`.
        - output: a scalar.

    Args:
        input: the N predictions, N tensors [B,1,H,W] or one [N,B,1,H,W] (positive
            disparity, pixels), or a :class:`~stepreg.StepwiseOutput` (its ``preds``).
        target: [B,1,H,W] or [B,H,W]; valid: [B,1,H,W] or [B,H,W], bool or float (>= 0.5), or None.
        gamma: decay; max_disp: pixels with ``|gt| >= max_disp`` are ignored
            (700 for RAFT-Stereo, 192 for IGEV-Stereo).
        count_reduce: applied to the valid-pixel count before dividing;
            :func:`stepreg.distributed.mean_count` under DDP (see there).

    Returns a float32 scalar (float64 for float64 predictions). Pixels off the mask
    never matter, whatever the predictions hold there (NaN and inf included): they add
    nothing to the loss and get exactly zero gradient. An empty batch or image (B, H or W = 0) gives 0 with zero (empty)
    gradients, as a batch without valid pixels does, rather than the NaN of
    ``F.l1_loss``'s mean of nothing: a training loop can add it and step. No
    predictions at all (N = 0) is a ``ValueError`` naming ``input``.

    Examples:
        >>> import torch
        >>> from stepreg import sequence_loss
        >>> gt = torch.full((1, 1, 4, 8), 5.0)
        >>> round(float(sequence_loss([gt - 2, gt - 1], gt)), 4)  # 0.9^15 * 2 + 1
        1.4118
    """
    seq = as_sequence("input", input.preds if isinstance(input, StepwiseOutput) else input)
    gt = _checks.target_map("target", target)
    _checks.same_shape("input[0]", seq[0], "target", gt)
    max_disp = _checks.positive("max_disp", max_disp, allow_inf=True)
    with torch.autocast(gt.device.type, enabled=False):  # float32 inside, whatever autocast is on
        mask, gt_safe, inv_count = valid_and_gt(gt, valid, max_disp, count_reduce)
        spec = FullResSpec(None, None, 1.0, True, tuple(sequence_weights(len(seq), gamma, "normalized")))
        return full_resolution_terms(seq, gt_safe, mask, inv_count, gt_safe, spec)


class SequenceLoss(nn.Module):
    r"""Module form of :func:`sequence_loss`: ``SequenceLoss(gamma=0.9, max_disp=700.0)``,
    ``forward(input, target, valid=None)`` → Tensor; the first call runs
    :func:`stepreg.check_inputs` once (``check_first_call=False`` skips it).

    .. math:: L = \sum_k \gamma^{15 (N-k)/(N-1)} \, \mathrm{mean}_V |d_k - d^{gt}|

    Shape: as :func:`sequence_loss`.
    """

    def __init__(self, gamma: float = 0.9, max_disp: float = 700.0, *, count_reduce: CountReduce = None,
                 check_first_call: bool = True) -> None:
        super().__init__()
        self.gamma, self.max_disp = _checks.positive("gamma", gamma), _checks.positive("max_disp", max_disp, allow_inf=True)
        self.count_reduce = count_reduce
        self.check_pending = _checks.boolean("check_first_call", check_first_call)  # see StepwiseLoss

    def extra_repr(self) -> str:
        return f"gamma={self.gamma}, max_disp={self.max_disp}"

    def forward(self, input: Predictions, target: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        if self.check_pending:
            check_inputs(input, target, valid, max_disp=self.max_disp)
            self.check_pending = False
        return sequence_loss(input, target, valid, gamma=self.gamma, max_disp=self.max_disp,
                             count_reduce=self.count_reduce)
