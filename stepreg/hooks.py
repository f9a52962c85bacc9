"""Forward hooks on an iterative model's update blocks.

* :func:`attach_update_hook` range-controls every update's delta through a unit (the SRU);
* :class:`UpdateRecorder` records the estimate before every update and the update;
* :class:`PassGatherer` gathers the records of ``nn.DataParallel``'s replicas.

State is kept per thread (DataParallel runs its replicas in threads); docs/plugin.md has the rest.

Example (a toy model with the usual update-block call; any model works the same way):

>>> import torch
>>> from torch import nn
>>> class Update(nn.Module):
...     def forward(self, net, inp, corr, disp):
...         return net, None, corr - disp                    # (net, mask, delta)
>>> class Toy(nn.Module):
...     def __init__(self):
...         super().__init__()
...         self.update_block = Update()
...     def forward(self, corr, iters=3):
...         disp, preds = torch.zeros_like(corr), []
...         for _ in range(iters):
...             disp = disp + self.update_block(None, None, corr, disp)[2]
...             preds.append(disp)
...         return preds
>>> model, corr = Toy(), torch.full((1, 1, 2, 2), 10.0)
>>> with UpdateRecorder.for_model(model) as rec:
...     preds = model(corr)
>>> len(rec.prevs), len(rec.deltas), float(rec.deltas[0].max())
(3, 3, 10.0)
>>> class Clip(nn.Module):                                   # unit(delta, features) -> delta
...     def forward(self, delta, features):
...         return delta.clamp(-2.0, 2.0)
>>> handle = attach_update_hook(model, Clip(), name="clip")
>>> [float(p.max()) for p in model(corr)]                  # every update range-controlled
[2.0, 4.0, 6.0]
>>> handle.remove()
>>> [float(p.max()) for p in model(corr)]
[10.0, 10.0, 10.0]
"""
from __future__ import annotations

import threading
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import nn

from .estimates import additive_update, appended_last, block_output, same_estimate
from .reader import DEFAULT_READER, UpdateBlocks, UpdateReader, _first_tensor, find_update_blocks, unwrap

__all__ = ["attach_update_hook", "UpdateHookHandle", "UpdateRecorder", "PassGatherer"]


class _PerThread(threading.local):
    def __init__(self) -> None:
        self.calls = 0
        self.unit: Optional[nn.Module] = None
        self.records: Optional[List[Tuple[torch.Tensor, torch.Tensor, int]]] = None  # (prev, delta, block index)
        self.trace: Optional[List[Tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]]] = None
        self.deltas: List[torch.Tensor] = []
        self.width: Optional[int] = None
        self.key: Tuple[int, int] = (-1, 0)


class UpdateHookHandle:
    """Returned by :func:`attach_update_hook`; ``remove()`` detaches the hooks and unregisters
    ``model.<name>``. ``blocks``: the hooked blocks; ``uncontrolled``: those passed through;
    ``facts``: the model's record, where the caller gave it."""

    def __init__(self, model: nn.Module, name: str, handles: list, blocks: List[str], uncontrolled: List[str]) -> None:
        self._model, self._name, self._handles = model, name, handles
        self.blocks, self.uncontrolled = blocks, uncontrolled
        self.facts: Any = None

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []
        if self._name in self._model._modules:
            del self._model._modules[self._name]


def attach_update_hook(
    model: nn.Module,
    unit: nn.Module,
    *,
    name: str = "sru",
    after: int = 0,
    update_blocks: UpdateBlocks = None,
    reader: Optional[UpdateReader] = None,
    predictions: Optional[Callable[[Any], Sequence[Sequence[torch.Tensor]]]] = None,
    appended: Optional[Callable[[Sequence[torch.Tensor], Sequence[torch.Tensor]], bool]] = None,
    routes: Optional[Dict[str, str]] = None,
    relations: Optional[Dict[str, Optional[str]]] = None,
    uncontrolled: Sequence[str] = (),
    finest_factor: Optional[int] = None,
) -> UpdateHookHandle:
    """Register ``unit`` as ``model.<name>`` and replace every update's delta by
    ``unit(delta, features)``, in every update block.

    Args:
        model: the bare model (not a DataParallel/DDP wrapper: pass ``.module``).
        unit: e.g. :class:`stepreg.StepwiseRegressionUnit`; registered (``state_dict``: ``<name>.*``).
        after: how many first updates of each forward pass stay unconstrained, over all blocks.
        update_blocks: the modules that produce the updates (:func:`find_update_blocks`).
        predictions: ``predictions(model_output)`` -> its lists of predictions: a pass whose hooked
            update count is none of their lengths raises ``ValueError`` naming the blocks (one
            prediction more passes when ``appended`` says it came last).
        appended: ``appended(preds, deltas)`` -> whether the extra prediction came last
            (default :func:`~stepreg.estimates.appended_last`).
        routes: controlled block name -> key of its unit, when ``unit`` is an ``nn.ModuleDict``.
        relations: block name -> how its output changes the estimate
            (:data:`stepreg.estimates.RELATIONS`; None: every block is additive); the unit
            controls the additive update. An ``"effective"`` or unknown block is refused unless
            named in ``uncontrolled`` (then passed through).
        uncontrolled: blocks the caller accepts as not range-controlled.
        finest_factor: the finest update resolution of a cascade: a call at factor ``f`` has
            its update scaled by ``f / finest_factor`` before the unit and back after.

    The first forward pass checks that the model goes on with what the unit returned.
    Returns an :class:`UpdateHookHandle`; after ``remove()`` the model computes
    exactly what it computed before.
    """
    if not isinstance(model, nn.Module) or not isinstance(unit, nn.Module):
        raise TypeError("model and unit must be nn.Modules")
    if name in model._modules:
        raise ValueError(f"model already has a submodule named {name!r}; remove it first")
    if isinstance(after, bool) or not isinstance(after, int) or after < 0:
        raise ValueError(f"after must be a non-negative int, got {after!r}")
    blocks = find_update_blocks(model, update_blocks)
    reader = DEFAULT_READER if reader is None else reader
    rel = {b: ("add" if relations is None else relations.get(b)) for b, _ in blocks}
    refused = [b for b, r in rel.items() if r not in ("add", "mul", "replace") and b not in uncontrolled]
    if refused:
        why = {b: ("its output changes the estimate by none of estimate + output, estimate x output, output"
                   if rel.get(b) == "effective" else "no call of it was measured") for b in refused}
        raise ValueError(f"the SRU cannot range-control the update block(s) {refused} ("
                         + "; ".join(f"{b}: {w}" for b, w in why.items())
                         + "): pass reader=UpdateReader(...) saying where such a block's additive update is, or "
                           f"uncontrolled={refused} to accept them unbounded (partial control)")
    if routes is not None:
        if not isinstance(unit, nn.ModuleDict):
            raise TypeError("routes need unit to be an nn.ModuleDict of the units they name")
        missing = [b for b, r in rel.items() if r in ("add", "mul", "replace") and routes.get(b) not in unit]
        if missing:
            raise ValueError(f"routes name no unit for the block(s) {missing}")
    model.add_module(name, unit)
    state = _PerThread()
    checked = [False]  # the first forward pass checks that the model goes on with what the unit returned

    def before(replica, args, kwargs):
        state.calls = 0
        state.deltas = []
        state.unit = getattr(replica, name, unit)  # this replica's copy under DataParallel
        state.trace = None if checked[0] else []
        x = _first_tensor(args, kwargs)
        state.width = None if x is None else int(x.shape[-1])

    def hook_for(block: str):
        key = routes.get(block) if routes is not None else None
        return lambda module, args, kwargs, output: hook(module, args, kwargs, output, key, rel[block])

    def hook(_module, args, kwargs, output, key, relation):
        call = reader.read(args, kwargs, output)
        if call is None:
            return None
        index = state.calls
        state.calls += 1
        delta = call.delta
        if index >= after and relation in ("add", "mul", "replace"):
            if call.features is None:
                raise ValueError("an update block was called without cost-volume features to feed the SRU")
            own = state.unit or unit
            own = own[key] if key is not None else own
            s = 1.0
            if finest_factor is not None:
                if state.width is None:
                    raise ValueError("the model's update blocks run at several resolutions, and the width of the "
                                     "images it was called with is not visible to the SRU (no 4-D tensor argument)")
                s = state.width / call.disp.shape[-1] / finest_factor
            try:
                update = additive_update(relation, call.disp, call.delta)
                controlled = own(update, call.features) if s == 1.0 else own(update * s, call.features) / s
                delta = block_output(relation, call.disp, controlled, call.delta)
            except ValueError as exc:
                width = call.features.shape[1] if isinstance(call.features, torch.Tensor) and call.features.dim() > 1 \
                    else "?"
                raise ValueError(
                    f"{exc}: an update block passed the {name} features it was not built for. Pass "
                    f"feature_channels={width} to attach_sru (the width this block reads), update_blocks=[...] to "
                    f"give blocks of another width their own unit, or reader=UpdateReader(features_arg=...) if the "
                    f"block reads its cost-volume features at another argument") from None
        if state.trace is not None and relation in ("add", "mul", "replace"):
            state.trace.append((call.disp[:, :1].detach(), call.delta[:, :1].detach(), delta[:, :1].detach(), relation))
        state.deltas.append(delta.detach())  # references: for a pass with one more prediction than updates
        return None if delta is call.delta else reader.with_delta(output, delta)

    def check(_replica, _args, output):
        lists = predictions(output) if predictions is not None else []
        expected = sorted({len(p) for p in lists})
        if expected and state.calls not in expected and not (state.calls > 0 and any(
                len(p) == state.calls + 1 and (appended or appended_last)(p, state.deltas) for p in lists)):
            raise ValueError(
                f"the SRU saw {state.calls} update(s) in update block(s) {[b for b, _ in blocks]} but the model "
                f"made {' or '.join(map(str, expected))}: some updates come from other modules. Pass update_blocks=[...] naming every "
                f"module that returns a disparity update (and reader=UpdateReader(...) if its call differs)"
            )
        if state.trace:
            prevs = [t[0] for t in state.trace]
            for j, (prev, raw, ctrl, relation) in enumerate(state.trace[:-1]):
                later = prevs[j + 1:]  # ignored: no later call reads the controlled result, one reads the raw one
                if not torch.equal(raw, ctrl) and not any(
                        same_estimate(p, prev + additive_update(relation, prev, ctrl)) for p in later) and any(
                        same_estimate(p, prev + additive_update(relation, prev, raw)) for p in later):
                    raise ValueError(f"update {j} of the block(s) {[b for b, _ in blocks]}: the model went on with "
                                     f"the block's own update, not with the one the {name} returned, so the {name} "
                                     f"would control nothing. Pass update_blocks=[...] / reader=UpdateReader(...) "
                                     f"naming where the model takes its update from")
            checked[0] = True
        state.trace = None

    # Run eagerly under torch.compile (graph break): the per-thread state is Python state.
    before, check = (torch.compiler.disable(f) for f in (before, check))
    handles = [model.register_forward_pre_hook(before, with_kwargs=True), model.register_forward_hook(check)]
    handles += [block.register_forward_hook(torch.compiler.disable(hook_for(b)), with_kwargs=True, prepend=True)
                for b, block in blocks]
    return UpdateHookHandle(model, name, handles, [b for b, _ in blocks],
                            [b for b, r in rel.items() if r not in ("add", "mul", "replace")])


class UpdateRecorder:
    """Record every update of a model's update blocks (in call order), inside a ``with`` block:
    ``prevs[k]``, the estimate before update k, detached, and ``deltas[k]``, the update with its
    graph (after an attached SRU); [B,1,h,w] (the first channel), kept per thread.

    Args:
        negate: the blocks' estimate and updates are −disparity (RAFT-Stereo): records negated.
    """

    def __init__(self, update_blocks: Union[nn.Module, Sequence[nn.Module]], *, negate: bool = False,
                 reader: Optional[UpdateReader] = None) -> None:
        blocks = [update_blocks] if isinstance(update_blocks, nn.Module) else list(update_blocks)
        if not blocks or not all(isinstance(b, nn.Module) for b in blocks):
            raise TypeError(f"update_blocks must be an nn.Module or a sequence of them, got {update_blocks!r}")
        self.blocks = blocks
        self.sign = -1.0 if negate else 1.0
        self.reader = reader if reader is not None else DEFAULT_READER
        self._state = _PerThread()
        self._handles: list = []
        self._lock = threading.Lock()
        self._recording_threads: set = set()
        # Eager under torch.compile (records are Python state); made once per block: making one costs ~20 ms.
        self._eager_hooks = [torch.compiler.disable(self._hook_for(i)) for i in range(len(blocks))]

    @classmethod
    def for_model(cls, model: nn.Module, *, negate: bool = False, update_blocks: UpdateBlocks = None,
                  reader: Optional[UpdateReader] = None) -> "UpdateRecorder":
        """A recorder on every update block of ``model`` (:func:`find_update_blocks`;
        a DataParallel/DDP/compile wrapper is seen through)."""
        blocks = [b for _, b in find_update_blocks(unwrap(model), update_blocks)]
        return cls(blocks, negate=negate, reader=reader)

    def _hook_for(self, index: int):
        def hook(_module, args, kwargs, output):
            call = self.reader.read(args, kwargs, output)
            if call is None:
                return None
            if not self._state.records:  # this thread's first update since the last clear
                self._state.records = []
                with self._lock:
                    self._recording_threads.add(threading.get_ident())
            prev, delta = call.disp[:, :1].detach(), call.delta[:, :1]
            if self.sign != 1.0:  # RAFT-Stereo's flow: negated; positive disparity is kept as it is (no copy)
                prev, delta = -prev, -delta
            self._state.records.append((prev, delta, index))
        return hook

    def register(self) -> list:
        """Hook every block (until the returned handles' ``remove()``); ``with`` does it for its block."""
        return [b.register_forward_hook(h, with_kwargs=True) for b, h in zip(self.blocks, self._eager_hooks)]

    def _records(self) -> List[Tuple[torch.Tensor, torch.Tensor, int]]:
        records = self._state.records
        if not records:
            with self._lock:
                elsewhere = bool(self._recording_threads - {threading.get_ident()})
            if elsewhere:
                raise RuntimeError(
                    "the updates were recorded in other threads (nn.DataParallel runs its replicas in threads): "
                    "use stepreg.adapters.wrap(model), which gathers every replica's records along the batch"
                )
        return records or []

    @property
    def prevs(self) -> List[torch.Tensor]:
        return [r[0] for r in self._records()]

    @property
    def deltas(self) -> List[torch.Tensor]:
        return [r[1] for r in self._records()]

    def clear(self) -> None:
        """Forget this thread's records."""
        self._state.records = []

    def take(self) -> Tuple[List[torch.Tensor], List[torch.Tensor], List[int]]:
        """``(prevs, deltas, sources)`` recorded by this thread since the last ``take``/``clear``
        (``sources``: the index in ``blocks`` of the block of each record); then clears them."""
        records = self._state.records or []
        self.clear()
        return [r[0] for r in records], [r[1] for r in records], [r[2] for r in records]

    def __enter__(self) -> "UpdateRecorder":
        self.clear()
        with self._lock:
            self._recording_threads.clear()
        self._handles = self.register()
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []


class Pass(NamedTuple):
    """One forward pass's records: :class:`UpdateRecorder`'s ``take()``."""

    prevs: List[torch.Tensor]
    outs: List[torch.Tensor]
    sources: List[int]


class PassGatherer:
    """The :class:`UpdateRecorder` records of a model's forward passes, tagged with their replica
    (device, input chunk): :meth:`take` concatenates ``nn.DataParallel``'s along the batch, in its
    order. ``register()`` hooks until ``remove()``; ``with`` does it for its block."""

    def __init__(self, model: nn.Module, recorder: UpdateRecorder) -> None:
        self.model, self.recorder = model, recorder
        self._passes: Dict[int, Tuple[Tuple[int, int], Pass]] = {}
        self._lock = threading.Lock()
        self._handles: list = []
        self._state = _PerThread()

        def before(_module, args, kwargs):
            recorder.clear()
            x = _first_tensor(args, kwargs)
            self._state.key = (-1, 0) if x is None else (x.device.index if x.device.index is not None else -1,
                                                        x.data_ptr())

        def after(_module, _args, _output):
            with self._lock:
                self._passes[threading.get_ident()] = (self._state.key, Pass(*recorder.take()))

        self._before, self._after = torch.compiler.disable(before), torch.compiler.disable(after)

    def register(self) -> "PassGatherer":
        self._handles = [self.model.register_forward_pre_hook(self._before, with_kwargs=True),
                         self.model.register_forward_hook(self._after)] + self.recorder.register()
        return self

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def __enter__(self) -> "PassGatherer":
        with self._lock:
            self._passes = {}
        return self.register()

    def __exit__(self, *exc) -> None:
        self.remove()

    def take(self, device_ids: Sequence[int] = ()) -> Pass:
        """The latest forward pass's records, every replica's along the batch; then forgets them.
        ``ValueError`` when no pass was recorded, or the replicas made different updates."""
        with self._lock:
            passes, self._passes = self._passes, {}
        if not passes:
            raise ValueError("no forward pass of the model was recorded since the last call: call the model, "
                             "then the criterion on its outputs")
        order = list(device_ids)
        ranked = sorted(passes.values(), key=lambda kp: (order.index(kp[0][0]) if kp[0][0] in order else len(order),
                                                         kp[0]))
        first = ranked[0][1]
        if len(ranked) == 1:
            return first
        if len({len(p.prevs) for _, p in ranked}) != 1 or len({tuple(p.sources) for _, p in ranked}) != 1:
            raise ValueError(f"the replicas recorded different updates {sorted(len(p.prevs) for _, p in ranked)}")
        cat = lambda key: [torch.cat([getattr(p, key)[k] for _, p in ranked]) for k in range(len(first.prevs))]  # noqa: E731
        return Pass(cat("prevs"), cat("outs"), first.sources)
