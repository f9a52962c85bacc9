"""Attaching the Stepwise Regression Unit to a model of any registered family
(bare, or inside ``nn.DataParallel`` / ``DistributedDataParallel`` /
``torch.compile``), on every update block it has."""
from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Union

from torch import nn

from stepreg.hooks import (DEFAULT_READER, UpdateBlocks, UpdateHookHandle, UpdateReader, attach_update_hook,
                           encoder_width, find_update_blocks)
from stepreg.sru import StepwiseRegressionUnit

from .probe import measure, plain_call
from .spec import ModelSpec, unwrap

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
        width = encoder_width(block)
        if width is not None:
            widths[name] = width
    if not widths:
        raise ValueError(f"{type(inner).__name__} has no update_block.encoder.convc1 to read the feature width from: "
                         f"pass feature_channels= (the channels of the features its update blocks read)")
    if len(set(widths.values())) > 1:
        raise ValueError(f"the update blocks of {type(inner).__name__} read features of different widths {widths}: "
                         f"one width cannot describe them all (attach_sru gives every width its own unit)")
    return next(iter(widths.values()))




def attach_sru(model: nn.Module, m: Optional[float] = None, after: int = 0, *,
               kind: Union[str, ModelSpec, None] = None, update_blocks: UpdateBlocks = None,
               reader: Optional[UpdateReader] = None,
               feature_channels: Union[int, Dict[str, int], None] = None,
               call: Optional[Callable[..., Any]] = None) -> UpdateHookHandle:
    """Build an SRU for ``model``, register it as ``model.sru`` (on the module
    inside a DataParallel/DDP/compile wrapper: the wrapper's ``state_dict`` holds
    it as ``module.sru.*``) and route every update's delta through it, in every
    update block (see :func:`stepreg.hooks.attach_update_hook`).

    What it relies on is measured on the model (:func:`stepreg.adapters.probe.facts_for`:
    a few forward passes without gradients on a synthetic pair, for any model that is not
    this package's own implementation): the width of the features each block reads, how
    each block's output changes the estimate, and the family (its m).

    * Blocks that read features of one width share one unit (``model.sru``, as SR-Stereo);
      blocks of several widths (MonSter, DEFOM-Stereo) get one unit per width, in an
      ``nn.ModuleDict`` ``model.sru`` keyed ``"w<channels>"``.
    * The unit range-controls the additive update a call makes: a scale update's
      ``(s - 1) * estimate``, a block that returns the new estimate its difference to the
      old one, mapped back to what the block returns. A block whose relation could not be
      measured (``"effective"``) is not range-controlled; ``handle.uncontrolled`` names it.

    Args:
        model: the model, possibly wrapped.
        m: the clip-range unit; default the family's (its
            :class:`~stepreg.adapters.ModelSpec`'s ``default_m``: 5 for RAFT-Stereo,
            2 for IGEV-Stereo).
        after: first updates of each forward pass that stay unconstrained.
        kind: the family (checked against the measured sign of the estimate).
        update_blocks, reader: which modules make the updates and how their calls
            read (default: every submodule named like an update block, with
            RAFT-Stereo's / IGEV-Stereo's call).
        feature_channels: width of the features the blocks read, one int for all or a
            dict block name -> int (default: measured).
        call: how the model is called for the measurement,
            ``call(model, left, right, iters)`` (default ``model(left, right)``;
            :func:`~stepreg.adapters.dict_call` for ``forward(dict)``).

    A ``DistributedDataParallel`` model is refused (it would not synchronise the
    SRU's gradients): attach to the model, then build DDP around it.

    In training mode, a forward pass whose predictions outnumber (or undercount)
    the updates the SRU saw raises ``ValueError`` naming the blocks: partial
    coverage cannot go unnoticed (one prediction more than updates is taken for an
    appended refinement, as DLNR's). The SRU is created on the device and dtype of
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
    blocks = find_update_blocks(inner, update_blocks)
    reader = DEFAULT_READER if reader is None else reader
    facts, spec, _ = measure(inner, blocks, reader, plain_call if call is None else call, kind)
    if m is None:
        m = spec.default_m
    widths = _widths(inner, blocks, facts, feature_channels)
    keys = sorted(set(widths.values()))
    param = next(inner.parameters(), None)

    def unit_of(channels: int) -> nn.Module:
        unit = StepwiseRegressionUnit(channels, m=m)
        if param is not None:
            unit = unit.to(device=param.device, dtype=param.dtype)
        return unit.train(inner.training)

    if len(keys) == 1:
        unit: nn.Module = unit_of(keys[0])
        routes = None
    else:
        unit = nn.ModuleDict({f"w{c}": unit_of(c) for c in keys}).train(inner.training)
        routes = {name: f"w{c}" for name, c in widths.items()}
    return attach_update_hook(inner, unit, name="sru", after=after, update_blocks=[n for n, _ in blocks],
                              reader=reader, count_updates=spec.count_updates,
                              predictions=lambda out: [p for _, p in spec.training_candidates(out)], routes=routes,
                              relations=dict(facts.relations) if facts.error is None else None)


def _widths(inner: nn.Module, blocks, facts, given) -> Dict[str, int]:
    """Block name -> the width of the features it reads: given, else measured, else its
    ``encoder.convc1`` input (when the probe could not run)."""
    if given is not None and not isinstance(given, (int, dict)) or isinstance(given, bool):
        raise TypeError(f"feature_channels must be an int or a dict of block name -> int, got {given!r}")
    out = {}
    for name, block in blocks:
        value = given.get(name) if isinstance(given, dict) else given
        if value is None:
            value = facts.widths.get(name)
        if value is None and facts.error is not None:
            value = encoder_width(block)
        if value is None:
            why = f" (the probe failed: {facts.error})" if facts.error else ""
            raise ValueError(f"cannot tell the width of the features {name!r} of {type(inner).__name__} reads{why}: "
                             f"pass feature_channels= (an int, or a dict of block name -> int), or "
                             f"reader=UpdateReader(features_arg=...) naming where its call passes them")
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"feature_channels for {name!r} must be a positive int, got {value!r}")
        out[name] = value
    return out
