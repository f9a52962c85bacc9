"""One forward pass, every quantity stepwise_loss needs, for any model (bare or wrapped), through
the model's one record of facts (:func:`stepreg.adapters.facts.facts_of`); what it checks is in
docs/plugin.md."""
from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn

from stepreg.estimates import additive_update
from stepreg import StepwiseOutput
from stepreg.hooks import Pass, PassGatherer, UpdateRecorder
from stepreg.reader import UpdateBlocks, UpdateReader

from .facts import ModelCall, ModelFacts, facts_of
from .probe import plain_call, pooled_cosine
from .spec import ModelSpec, candidates, describe, unwrap
from .sru import attach_sru

__all__ = ["StepwiseOutput", "StepwiseWrapper", "wrap", "dict_call", "plain_call"]


def dict_call(left_key: str = "left", right_key: str = "right", iters_key: Optional[str] = None,
              **fixed: Any) -> ModelCall:
    """A ``call=`` for models with OpenStereo's convention, ``forward(data: dict) -> dict``: the
    images under ``left_key`` / ``right_key``, with ``fixed`` entries, and the update count under
    ``iters_key`` when the model reads it from the dict."""
    def call(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters: int, **kwargs: Any) -> Any:
        data = {left_key: left, right_key: right, **fixed, **kwargs}
        if iters_key is not None:
            data[iters_key] = iters
        return model(data)
    return call


class StepwiseWrapper(nn.Module):
    """``forward(left, right, iters=12)`` → :class:`StepwiseOutput`.

    Wraps a model (possibly wrapped) in its training call; images [B,3,H,W] in 0–255. The model
    is a registered submodule (``.model``: ``state_dict`` keys ``model.*``); ``facts`` its record
    (:class:`~stepreg.adapters.facts.ModelFacts`). :func:`attach_sru`, :func:`stepwise_criterion`
    and ``engine.predict`` take the same arguments.

    Args:
        kind: the family whose presets (m, max_disp) apply, when the measured one should not.
        call: how the model is called, ``call(model, left, right, iters, **kwargs)`` (default
            ``model(left, right, iters=iters)``; :func:`dict_call` for ``forward(data: dict)``).
        update_blocks: the modules that produce the updates (default: every submodule named like one).
        estimate_sign, output_sign: the sign of the estimate the blocks iterate on and of the
            predictions returned (+1 disparity, -1 flow = -disparity); checked against the record.
        feature_channels: the width of the features the blocks read (an int, or block -> int).
        refined: the model refines each prediction after its update (not checked against the
            upsampled estimates).
        sru: also attach the SRU (:func:`attach_sru`; ``True``: the family's m, a number: that m;
            ``self.sru_handle.remove()`` detaches it), before building the optimizer.
    """

    def __init__(self, model: nn.Module, kind: Union[str, ModelSpec, None] = None, *,
                 call: Optional[ModelCall] = None, reader: Optional[UpdateReader] = None,
                 update_blocks: UpdateBlocks = None, estimate_sign: Optional[int] = None,
                 output_sign: Optional[int] = None, feature_channels: Union[int, Dict[str, int], None] = None,
                 refined: Optional[bool] = None, sru: Union[bool, float] = False) -> None:
        super().__init__()
        options = dict(kind=kind, call=call, reader=reader, update_blocks=update_blocks, estimate_sign=estimate_sign,
                       output_sign=output_sign, feature_channels=feature_channels, refined=refined)
        self.facts: ModelFacts = facts_of(model, **options)
        self.facts.require_records()
        self.facts.require_spec()  # and the sign: a family is chosen only with one
        inner = unwrap(model)
        if isinstance(model, nn.DataParallel) and getattr(model, "dim", 0) != 0:
            raise ValueError(f"DataParallel with dim={model.dim}: stepreg gathers the records along the batch (dim 0)")
        self.sru_handle = None
        if sru is not False:
            self.sru_handle = attach_sru(model, m=None if sru is True else sru, **options)
        self.model = model
        self.blocks = [(n, dict(inner.named_modules())[n]) for n in self.facts.blocks]
        self._gatherer = PassGatherer(inner, UpdateRecorder([b for _, b in self.blocks], reader=self.facts.reader))
        self._choice: Optional[int] = None  # which list of the output holds the predictions, when several fit

    @property
    def spec(self) -> ModelSpec:
        return self.facts.require_spec()

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 12, **kwargs) -> StepwiseOutput:
        self._check_size(left)
        with self._gatherer:
            raw = self.facts.call(self.model, left, right, iters, **kwargs)
        prevs, deltas = self.updates(self._gatherer.take(getattr(self.model, "device_ids", None) or ()), raw)
        init, preds = self._pick(raw, prevs, deltas)
        return self.assemble(init, preds, prevs, deltas)

    def _check_size(self, left: Any) -> None:
        """An empty batch, or (where the smallest size is known) a pair the model cannot take, is a
        ``ValueError`` naming the size, the smallest and the multiple: training does not pad."""
        if not isinstance(left, torch.Tensor) or left.dim() != 4:
            return  # the model's own checks speak
        if left.shape[0] == 0:
            raise ValueError(f"left is an empty batch (shape {tuple(left.shape)}): pass at least one pair")
        if self.facts.source.get("min_size") != "known":
            return
        (min_h, min_w), multiple, (h, w) = self.facts.min_size, self.spec.multiple(unwrap(self.model)), left.shape[-2:]
        if h < min_h or w < min_w or h % multiple or w % multiple:
            raise ValueError(f"left is {h}x{w}: {self.facts.name} takes {min_h}x{min_w} at least, sides multiples of "
                             f"{multiple}: crop or pad the training pairs to such a size")

    def updates(self, records: Pass, output: Any = None) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
        """``(prevs, deltas)`` in positive disparity from one pass's records: every block's output
        turned into the additive update by its relation (:func:`stepreg.estimates.additive_update`).
        ``output``: the model's output, to measure the relations on where the probe could not."""
        names = [self.blocks[i][0] for i in records.sources]
        self.facts.learn_relations(names, records.prevs, records.outs, output)
        deltas = []
        for k, (prev, out) in enumerate(zip(records.prevs, records.outs)):
            relation = self.facts.relations.get(names[k])
            if relation is None:
                raise ValueError(f"update block {names[k]!r} of {self.facts.name} ran, but no call of it was "
                                 f"measured (the probe's forward did not reach it): pass call= so that the "
                                 f"measurement calls the model as training does, or update_blocks=[...]")
            after = records.prevs[k + 1] if relation == "effective" and k + 1 < len(names) else None
            if relation == "effective" and after is None:
                raise ValueError(f"the last update of {self.facts.name}'s block {names[k]!r} cannot be measured: "
                                 f"its output changes the estimate by none of the known relations and no later call "
                                 f"reads its result. Pass reader=UpdateReader(...) reading the estimate's update")
            deltas.append(additive_update(relation, prev, out, after))
        if self.facts.require_sign() < 0:
            return [-p for p in records.prevs], [-d for d in deltas]
        return list(records.prevs), deltas

    def _pick(self, raw: Any, prevs, deltas):
        """The ``(init, preds)`` of ``raw`` with as many predictions as recorded updates (or one
        more); of several, the one that follows the recorded estimates best (measured once)."""
        found = candidates(raw)
        if not found:
            raise ValueError(f"cannot find the list of per-update predictions in the output of {self.facts.name} "
                             f"({describe(raw)}); a training-mode forward is expected")
        fits = [i for i, (_, preds) in enumerate(found) if len(preds) == len(prevs)]
        if not fits and prevs:  # one prediction more than updates: a refinement step appended one (DLNR)
            fits = [i for i, (_, preds) in enumerate(found) if len(preds) == len(prevs) + 1]
        if not fits:
            lengths = sorted({len(p) for _, p in found})
            raise ValueError(self._coverage_message(len(prevs), lengths[0] if len(lengths) == 1 else lengths))
        if len(fits) == 1:
            return found[fits[0]]
        if self._choice is None or self._choice not in fits:
            ests = [p + d.detach() for p, d in zip(prevs, deltas)]
            score = {i: abs(pooled_cosine(found[i][1], ests)) for i in fits}
            self._choice = max(fits, key=lambda i: (score[i] if math.isfinite(score[i]) else -1.0, -i))
        return found[self._choice]

    def assemble(self, init: Optional[torch.Tensor], preds: Sequence[torch.Tensor], prevs: Sequence[torch.Tensor],
                 deltas: Sequence[torch.Tensor]) -> StepwiseOutput:
        """The :class:`StepwiseOutput` of one forward pass from the model's outputs (``init``,
        ``preds``: in its sign) and its records (:meth:`updates`), after checking the coverage, the
        predictions' sign and (first pass of every input shape) that they upsample the estimates."""
        appended = len(preds) == len(prevs) + 1 and len(prevs) > 0 and self.facts.appends_last(preds, deltas)
        if len(prevs) != len(preds) and not appended:
            raise ValueError(self._coverage_message(len(prevs), len(preds)))
        factors = self.facts.pass_factors(preds[0], prevs)
        finest = min(factors)
        if init is not None and tuple(init.shape[-2:]) != tuple(preds[0].shape[-2:]):
            # an init at the update resolution (FoundationStereo's): upsampled to the predictions', in their pixels
            scale = preds[0].shape[-1] / init.shape[-1]
            init = F.interpolate(init.float(), size=tuple(preds[0].shape[-2:]), mode="bilinear",
                                 align_corners=False) * scale
        sign = self.facts.output_sign
        if sign is None:  # measured on this pass, once
            sign = self.facts.note_output_sign(preds[:len(prevs)], [p + d.detach() for p, d in zip(prevs, deltas)],
                                               where="on the first forward pass")
        flip = (lambda t: -t[:, :1]) if sign < 0 else (lambda t: t[:, :1])  # no copy for positive disparity
        preds = [flip(p) for p in preds]
        self.facts.check_pass(preds, prevs, deltas)
        prevs, deltas = list(prevs), list(deltas)
        size = next(tuple(p.shape[-2:]) for p, f in zip(prevs, factors) if f == finest)
        for k, f in enumerate(factors):
            if f != finest:  # a coarser stage's records: resized (bilinear) to the finest resolution, in its pixels
                up = lambda t: F.interpolate(t, size=size, mode="bilinear", align_corners=False) * (f / finest)  # noqa: E731
                prevs[k], deltas[k] = up(prevs[k]), up(deltas[k])
        if appended:  # a refinement's prediction: the pooled change from the one before it is its record
            prevs.append((prevs[-1] + deltas[-1]).detach())
            step = F.adaptive_avg_pool2d((preds[-1] - preds[-2]).float(), tuple(prevs[-1].shape[-2:])) / finest
            deltas.append(step.to(deltas[-1].dtype))
        return StepwiseOutput(None if init is None else flip(init), preds, prevs, deltas, finest)

    def _coverage_message(self, recorded: int, predicted) -> str:
        inner = unwrap(self.model)
        hooked = [name for name, _ in self.blocks]
        others = [name for name, _ in inner.named_children() if name not in hooked]
        return (f"recorded {recorded} update(s) in {hooked} but {type(inner).__name__} returned {predicted} "
                f"prediction(s): some updates come from modules that are not hooked, or the hooked ones are called "
                f"another way. Pass update_blocks=[...] naming every module that returns a disparity update (its "
                f"other submodules: {others}) and, if their call is not (net, inp, features, disp) -> "
                f"(net, mask, delta), reader=stepreg.reader.UpdateReader(...)")


def wrap(model: nn.Module, kind: Union[str, ModelSpec, None] = None, **options: Any) -> StepwiseWrapper:
    """Wrap a model so that one call gives everything :func:`stepreg.stepwise_loss` takes;
    ``options``: the keyword arguments of :class:`StepwiseWrapper`.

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
