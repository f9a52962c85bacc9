"""Attaching the Stepwise Regression Unit to a model of any registered family
(bare, or inside ``nn.DataParallel`` / ``DistributedDataParallel`` /
``torch.compile``), on every update block it has."""
from __future__ import annotations

from typing import Optional, Union

from torch import nn

from stepreg.hooks import UpdateBlocks, UpdateHookHandle, UpdateReader, attach_update_hook, find_update_blocks
from stepreg.sru import StepwiseRegressionUnit

from .spec import ModelSpec, spec_for, unwrap

__all__ = ["attach_sru", "feature_channels"]


def feature_channels(model: nn.Module, update_blocks: UpdateBlocks = None) -> int:
    """Channels of the cost-volume features the update blocks read: the input
    width of their motion encoder's first correlation conv (``encoder.convc1``),
    e.g. corr_levels·(2·corr_radius+1) = 36 for RAFT-Stereo and 162 for
    IGEV-Stereo's combined geometry features. Works on upstream objects and
    wrapped models too. ``ValueError`` when no block has that layout (pass
    ``feature_channels=`` to :func:`attach_sru`) or when blocks disagree."""
    inner = unwrap(model)
    widths = {}
    for name, block in find_update_blocks(inner, update_blocks):
        conv = getattr(getattr(block, "encoder", None), "convc1", None)
        if isinstance(conv, nn.Conv2d):
            widths[name] = int(conv.in_channels)
    if not widths:
        raise ValueError(f"{type(inner).__name__} has no update_block.encoder.convc1 to read the feature width from: "
                         f"pass feature_channels= (the channels of the features its update blocks read)")
    if len(set(widths.values())) > 1:
        raise ValueError(f"the update blocks of {type(inner).__name__} read features of different widths {widths}: "
                         f"one SRU cannot serve them all; pass update_blocks=[...] with blocks of one width")
    return next(iter(widths.values()))


_feature_channels_of = feature_channels  # attach_sru's argument of the same name shadows it


def attach_sru(model: nn.Module, m: Optional[float] = None, after: int = 0, *,
               kind: Union[str, ModelSpec, None] = None, update_blocks: UpdateBlocks = None,
               reader: Optional[UpdateReader] = None, feature_channels: Optional[int] = None) -> UpdateHookHandle:
    """Build an SRU for ``model``, register it as ``model.sru`` (on the module
    inside a DataParallel/DDP/compile wrapper: the wrapper's ``state_dict`` holds
    it as ``module.sru.*``) and route every update's delta through it, in every
    update block (see :func:`stepreg.hooks.attach_update_hook`).

    Args:
        model: the model, possibly wrapped.
        m: the clip-range unit; default the family's (its
            :class:`~stepreg.adapters.ModelSpec`'s ``default_m``: 5 for RAFT-Stereo,
            2 for IGEV-Stereo).
        after: first updates of each forward pass that stay unconstrained.
        kind: the family when it cannot be recognised from the model's structure.
        update_blocks, reader: which modules make the updates and how their calls
            read (default: every submodule named like an update block, with
            RAFT-Stereo's / IGEV-Stereo's call).
        feature_channels: width of the features they read (default: read from
            ``encoder.convc1``).

    A ``DistributedDataParallel`` model is refused (it would not synchronise the
    SRU's gradients): attach to the model, then build DDP around it.

    In training mode, a forward pass whose predictions outnumber (or undercount)
    the updates the SRU saw raises ``ValueError`` naming the blocks: partial
    coverage cannot go unnoticed. The SRU is created on the device and dtype of
    the model's parameters and in the model's train/eval mode.
    ``handle.remove()`` restores the original model.

    Example:
        >>> import torch
        >>> from stepreg.adapters import attach_sru, model_spec
        >>> model = model_spec("raft_stereo").build("tiny")
        >>> handle = attach_sru(model)                           # m = 5, RAFT-Stereo's
        >>> type(model.sru).__name__, model.sru.m
        ('StepwiseRegressionUnit', 5.0)
        >>> any(k.startswith("sru.") for k in model.state_dict())
        True
        >>> handle.remove()
        >>> hasattr(model, "sru")
        False
    """
    if isinstance(model, nn.parallel.DistributedDataParallel):
        raise ValueError(
            "DistributedDataParallel fixes the parameters it synchronises when it is built, so an SRU attached "
            "now would train apart on every rank: attach it to the model first, then wrap it "
            "(attach_sru(model); ddp = DistributedDataParallel(model, ...))"
        )
    inner = unwrap(model)
    spec = spec_for(inner, kind)
    if m is None:
        m = spec.default_m
    channels = _feature_channels_of(inner, update_blocks) if feature_channels is None else feature_channels
    unit = StepwiseRegressionUnit(channels, m=m)
    param = next(inner.parameters(), None)
    if param is not None:
        unit = unit.to(device=param.device, dtype=param.dtype)
    unit.train(inner.training)
    return attach_update_hook(inner, unit, name="sru", after=after, update_blocks=update_blocks, reader=reader,
                              count_updates=spec.count_updates)

