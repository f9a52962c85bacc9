"""Attaching the Stepwise Regression Unit to every update block of a model, from its record of facts."""
from __future__ import annotations

import warnings
from typing import Any, Callable, Dict, Optional, Sequence, Union

from torch import nn

from stepreg.hooks import UpdateHookHandle, attach_update_hook

from stepreg.reader import UpdateBlocks, UpdateReader
from stepreg.sru import StepwiseRegressionUnit

from .facts import facts_of
from .spec import ModelSpec, candidates, unwrap

__all__ = ["attach_sru", "feature_channels"]


def feature_channels(model: nn.Module, **options: Any) -> int:
    """Channels of the cost-volume features the update blocks read, from the model's record of
    facts (36 for RAFT-Stereo, 162 for IGEV-Stereo); ``options``: as :func:`attach_sru`.
    ``ValueError`` when a block's width is unknown or when blocks read different widths."""
    facts = facts_of(model, **options)
    widths = facts.require_widths(facts.blocks)
    if len(set(widths.values())) > 1:
        raise ValueError(f"the update blocks of {facts.name} read features of different widths {widths}: "
                         f"one width cannot describe them all (attach_sru gives every width its own unit)")
    return next(iter(widths.values()))


def attach_sru(model: nn.Module, m: Optional[float] = None, after: int = 0, *,
               kind: Union[str, ModelSpec, None] = None, call: Optional[Callable[..., Any]] = None,
               reader: Optional[UpdateReader] = None, update_blocks: UpdateBlocks = None,
               estimate_sign: Optional[int] = None, output_sign: Optional[int] = None,
               feature_channels: Union[int, Dict[str, int], None] = None, refined: Optional[bool] = None,
               uncontrolled: Sequence[str] = ()) -> UpdateHookHandle:
    """Build an SRU for ``model``, register it as ``model.sru`` (on the module inside a wrapper)
    and route every update's delta through it (:func:`stepreg.hooks.attach_update_hook`), from the
    model's record of facts (``handle.facts``); docs/plugin.md, "The SRU's bound", says how.

    Args:
        m: the clip-range unit (default: the family's ``default_m``, 5 for RAFT-Stereo, 2 for
            IGEV-Stereo).
        after: first updates of each forward pass that stay unconstrained.
        kind, call, reader, update_blocks, estimate_sign, output_sign, feature_channels, refined:
            as :class:`~stepreg.adapters.wrapper.StepwiseWrapper` (one signature for every entry point).
        uncontrolled: blocks accepted as not range-controlled.

    A ``DistributedDataParallel`` model is refused (attach, then build DDP), as a block that cannot
    be controlled and is not named in ``uncontrolled``, and a training pass whose predictions do
    not match the updates the SRU saw. ``handle.remove()`` restores the model.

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
    if isinstance(uncontrolled, str):
        uncontrolled = [uncontrolled]
    facts = facts_of(model, kind=kind, call=call, reader=reader, update_blocks=update_blocks,
                     estimate_sign=estimate_sign, output_sign=output_sign, feature_channels=feature_channels,
                     refined=refined)
    facts.require_records()
    inner = unwrap(model)
    if m is None:
        m = facts.require_spec().default_m
    unknown = [b for b in uncontrolled if b not in facts.blocks]
    if unknown:
        raise ValueError(f"uncontrolled names {unknown}, which are not update blocks of {facts.name} ({list(facts.blocks)})")
    widths = facts.require_widths([b for b in facts.blocks if facts.relations.get(b) in ("add", "mul", "replace")])
    keys = sorted(set(widths.values())) or [1]
    units = {f"w{c}": StepwiseRegressionUnit(c, m=m) for c in keys}  # one per width: an nn.ModuleDict
    unit: nn.Module = nn.ModuleDict(units) if len(keys) > 1 else units[f"w{keys[0]}"]
    param = next(inner.parameters(), None)
    if param is not None:
        unit.to(device=param.device, dtype=param.dtype)
    unit.train(inner.training)
    routes = {name: f"w{c}" for name, c in widths.items()} if len(keys) > 1 else None
    handle = attach_update_hook(inner, unit, name="sru", after=after, update_blocks=list(facts.blocks),
                                reader=facts.reader, predictions=lambda out: [p for _, p in candidates(out)],
                                appended=facts.appends_last, routes=routes, relations=dict(facts.relations),
                                uncontrolled=uncontrolled,
                                finest_factor=facts.finest if facts.cascade else None)
    if handle.uncontrolled:  # the hook refused those not named in uncontrolled=
        warnings.warn(f"the SRU leaves {facts.name}'s update block(s) {handle.uncontrolled} unbounded (uncontrolled=): "
                      f"only the other blocks' updates are range-controlled", stacklevel=2)
    handle.facts = facts
    return handle
