"""One look at a loss's inputs: :func:`check_inputs`, the check (raw flow = −disparity passed
as disparity, non-finite predictions) that the losses cannot afford on every call, as it reads
values back to the host; :class:`~stepreg.StepwiseLoss` and :class:`~stepreg.SequenceLoss` run
it on their first call."""
from __future__ import annotations

import math
import warnings
from typing import Optional, Union

import torch

from .. import _checks
from ._terms import Predictions, as_sequence
from .output import StepwiseOutput

__all__ = ["check_inputs", "OPPOSITE_SHARE", "SIGN_PIXELS"]

#: Refuse when the prediction's sign is opposite to the target's on more than this share ...
OPPOSITE_SHARE = 0.9
#: ... of at least this many pixels where both have a sign (``|gt| >= 1`` px, ``|pred| >= 0.5`` px).
SIGN_PIXELS = 64


def check_inputs(input: Union[Predictions, StepwiseOutput], target: torch.Tensor,
                 valid: Optional[torch.Tensor] = None, *, init: Optional[torch.Tensor] = None,
                 max_disp: float = math.inf) -> None:
    """Check once what the losses take on trust: predictions of the target's sign, finite where
    they count, and a target of which some pixels count. Reads the values back to the host
    (one synchronisation): call it once, on the first batch, not on every step.

    Among the pixels that count (``valid``, finite target, ``|target| < max_disp``) with
    ``|target| >= 1`` px and ``|prediction| >= 0.5`` px, the last prediction (and ``init``)
    must not have the opposite sign on more than ``OPPOSITE_SHARE`` (90 %) of at least
    ``SIGN_PIXELS`` (64) of them: that is flow = −disparity passed as disparity (an untrained
    model's predictions near zero, or of mixed sign, pass). A target and predictions that are
    *both* negated give the same loss and pass.

    Raises:
        ValueError: the last prediction or ``init`` has the opposite sign of ``target`` (the
            message gives the share and the fix: negate it, or take the outputs of
            :func:`stepreg.adapters.wrap`, which are positive disparity), or a prediction is
            non-finite on pixels that count.
        TypeError: as the losses, for arguments that are not real tensors.

    Warns:
        UserWarning: no pixel counts (a target above ``max_disp`` everywhere, e.g. KITTI's
            16-bit PNG values not divided by 256, or an empty mask): the losses give 0.

    Example:
        >>> import torch
        >>> gt = torch.full((1, 1, 16, 16), 10.0)
        >>> check_inputs([torch.full_like(gt, 9.0)], gt)                 # passes silently
        >>> try:
        ...     check_inputs([torch.full_like(gt, -9.0)], gt)             # flow, not disparity
        ... except ValueError as err:
        ...     print(str(err)[:60])
        input[-1] has the opposite sign of target on 100.0 % of the
    """
    preds = input.preds if isinstance(input, StepwiseOutput) else input
    if isinstance(input, StepwiseOutput) and init is None:
        init = input.init
    seq = as_sequence("input", preds)
    target = _checks.target_map("target", target)
    _checks.same_shape("input[0]", seq[0], "target", target)
    max_disp = _checks.positive("max_disp", max_disp, allow_inf=True)
    with torch.no_grad():
        gt = target.detach().float()
        counts = torch.isfinite(gt) & (gt.abs() < max_disp)
        counts &= _checks.as_bool_mask(_checks.valid_mask(valid, target), target)
        if not bool(counts.any()):
            finite = gt[torch.isfinite(gt)]
            largest = f"; its largest |value| is {float(finite.abs().max()):g}" if finite.numel() else ""
            warnings.warn(f"no pixel of target counts (valid, finite, |target| < max_disp = {max_disp:g}){largest}: "
                          f"the losses give 0 (is target in pixels?)", UserWarning, stacklevel=2)
            return
        for i, p in enumerate(seq):
            bad = counts & ~torch.isfinite(p.detach())
            if bool(bad.any()):
                raise ValueError(f"input[{i}] is not finite on {int(bad.sum())} of the {int(counts.sum())} pixels "
                                 f"that count: the loss would be NaN")
        named = [("input[-1]", seq[-1])] + ([("init", _checks.image_map("init", init))] if init is not None else [])
        for name, p in named:
            p = p.detach().float()
            signed = counts & (gt.abs() >= 1.0) & (p.abs() >= 0.5)
            n = int(signed.sum())
            if n < SIGN_PIXELS:
                continue
            share = float((signed & (torch.sign(p) != torch.sign(gt))).sum()) / n
            if share > OPPOSITE_SHARE:
                raise ValueError(
                    f"{name} has the opposite sign of target on {100 * share:.1f} % of the {n} pixels where both "
                    f"have one: the losses take positive disparity, and this looks like flow = -disparity "
                    f"(RAFT-Stereo's and IGEV-Stereo's raw outputs): pass -{name.split('[')[0]}, or the outputs of "
                    f"stepreg.adapters.wrap(model), which are disparity")
