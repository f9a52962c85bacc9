"""One forward pass, every quantity stepwise_loss needs, for any registered model
family, bare or inside ``nn.DataParallel``, ``DistributedDataParallel`` or
``torch.compile``.

What :class:`StepwiseWrapper` makes sure of, on models nobody here wrote:

* **every update is recorded**: it hooks every update block
  (:func:`stepreg.hooks.find_update_blocks`, or ``update_blocks=``) and refuses a
  forward pass in which it recorded another number of updates than the model
  returned predictions, naming the blocks it hooked and what to pass;
* **the sign is the model's**: the recorded low-resolution estimates are
  ``spec.sign * disparity``; the sign of the returned predictions is measured on
  the first forward pass (they must correlate with the recorded estimates, up to
  the resolution factor) or given as ``output_sign``; a measurement that
  contradicts ``output_sign``, or none that can tell, raises — never a silent flip;
* **wrappers are seen through**: under ``nn.DataParallel`` each replica records
  its own updates in its own thread and returns them with its outputs, so that
  DataParallel gathers them along the batch in device order, exactly like the
  predictions; DDP and compiled modules are called as they are, with the hooks
  on the module inside.
"""
from __future__ import annotations

import math
from typing import Any, Callable, List, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

from stepreg.estimates import appended_last, cosine
from stepreg.hooks import (DEFAULT_READER, StepwiseOutput, UpdateBlocks, UpdateReader, UpdateRecorder,
                           find_update_blocks)

from .probe import effective_update, measure, plain_call
from .spec import ModelSpec, measured_factor, spec_for, unwrap
from .sru import attach_sru

__all__ = ["StepwiseOutput", "StepwiseWrapper", "wrap", "model_kind", "relative_sign", "SIGN_THRESHOLD", "dict_call",
           "plain_call"]


def model_kind(model: nn.Module) -> str:
    """The registered family name of ``model`` (``"raft_stereo"``, ``"igev_stereo"``, ...):
    :func:`stepreg.adapters.spec_for` ``(model).name``."""
    return spec_for(model).name


@torch.no_grad()
def relative_sign(preds: Sequence[torch.Tensor], prevs: Sequence[torch.Tensor], deltas: Sequence[torch.Tensor],
                  factor: int) -> float:
    """How the full-resolution predictions relate to the recorded disparity
    (``prevs[k] + deltas[k]``, scaled by ``factor``): the cosine similarity of each
    prediction pooled to the update resolution with the recorded estimate after
    its update, over all updates. Near +1 when the predictions are the disparity,
    near -1 when they are its negative (0.99 for a freshly initialised
    IGEV-Stereo, -0.66 for RAFT-Stereo's flow), near 0 when they cannot be told
    apart (e.g. all-zero outputs); NaN for non-finite values. One host sync."""
    pairs = [(F.adaptive_avg_pool2d(p[:, :1].float(), tuple(prev.shape[-2:])),
              (prev.float() + delta.detach().float()) * factor) for p, prev, delta in zip(preds, prevs, deltas)]
    return float(cosine(pairs)) if pairs else 0.0


SIGN_THRESHOLD = 0.3  # |cosine| below it: the sign cannot be told


ModelCall = Callable[..., Any]


def dict_call(left_key: str = "left", right_key: str = "right", iters_key: Optional[str] = None,
              **fixed: Any) -> ModelCall:
    """A ``call=`` for models with OpenStereo's convention, ``forward(data: dict) -> dict``:
    the images go in under ``left_key`` / ``right_key`` (with ``fixed`` entries, and the
    update count under ``iters_key`` when the model reads it from the dict; otherwise it is
    the model's configured one, and ``wrap`` checks the updates it made against the
    predictions it returned)."""
    def call(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters: int, **kwargs: Any) -> Any:
        data = {left_key: left, right_key: right, **fixed, **kwargs}
        if iters_key is not None:
            data[iters_key] = iters
        return model(data)
    return call


class _Recording(nn.Module):
    """What each DataParallel replica runs: the model's forward, then its own
    (thread-local) records, returned with the outputs so that DataParallel gathers
    them along the batch."""

    def __init__(self, model: nn.Module, recorder: UpdateRecorder, call: "ModelCall") -> None:
        super().__init__()
        self.model = model
        self._recorder = [recorder]  # not a submodule
        self._call = call

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int, **kwargs: Any):
        recorder = self._recorder[0]
        recorder.clear()
        out = self._call(self.model, left, right, iters, **kwargs)
        prevs, deltas = recorder.take()
        return out, prevs, deltas


class StepwiseWrapper(nn.Module):
    """``forward(left, right, iters=12)`` → :class:`StepwiseOutput`.

    Wraps a model of a registered family (ours, an upstream object, a descendant
    with the family's structure; bare or inside ``nn.DataParallel``,
    ``DistributedDataParallel`` or ``torch.compile``) in its training call;
    images [B,3,H,W] in 0–255 as the models expect. The wrapped model is a
    registered submodule (``.model``), so optimisers, DDP and ``state_dict``
    (keys prefixed ``model.``) see every parameter, an attached SRU's included.

    Args:
        model: the model, possibly wrapped.
        kind: the family (a registered name or a :class:`ModelSpec`) when
            :func:`spec_for` cannot recognise the model.
        output_sign: the sign of the returned predictions (``+1``: positive
            disparity, ``-1``: flow = −disparity) if you know it; it is checked
            against the model. Default: measured on the first forward pass.
        update_blocks: the modules that produce the updates (default: every
            submodule named like an update block).
        reader: how their calls are read (:class:`stepreg.hooks.UpdateReader`).
        call: how the model is called, ``call(model, left, right, iters, **kwargs)``
            (default ``model(left, right, iters=iters)``); :func:`dict_call` builds one for
            OpenStereo's ``forward(data: dict) -> dict``.
        sru: also attach SR-Stereo's Stepwise Regression Unit to the model
            (:func:`~stepreg.adapters.attach_sru`; ``True``: the family's m, a
            number: that m); ``self.sru_handle.remove()`` detaches it. Do it
            before building the optimizer, so that it sees the SRU's parameters.
    """

    def __init__(self, model: nn.Module, kind: Union[str, ModelSpec, None] = None, *,
                 output_sign: Optional[int] = None, update_blocks: UpdateBlocks = None,
                 reader: Optional[UpdateReader] = None, sru: Union[bool, float] = False,
                 call: Optional[ModelCall] = None) -> None:
        super().__init__()
        if call is not None and not callable(call):
            raise TypeError(f"call must be a callable (model, left, right, iters, **kwargs) -> output, got {call!r}")
        self._call = plain_call if call is None else call
        inner = unwrap(model)
        if output_sign not in (None, 1, -1):
            raise ValueError(f"output_sign must be +1, -1 or None (measured), got {output_sign!r}")
        self.blocks = find_update_blocks(inner, update_blocks)
        reader = DEFAULT_READER if reader is None else reader
        self.facts, spec, self.family = measure(inner, self.blocks, reader, self._call, kind)
        self.sign = self.facts.estimate_sign if self.facts.estimate_sign is not None else int(spec.sign)
        self.sru_handle = None
        if sru is not False:
            m = None if sru is True else sru
            self.sru_handle = attach_sru(model, m=m, kind=spec, update_blocks=update_blocks, reader=reader,
                                         call=self._call)
        self.model, self.spec, self.kind = model, spec, spec.name
        self.factor = spec.factor(inner)
        self.output_sign = output_sign
        self._measured: Optional[int] = None
        self.last_sign: Optional[int] = None  # the sign the last forward's predictions were taken with
        self._choice: Optional[int] = None  # which list of the output holds the predictions, when several fit
        self._relations = [self.facts.relations.get(name, "add") for name, _ in self.blocks]
        self._recorder = UpdateRecorder([b for _, b in self.blocks], reader=reader)  # the model's own sign
        self._parallel: List[nn.Module] = []  # not registered: it holds no parameters of its own
        if isinstance(model, nn.DataParallel):
            dim = getattr(model, "dim", 0)  # DataParallel without devices sets neither dim nor output_device
            if dim != 0:
                raise ValueError(f"DataParallel with dim={dim}: stepreg gathers the records along the batch (dim 0)")
            self._parallel.append(type(model)(_Recording(inner, self._recorder, self._call), device_ids=model.device_ids,
                                              output_device=getattr(model, "output_device", None), dim=dim))

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 12, **kwargs) -> StepwiseOutput:
        with self._recorder:
            if self._parallel:
                raw, prevs, outs = self._parallel[0](left, right, iters=iters, **kwargs)
            else:
                raw = self._call(self.model, left, right, iters, **kwargs)
                prevs, outs = self._recorder.take()
        prevs, deltas = self.updates(prevs, outs, self._recorder.last_sources)
        init, preds = self._pick(raw, prevs, deltas)
        return self.assemble(init, preds, prevs, deltas)

    def updates(self, prevs: Sequence[torch.Tensor], outs: Sequence[torch.Tensor],
                sources: Sequence[int]) -> "tuple[List[torch.Tensor], List[torch.Tensor]]":
        """``(prevs, deltas)`` in positive disparity from what the update calls read and
        returned (the model's sign, first channel) and which block made each: every
        block's output turned into the additive update by its measured relation
        (:func:`stepreg.adapters.probe.effective_update`: a scale factor, a new estimate,
        or the difference of consecutive estimates), then the measured sign applied."""
        deltas = []
        for k, (prev, out) in enumerate(zip(prevs, outs)):
            relation = self._relations[sources[k]] if k < len(sources) else "add"
            after = prevs[k + 1] if relation == "effective" and k + 1 < len(prevs) else None
            deltas.append(effective_update(relation, prev, out, after))
        if self.sign < 0:
            return [-p for p in prevs], [-d for d in deltas]
        return list(prevs), deltas

    def _pick(self, raw: Any, prevs, deltas):
        """The ``(init, preds)`` of ``raw`` that are the per-update predictions: among the
        lists of predictions the output holds (:meth:`ModelSpec.training_candidates`), the
        one with as many entries as recorded updates; several of them: the one whose values
        follow the recorded estimates best (measured once, then kept by position)."""
        candidates = self.spec.training_candidates(raw)
        if not candidates:
            self.spec.split_training_output(raw)  # raises, describing the output
        fits = [i for i, (_, preds) in enumerate(candidates) if len(preds) == len(prevs)]
        if not fits and prevs:  # one prediction more than updates: a refinement step appended one (DLNR)
            fits = [i for i, (_, preds) in enumerate(candidates) if len(preds) == len(prevs) + 1]
        if not fits:
            lengths = sorted({len(p) for _, p in candidates})
            raise ValueError(self._coverage_message(len(prevs), lengths[0] if len(lengths) == 1 else lengths))
        if len(fits) == 1:
            return candidates[fits[0]]
        if self._choice is None or self._choice not in fits:
            score = {i: abs(relative_sign(candidates[i][1], prevs, deltas, self._factor(candidates[i][1], prevs)))
                     for i in fits}
            self._choice = max(fits, key=lambda i: (score[i] if math.isfinite(score[i]) else -1.0, -i))
        return candidates[self._choice]

    def assemble(self, init: Optional[torch.Tensor], preds: Sequence[torch.Tensor], prevs: Sequence[torch.Tensor],
                 deltas: Sequence[torch.Tensor]) -> StepwiseOutput:
        """The :class:`StepwiseOutput` of one forward pass from the model's own
        outputs (``init``, ``preds``: in its sign) and the updates recorded in it, in
        positive disparity (:meth:`updates`): checks the coverage (as many updates as
        predictions) and measures the sign of the predictions.

        One prediction more than updates is a refinement step that appended one after
        the last update (DLNR's): every prediction keeps its full-resolution terms, and
        the appended one gets the effective update between it and the prediction before
        it, at the update resolution (average over each factor x factor cell, in
        update-resolution pixels), as its low-resolution record."""
        appended = len(preds) == len(prevs) + 1 and len(prevs) > 0 and appended_last(preds, deltas)
        if len(prevs) != len(preds) and not appended:
            raise ValueError(self._coverage_message(len(prevs), len(preds)))
        factor = self._factor(preds, prevs)
        if init is not None and prevs and tuple(init.shape[-2:]) == tuple(prevs[0].shape[-2:]) != tuple(
                preds[0].shape[-2:]):
            # an init at the update resolution (FoundationStereo's): upsampled to the predictions', in their pixels
            init = F.interpolate(init.float(), size=tuple(preds[0].shape[-2:]), mode="bilinear",
                                 align_corners=False) * factor
        sign = self.last_sign = self._sign(preds[:len(prevs)], prevs, deltas, factor)
        flip = (lambda t: -t[:, :1]) if sign < 0 else (lambda t: t[:, :1])  # no copy for positive disparity
        preds = [flip(p) for p in preds]
        prevs, deltas = list(prevs), list(deltas)
        if appended:
            prevs.append((prevs[-1] + deltas[-1]).detach())
            step = F.adaptive_avg_pool2d((preds[-1] - preds[-2]).float(), tuple(prevs[-1].shape[-2:])) / factor
            deltas.append(step.to(deltas[-1].dtype))
        return StepwiseOutput(None if init is None else flip(init), preds, prevs, deltas, factor)

    def _factor(self, preds: Sequence[torch.Tensor], prevs: Sequence[torch.Tensor]) -> int:
        """The resolution factor measured from the shapes, cross-checked with the family's
        (``n_downsample``); the config's value where the shapes cannot tell."""
        if not preds or not prevs:
            return self.factor or 4
        measured = measured_factor(preds[0], prevs[0])
        name = type(unwrap(self.model)).__name__
        if measured is None:
            if self.factor is None:
                raise ValueError(f"cannot tell {name}'s update resolution: its predictions are "
                                 f"{list(preds[0].shape[-2:])} and its updates {list(prevs[0].shape[-2:])}, not a "
                                 f"whole-number ratio, and its config has no n_downsample")
            return self.factor
        if self.factor is not None and measured != self.factor:
            raise ValueError(f"{name}'s predictions are {list(preds[0].shape[-2:])} and its updates "
                             f"{list(prevs[0].shape[-2:])}: a factor of {measured}, but its config's n_downsample "
                             f"says {self.factor}; pass reader= if the recorded tensor is not the update")
        return measured

    def _sign(self, preds, prevs, deltas, factor: int) -> int:
        if self._measured is not None:
            return self._measured
        cos = relative_sign(preds, prevs, deltas, factor)
        name = type(unwrap(self.model)).__name__
        if not math.isfinite(cos):  # non-finite outputs: the loss will say so; measure on a later pass
            return self.output_sign or int(self.spec.output_sign)
        if abs(cos) < SIGN_THRESHOLD:
            if self.output_sign is None:
                raise ValueError(
                    f"cannot tell the sign of {name}'s predictions from its updates (cosine {cos:+.2f}): pass "
                    f"output_sign=+1 (it returns positive disparity) or -1 (flow = -disparity)"
                )
            self._measured = self.output_sign
            return self._measured
        measured = 1 if cos > 0 else -1
        if self.output_sign is not None and measured != self.output_sign:
            raise ValueError(
                f"output_sign={self.output_sign:+d} but {name}'s predictions are {'+' if measured > 0 else '-'}"
                f"disparity (their cosine with its recorded updates is {cos:+.2f}): fix output_sign, or the "
                f"family's update-block sign (spec.sign={self.spec.sign:+g})"
            )
        self._measured = measured
        return measured

    def _coverage_message(self, recorded: int, predicted) -> str:
        inner = unwrap(self.model)
        hooked = [name for name, _ in self.blocks]
        others = [name for name, _ in inner.named_children() if name not in hooked]
        return (f"recorded {recorded} update(s) in {hooked} but {type(inner).__name__} returned {predicted} "
                f"prediction(s): some updates come from modules that are not hooked, or the hooked ones are called "
                f"another way. Pass update_blocks=[...] naming every module that returns a disparity update (its "
                f"other submodules: {others}) and, if their call is not (net, inp, features, disp) -> "
                f"(net, mask, delta), reader=stepreg.hooks.UpdateReader(...)")


def wrap(model: nn.Module, kind: Union[str, ModelSpec, None] = None, **options: Any) -> StepwiseWrapper:
    """Wrap a model so that one call gives everything :func:`stepreg.stepwise_loss` takes::

        out = wrap(model)(left, right, iters=12)
        loss = stepwise_loss(out, gt, valid, config=config)

    ``options``: ``output_sign``, ``update_blocks``, ``reader``, ``sru``, ``call`` (see :class:`StepwiseWrapper`).

    Example:
        >>> import torch
        >>> import stepreg
        >>> from stepreg.adapters import model_spec, wrap
        >>> _ = torch.manual_seed(0)
        >>> model = model_spec("raft_stereo").build("tiny").train()
        >>> left, right = torch.rand(2, 1, 3, 32, 64).unbind(0)
        >>> out = wrap(model)(255 * left, 255 * right, iters=3)
        >>> len(out.preds), tuple(out.preds[-1].shape), tuple(out.deltas[0].shape), out.factor
        (3, (1, 1, 32, 64), (1, 1, 8, 16), 4)
        >>> gt = torch.full((1, 1, 32, 64), 4.0)
        >>> loss = stepreg.stepwise_loss(out, gt, config=stepreg.StepwiseConfig.paper("raft_stereo"))
        >>> loss.backward()
    """
    return StepwiseWrapper(model, kind, **options)

