"""Attaching the Stepwise Regression Unit to a model of any registered family
(bare, or inside ``nn.DataParallel`` / ``DistributedDataParallel`` /
``torch.compile``), on every update block it has, from the model's one record of facts."""
from __future__ import annotations

import warnings
from typing import Any, Callable, Dict, Optional, Sequence, Union

from torch import nn

from stepreg.hooks import UpdateHookHandle, attach_update_hook, uncontrolled_message

from stepreg.reader import UpdateBlocks, UpdateReader
from stepreg.sru import StepwiseRegressionUnit

from .facts import facts_of
from .spec import ModelSpec, prediction_lists, unwrap, update_counts

__all__ = ["attach_sru", "feature_channels"]


def feature_channels(model: nn.Module, **options: Any) -> int:
    """Channels of the cost-volume features the update blocks read, from the model's record of
    facts (:func:`~stepreg.adapters.facts.facts_of`: known, measured or given): e.g.
    corr_levels·(2·corr_radius+1) = 36 for RAFT-Stereo and 162 for IGEV-Stereo's combined geometry
    features. ``options``: as :func:`attach_sru` (``update_blocks``, ``reader``, ``call``, ...).
    ``ValueError`` when a block's width is unknown (pass ``feature_channels=``) or when blocks
    read different widths (:func:`attach_sru` then gives every width its own unit)."""
    facts = facts_of(model, **options)
    widths = dict(facts.widths)
    unknown = [b for b in facts.blocks if widths.get(b) is None]
    if unknown:
        raise ValueError(f"the width of the features {unknown} of {facts.name} read is not known: pass "
                         f"feature_channels= (an int, or a dict of block name -> int), or "
                         f"reader=UpdateReader(features_arg=...) naming where their call passes them")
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
    """Build an SRU for ``model``, register it as ``model.sru`` (on the module
    inside a DataParallel/DDP/compile wrapper: the wrapper's ``state_dict`` holds
    it as ``module.sru.*``) and route every update's delta through it, in every
    update block (see :func:`stepreg.hooks.attach_update_hook`).

    What it relies on comes from the model's one record of facts
    (:func:`stepreg.adapters.facts.facts_of`; ``handle.facts``): the width of the features each
    block reads, how each block's output changes the estimate, the resolution of every call, the
    family (its m), and that the records are the estimate the model predicts.

    * Blocks that read features of one width share one unit (``model.sru``, as SR-Stereo);
      blocks of several widths (MonSter, DEFOM-Stereo) get one unit per width, in an
      ``nn.ModuleDict`` ``model.sru`` keyed ``"w<channels>"``.
    * The unit range-controls the additive update a call makes: a scale update's
      ``(s - 1) * estimate``, a block that returns the new estimate its difference to the
      old one, mapped back to what the block returns.
    * **The bound's unit** is one pixel at the finest update resolution (``|update| <= 1.5 m``
      there): a block that runs at several resolutions (a coarse-to-fine cascade) has a coarse
      call's update expressed in the finest resolution's pixels before the unit and back after,
      so every stage is held to the same bound in image pixels.
    * A block that runs and cannot be controlled (its output changes the estimate by no known
      relation, or no call of it was measured) is refused, naming it; ``uncontrolled=[names]``
      accepts those blocks unbounded (partial control), with a warning.

    Args:
        model: the model, possibly wrapped.
        m: the clip-range unit; default the family's (its
            :class:`~stepreg.adapters.ModelSpec`'s ``default_m``: 5 for RAFT-Stereo,
            2 for IGEV-Stereo).
        after: first updates of each forward pass that stay unconstrained.
        kind, call, reader, update_blocks, estimate_sign, output_sign, feature_channels, refined:
            as :class:`~stepreg.adapters.wrapper.StepwiseWrapper` (one signature for every entry point).
        uncontrolled: blocks accepted as not range-controlled.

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
    if isinstance(uncontrolled, str):
        uncontrolled = [uncontrolled]
    facts = facts_of(model, kind=kind, call=call, reader=reader, update_blocks=update_blocks,
                     estimate_sign=estimate_sign, output_sign=output_sign, feature_channels=feature_channels,
                     refined=refined)
    facts.require_records()
    inner = unwrap(model)
    if m is None:
        m = facts.require_spec().default_m
    refused = [b for b in facts.blocks if facts.relations.get(b) not in ("add", "mul", "replace")]
    unknown = [b for b in uncontrolled if b not in facts.blocks]
    if unknown:
        raise ValueError(f"uncontrolled names {unknown}, which are not update blocks of {facts.name} ({list(facts.blocks)})")
    if [b for b in refused if b not in uncontrolled]:
        raise ValueError(uncontrolled_message([b for b in refused if b not in uncontrolled], facts.relations))
    if refused:
        warnings.warn(f"the SRU leaves {facts.name}'s update block(s) {refused} unbounded (uncontrolled=): only the "
                      f"other blocks' updates are range-controlled", stacklevel=2)
    widths = {b: facts.widths.get(b) for b in facts.blocks if b not in refused}
    missing = [b for b, c in widths.items() if c is None]
    if missing:
        why = f" (the probe failed: {facts.measurement.error})" if facts.measurement and facts.measurement.error else ""
        raise ValueError(f"cannot tell the width of the features {missing} of {facts.name} read{why}: pass "
                         f"feature_channels= (an int, or a dict of block name -> int), or "
                         f"reader=UpdateReader(features_arg=...) naming where their call passes them")
    keys = sorted(set(widths.values()))
    param = next(inner.parameters(), None)

    def unit_of(channels: int) -> nn.Module:
        unit = StepwiseRegressionUnit(channels, m=m)
        if param is not None:
            unit = unit.to(device=param.device, dtype=param.dtype)
        return unit.train(inner.training)

    if len(keys) <= 1:
        unit: nn.Module = unit_of(keys[0] if keys else 1)
        routes = None
    else:
        unit = nn.ModuleDict({f"w{c}": unit_of(c) for c in keys}).train(inner.training)
        routes = {name: f"w{c}" for name, c in widths.items()}
        routes.update({b: routes[next(iter(widths))] for b in refused})  # passed through, never called
    handle = attach_update_hook(inner, unit, name="sru", after=after, update_blocks=list(facts.blocks),
                                reader=facts.reader, count_updates=update_counts,
                                predictions=prediction_lists, appended=facts.appends_last, routes=routes, relations=dict(facts.relations),
                                uncontrolled=refused, finest_factor=facts.finest if facts.cascade else None)
    handle.facts = facts
    return handle
