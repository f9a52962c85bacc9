"""Attaching the Stepwise Regression Unit to RAFT-Stereo / IGEV-Stereo objects."""
from __future__ import annotations

from typing import Optional, Union

from torch import nn

from stepreg.hooks import UpdateHookHandle, attach_update_hook
from stepreg.sru import StepwiseRegressionUnit

from .spec import ModelSpec, spec_for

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


def attach_sru(model: nn.Module, m: Optional[float] = None, after: int = 0, *,
               kind: Union[str, ModelSpec, None] = None) -> UpdateHookHandle:
    """Build an SRU for ``model``, register it as ``model.sru`` and route every
    update's delta through it (see :func:`stepreg.hooks.attach_update_hook`).

    ``m`` defaults to the paper's value for the model's family (its
    :class:`~stepreg.adapters.ModelSpec`'s ``default_m``: 5 for RAFT-Stereo, 2 for
    IGEV-Stereo; ``kind`` names the family when it cannot be recognised). The SRU
    is created on the device and dtype of the model's parameters and in the
    model's train/eval mode. ``after`` first updates of each forward pass stay
    unconstrained. ``handle.remove()`` restores the original model.
    """
    if m is None:
        m = spec_for(model, kind).default_m
    unit = StepwiseRegressionUnit(feature_channels(model), m=m)
    param = next(model.parameters(), None)
    if param is not None:
        unit = unit.to(device=param.device, dtype=param.dtype)
    unit.train(model.training)
    return attach_update_hook(model, unit, name="sru", after=after)
