"""Attaching the Stepwise Regression Unit to RAFT-Stereo / IGEV-Stereo objects."""
from __future__ import annotations

from torch import nn

from stepreg.hooks import UpdateHookHandle, attach_update_hook
from stepreg.sru import StepwiseRegressionUnit

__all__ = ["attach_sru", "feature_channels"]


def feature_channels(model: nn.Module) -> int:
    """Channels of the cost-volume features the update block reads: the input
    width of its motion encoder's first correlation conv (``encoder.convc1``),
    e.g. corr_levels·(2·corr_radius+1) = 36 for RAFT-Stereo and 162 for
    IGEV-Stereo's combined geometry features. Works on upstream objects too."""
    try:
        return int(model.update_block.encoder.convc1.in_channels)
    except AttributeError:
        raise ValueError(
            f"{type(model).__name__} has no update_block.encoder.convc1: not a RAFT-Stereo/IGEV-Stereo layout"
        ) from None


def attach_sru(model: nn.Module, m: float, after: int = 0) -> UpdateHookHandle:
    """Build an SRU for ``model``, register it as ``model.sru`` and route every
    update's delta through it (see :func:`stepreg.hooks.attach_update_hook`).

    The SRU is created on the device and dtype of the model's parameters and in
    the model's train/eval mode. ``after`` first updates of each forward pass
    stay unconstrained. ``handle.remove()`` restores the original model.
    """
    unit = StepwiseRegressionUnit(feature_channels(model), m=m)
    param = next(model.parameters(), None)
    if param is not None:
        unit = unit.to(device=param.device, dtype=param.dtype)
    unit.train(model.training)
    return attach_update_hook(model, unit, name="sru", after=after)
