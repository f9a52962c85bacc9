"""The one record of facts about a model (:class:`ModelFacts`, made by :func:`facts_of`, read by every
consumer), each fact known, measured or given, nothing else believed (docs/plugin.md, "one record of facts")."""
from __future__ import annotations

import math
import weakref
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import nn

from stepreg.estimates import appended_last
from stepreg.reader import DEFAULT_READER, UpdateBlocks, UpdateReader, encoder_width, find_update_blocks

from .probe import Gap, Measurement, match_predictions, plain_call, probe_model, relations_of, relative_sign
from .spec import ModelSpec, candidates, config_factor, measured_factor, model_names, model_spec, spec_for, unwrap

__all__ = ["ModelFacts", "facts_of"]

ModelCall = Callable[..., Any]


def _what(sign: int) -> str:
    return "disparity" if sign > 0 else "flow = -disparity"


class ModelFacts:
    """What stepreg relies on about one model read through one set of update blocks, reader and call.

    Attributes:
        name: the model's class name. blocks: the update blocks' names.
        spec: the family whose conventions and presets apply (None while undecided).
        estimate_sign: the update blocks iterate on ``estimate_sign * disparity`` (+1, -1, None).
        output_sign: the returned predictions are ``output_sign * disparity`` (None until known).
        relations: block -> how its output changes the estimate (:data:`stepreg.estimates.RELATIONS`;
            None for a block no measured call reached).
        widths: block -> channels of the features it reads (None: unknown).
        factors: block -> the resolution factors of its calls (full / update resolution);
            ``finest`` the smallest.
        refined: the predictions are refined estimates, not upsampled ones (given).
        min_size: the smallest ``(H, W)`` the model takes (None: not known).
        runs_at: an ``(H, W)`` the model is known to run at (the probe's size), or None.
        source: field -> ``"known"``, ``"measured"`` or ``"given"`` (absent: not known).
        measurement: the probe's raw :class:`~stepreg.adapters.probe.Measurement` (None: known facts).
    """

    def __init__(self, name: str, blocks: Sequence[str], measurement: Optional[Measurement] = None) -> None:
        self.name, self.blocks, self.measurement = name, tuple(blocks), measurement
        self.spec: Optional[ModelSpec] = None
        self.family_how = ""
        self.estimate_sign: Optional[int] = None
        self.output_sign: Optional[int] = None
        self.relations: Dict[str, Optional[str]] = {}
        self.widths: Dict[str, Optional[int]] = {}
        self.factors: Dict[str, Tuple[int, ...]] = {}
        self.refined = False
        self.appended: Optional[bool] = None  # a refinement appends a prediction after the last update
        self.min_size: Optional[Tuple[int, int]] = None
        self.runs_at: Optional[Tuple[int, int]] = None
        self.reader: UpdateReader = DEFAULT_READER
        self.call: ModelCall = plain_call
        self.source: Dict[str, str] = {}
        self._checked: set = set()

    @property
    def finest(self) -> Optional[int]:
        return min((f for fs in self.factors.values() for f in fs), default=None)

    @property
    def cascade(self) -> bool:
        """Whether the update blocks run at several resolutions."""
        return len({f for fs in self.factors.values() for f in fs}) > 1

    def describe(self) -> str:
        """One line per fact with its source, for messages and for users."""
        values = {"family": self.spec.name if self.spec else None,
                  **{f: getattr(self, f) for f in ("estimate_sign", "output_sign", "relations", "widths", "factors")}}
        return "; ".join(f"{f}: {v} ({self.source.get(f, 'not known')})" for f, v in values.items())

    def measured_sign(self) -> str:
        """What the probe found about the estimate's sign, in words."""
        m = self.measurement
        if m is None:
            return "nothing was measured"
        if m.error is not None:
            return f"the probe forward pass failed ({m.error})"
        if m.estimate_sign is None:
            return (f"the features its update blocks read moved with neither direction of the estimate "
                    f"(distance ratio {m.sign_ratio:.2f})")
        return f"its update blocks iterate on {_what(m.estimate_sign)} (feature distance ratio {m.sign_ratio:.3g})"

    def require_sign(self) -> int:
        """The estimate's sign, or ``ValueError`` naming what was measured and ``estimate_sign=``."""
        if self.estimate_sign is None:
            failed = self.measurement is not None and self.measurement.error is not None
            raise ValueError(f"cannot tell whether {self.name}'s update blocks iterate on disparity or on flow = "
                             f"-disparity: {self.measured_sign()}. A family name is no evidence of a sign: pass "
                             f"estimate_sign=+1 (disparity) or -1 (flow = -disparity)"
                             + (". If the model is not called as model(left, right, iters=...), pass call= "
                                "(stepreg.adapters.dict_call() for forward(data: dict) -> dict)" if failed else ""))
        return self.estimate_sign

    def require_spec(self) -> ModelSpec:
        if self.spec is None:
            self.require_sign()
            raise ValueError(f"no registered family iterates on {_what(self.estimate_sign)} as {self.name}'s update "
                             f"blocks do: register a ModelSpec, or pass kind= for the presets")
        return self.spec

    def require_records(self) -> None:
        """``ValueError`` when the probe found that the records are not the model's estimate: a
        prediction that is no upsampling of the estimate after its update, or a last update whose
        change of the estimate cannot be measured."""
        m = self.measurement
        if m is None:
            return
        if m.coverage is not None:
            raise ValueError(f"the hooked update block(s) {list(self.blocks)} made {m.coverage[0]} update(s) on the "
                             f"probe's pass, but {self.name} returned lists of {list(m.coverage[1])} predictions: some "
                             f"updates come from modules that are not hooked. Pass update_blocks=[...] naming every "
                             f"module that returns a disparity update (and reader=UpdateReader(...) if its call "
                             f"differs)")
        if m.last_effective is not None:
            raise ValueError(f"the last update of {self.name}'s block {m.last_effective!r} changes the estimate by "
                             f"none of estimate + output, estimate x output, output, and no later call reads its "
                             f"result, so the update it made cannot be measured: its output is not the estimate's "
                             f"update (a cost or a set of candidates?). Pass reader=UpdateReader(...) reading the "
                             f"estimate and its update, or update_blocks=[...] naming the blocks that update it")
        if m.gap is not None and not self.refined:
            self._gap_error(*m.gap, "on the probe's pass")

    def _gap_error(self, k: int, block: str, gap: Gap, where: str) -> None:
        raise ValueError(
            f"{self.name}'s prediction {k} is not an upsampling of the estimate after the update recorded in "
            f"{block!r} ({100 * gap.share:.1f} % of its pixels off by up to {gap.px:.2f} update-resolution pixels, "
            f"{where}): the recorded tensors are not the estimate the model predicts from. Pass "
            f"reader=UpdateReader(disp_arg=..., delta_index=...) naming the estimate and its update, or, if the "
            f"model refines every prediction after its update, refined=True")

    def _set(self, field: str, value: Any, how: str, evidence: str = "") -> None:
        old, was = getattr(self, field), self.source.get(field)
        if old is not None and old != value and was is not None:
            verb = {"given": "was given as", "measured": "was measured as", "known": "is known to be"}[was]
            raise ValueError(f"{field}={value!r} ({how}{evidence}) contradicts {self.name}'s {field}, which {verb} "
                             f"{old!r}" + (f" ({self.measured_sign()})" if field == "estimate_sign" else "")
                             + f": leave {field}= out, or fix it")
        if old is None or was is None:
            setattr(self, field, value)
            self.source[field] = how

    def give(self, *, estimate_sign: Optional[int] = None, output_sign: Optional[int] = None,
             feature_channels: Union[int, Dict[str, int], None] = None, refined: Optional[bool] = None) -> None:
        """Take the arguments given for facts: each is checked against what is measured or known."""
        for field, value in (("estimate_sign", estimate_sign), ("output_sign", output_sign)):
            if value is not None:
                if value not in (1, -1) or isinstance(value, bool):
                    raise ValueError(f"{field} must be +1, -1 or None (measured), got {value!r}")
                self._set(field, int(value), "given")
        if feature_channels is not None:
            if isinstance(feature_channels, bool) or not isinstance(feature_channels, (int, dict)):
                raise TypeError(f"feature_channels must be an int or a dict of block name -> int, got "
                                f"{feature_channels!r}")
            for block in self.blocks:
                value = feature_channels.get(block) if isinstance(feature_channels, dict) else feature_channels
                if value is None:
                    continue
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ValueError(f"feature_channels for {block!r} must be a positive int, got {value!r}")
                old = self.widths.get(block)
                if old is not None and old != value and self.source.get("widths") in ("measured", "known"):
                    raise ValueError(f"feature_channels={value} for {block!r} contradicts the width measured on "
                                     f"{self.name} ({old}): leave feature_channels= out, or fix it")
                self.widths[block] = value
                self.source.setdefault("widths", "given")
        if refined:
            self.refined = True
            self.source["refined"] = "given"

    def choose_family(self, kind: Union[str, ModelSpec, None], model: nn.Module) -> None:
        """The family: ``kind`` (its presets only), else the registered family that iterates with the
        estimate's sign (the structure chooses among several); known for this package's classes."""
        if kind is not None:
            spec = model_spec(kind, argument="kind")
            if self.spec is not None and self.spec.name == spec.name:
                return
            if self.spec is not None and self.source.get("family") != "measured":
                raise ValueError(f"kind={spec.name!r} contradicts {self.name}'s family, which is "
                                 f"{self.source['family']} as {self.spec.name!r}")
            if int(spec.sign) != self.require_sign():  # a family's name says nothing of the sign
                fits = [s.name for s in _families(self.estimate_sign)]
                raise ValueError(f"kind={spec.name!r} iterates on {_what(int(spec.sign))}, but {self.name}'s update "
                                 f"blocks iterate on {_what(self.estimate_sign)} "
                                 f"({self.source.get('estimate_sign')}: {self.measured_sign()}): pass kind= one of "
                                 f"{fits}, or leave kind= out")
            self.spec, self.family_how, self.source["family"] = spec, f"{spec.name} (given: its presets)", "given"
            return
        if self.spec is not None or self.estimate_sign is None:
            return
        try:
            hint: Optional[ModelSpec] = spec_for(model)
        except ValueError:
            hint = None
        if hint is not None and int(hint.sign) == self.estimate_sign:
            spec, how = hint, f"{hint.name} (its structure, and its measured sign)"
        else:
            fits = _families(self.estimate_sign)
            if not fits:
                return
            spec = fits[0]
            was = f"its structure suggested {hint.name}, but " if hint is not None else ""
            how = (f"{spec.name} ({was}its update blocks iterate on {_what(self.estimate_sign)}, as {spec.title}'s "
                   f"do; pass kind= to choose another family's presets)")
        self.spec, self.family_how, self.source["family"] = spec, how, "measured"

    def learn_relations(self, names: Sequence[str], prevs: Sequence[torch.Tensor], outs: Sequence[torch.Tensor],
                        output: Any) -> None:
        """Measure the blocks' relations on a forward pass when the probe could not."""
        if self.source.get("relations") is not None or not prevs:
            return
        relations, _, _ = relations_of(self.blocks, names, [p[:, :1].float() for p in prevs],
                                       [o[:, :1].detach().float() for o in outs], [p for _, p in candidates(output)])
        self.relations, self.source["relations"] = relations, "measured"

    def note_output_sign(self, preds: Sequence[torch.Tensor], ests: Sequence[torch.Tensor], *, where: str) -> int:
        """The predictions' sign measured on a forward pass against the estimates after each update
        (:func:`~stepreg.adapters.probe.relative_sign`); ``ValueError`` when it contradicts the record,
        or when nothing tells it."""
        sign, cos, _ = relative_sign(preds, ests)
        if sign is not None:
            self._set("output_sign", sign, "measured", f": {where}, cosine {cos:+.2f} with its recorded estimates")
        return self.require_output_sign(f"from its updates: cosine {cos:+.2f}, {where}")

    def appends_last(self, preds: Sequence[torch.Tensor], deltas: Sequence[torch.Tensor]) -> bool:
        """Whether the one prediction more than updates comes last
        (:func:`~stepreg.estimates.appended_last`), measured once and kept."""
        if self.appended is None:
            self.appended, self.source["appended"] = bool(appended_last(preds, deltas)), "measured"
        return self.appended

    def require_widths(self, blocks: Sequence[str]) -> Dict[str, int]:
        """The width of the features each of ``blocks`` reads; ``ValueError`` naming
        ``feature_channels=`` where one is not known."""
        missing = [b for b in blocks if self.widths.get(b) is None]
        if missing:
            failed = self.measurement.error if self.measurement else None
            why = f" (the probe failed: {failed})" if failed else ""
            raise ValueError(f"cannot tell the width of the features {missing} of {self.name} read{why}: pass "
                             f"feature_channels= (an int, or a dict of block name -> int), or "
                             f"reader=UpdateReader(features_arg=...) naming where their call passes them")
        return {b: self.widths[b] for b in blocks}

    def require_output_sign(self, why: str = "nothing measured it yet") -> int:
        if self.output_sign is None:
            raise ValueError(f"cannot tell the sign of {self.name}'s predictions ({why}): pass output_sign=+1 (it "
                             f"returns positive disparity) or -1 (flow = -disparity)")
        return self.output_sign

    def pass_factors(self, pred: torch.Tensor, prevs: Sequence[torch.Tensor]) -> List[int]:
        """The resolution factor of every record of a forward pass, from the shapes; ``ValueError``
        when one is not a whole-number ratio, or they are not the record's."""
        out = []
        for k, prev in enumerate(prevs):
            f = measured_factor(pred, prev)
            if f is None:
                raise ValueError(f"cannot tell {self.name}'s update resolution: its predictions are "
                                 f"{list(pred.shape[-2:])} and update {k} is {list(prev.shape[-2:])}, not a "
                                 f"whole-number ratio: pass reader= if the recorded tensor is not the estimate")
            out.append(f)
        if self.factors and self.finest is not None and len(set(out)) > 1 and not self.cascade:
            raise ValueError(f"{self.name}'s updates ran at several resolutions {sorted(set(out))} on this pass, but "
                             f"at one ({self.finest}) when it was measured: pass call= so that the measurement calls "
                             f"the model as training does")
        return out

    def check_pass(self, preds: Sequence[torch.Tensor], prevs: Sequence[torch.Tensor],
                   deltas: Sequence[torch.Tensor]) -> None:
        """On the first pass of every input shape: ``ValueError`` naming the first prediction
        (positive disparity) that is no upsampling of the estimate after an update."""
        if self.refined or not preds or not prevs:
            return
        key = (tuple(preds[0].shape), tuple(prevs[0].shape))
        if key in self._checked:
            return
        ests = [(p + d.detach()) for p, d in zip(prevs, deltas)]
        miss = match_predictions(preds, ests, 1.0)
        if miss is not None:
            self._gap_error(miss[0], "its update blocks", miss[1], "on this forward pass")
        self._checked.add(key)


def _families(sign: int) -> List[ModelSpec]:
    """The registered families whose update blocks iterate with ``sign``, in registration order."""
    return [s for s in map(model_spec, model_names()) if int(s.sign) == sign]


def _known(inner: nn.Module, blocks: Sequence[Tuple[str, nn.Module]]) -> Optional[ModelFacts]:
    """The facts of this package's own implementation of a family, by construction."""
    spec = next((model_spec(n) for n in model_names() if type(inner) in model_spec(n).own_classes), None)
    if spec is None:
        return None
    facts = ModelFacts(type(inner).__name__, [n for n, _ in blocks])
    facts.spec, facts.family_how = spec, f"{spec.name} (this package's implementation)"
    facts.estimate_sign, facts.output_sign = int(spec.sign), int(spec.output_sign)
    facts.relations = {n: "add" for n, _ in blocks}
    facts.widths = {n: encoder_width(b) for n, b in blocks}
    factor = config_factor(inner)
    facts.factors = {n: (factor,) for n, _ in blocks} if factor is not None else {}
    facts.min_size = facts.runs_at = spec.min_size(inner)
    facts.source.update(dict.fromkeys(("family", "estimate_sign", "output_sign", "relations", "widths", "factors",
                                       "min_size"), "known"))
    return facts


def _measured(inner: nn.Module, blocks, reader: UpdateReader, call: ModelCall) -> ModelFacts:
    try:
        hint: Optional[ModelSpec] = spec_for(inner)
    except ValueError:
        hint = None
    mult = max(hint.multiple(inner) if hint is not None else 32, 32)
    m = probe_model(inner, blocks, reader, call, (2 * mult, 16 * mult))
    facts = ModelFacts(type(inner).__name__, [n for n, _ in blocks], m)
    if m.error is not None:
        return facts
    facts.runs_at = (2 * mult, 16 * mult)  # the probe ran at it
    facts.relations, facts.widths, facts.factors = dict(m.relations), dict(m.widths), dict(m.factors)
    facts.source.update(relations="measured", widths="measured", factors="measured")
    if m.estimate_sign is not None:
        facts.estimate_sign, facts.source["estimate_sign"] = m.estimate_sign, "measured"
        if math.isfinite(m.relative):
            facts.output_sign = int(m.relative) * m.estimate_sign
            facts.source["output_sign"] = "measured"
    configured = config_factor(inner)
    if configured is not None and facts.finest is not None and configured != facts.finest:
        raise ValueError(f"{facts.name}'s config says its updates run at 1/{configured} (n_downsample), but its "
                         f"update blocks read estimates at 1/{facts.finest} of the image: fix the config, or pass "
                         f"update_blocks=[...] / reader=UpdateReader(disp_arg=...) if the tensor read is not the "
                         f"estimate")
    return facts


_FACTS: "weakref.WeakKeyDictionary[nn.Module, Dict[Any, ModelFacts]]" = weakref.WeakKeyDictionary()


def facts_of(model: nn.Module, *, kind: Union[str, ModelSpec, None] = None, call: Optional[ModelCall] = None,
             reader: Optional[UpdateReader] = None, update_blocks: UpdateBlocks = None,
             estimate_sign: Optional[int] = None, output_sign: Optional[int] = None,
             feature_channels: Union[int, Dict[str, int], None] = None, refined: Optional[bool] = None) -> ModelFacts:
    """The one :class:`ModelFacts` record of ``model`` (bare or wrapped) read through
    ``update_blocks`` / ``reader`` / ``call``: known for this package's own classes, otherwise
    measured once and cached with the model. The other arguments give facts (each checked
    against the record) and ``kind`` the family's presets.

    Raises ``ValueError`` for a given fact, a ``kind=`` or a config's resolution factor that
    contradicts the record, and a ``kind=`` without a measured or given sign."""
    if call is not None and not callable(call):
        raise TypeError(f"call must be a callable (model, left, right, iters, **kwargs) -> output, got {call!r}")
    if reader is not None and not isinstance(reader, UpdateReader):
        raise TypeError(f"reader must be a stepreg.reader.UpdateReader, got {type(reader).__name__}")
    inner = unwrap(model)
    blocks = find_update_blocks(inner, update_blocks)
    reader = DEFAULT_READER if reader is None else reader
    call = plain_call if call is None else call
    key = (tuple(n for n, _ in blocks), reader, call)
    per_model = _FACTS.setdefault(inner, {})
    facts = per_model.get(key)
    if facts is None:
        facts = _known(inner, blocks) or _measured(inner, blocks, reader, call)
        facts.reader, facts.call = reader, call  # how this record reads the model: every consumer calls it so
        per_model[key] = facts
    facts.give(estimate_sign=estimate_sign, output_sign=output_sign, feature_channels=feature_channels,
               refined=refined)
    facts.choose_family(kind, inner)
    return facts
