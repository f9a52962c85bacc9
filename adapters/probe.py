"""Facts about a model's iteration, measured on the model itself with a few forward
passes on a synthetic pair (no gradients; the model's buffers and the RNG are put back).

What the adapters need to know about a model nobody here wrote, and how it is measured
(:func:`probe_model`):

* **how each update block changes the estimate** (:attr:`ModelFacts.relations`): on a
  plain pass, every update call's result is matched against the estimate a later call
  reads: ``"add"`` (next = estimate + output: RAFT-Stereo, IGEV-Stereo), ``"mul"`` (next =
  estimate × output: DEFOM-Stereo's scale update), ``"replace"`` (next = output), or
  ``"effective"`` when none fits (the update is then the difference of consecutive
  estimates). Calls that continue different estimates (MonSter's stereo and monocular
  branches) are told apart by these matches, not by their order.
* **the width of the features each block reads** (:attr:`ModelFacts.widths`), from the
  features tensor the reader takes on that pass, for one SRU per width.
* **the sign of the estimate** (:attr:`ModelFacts.estimate_sign`): +1 when the update
  blocks iterate on disparity, -1 on flow = -disparity. A random-weight model already
  looks its right image up at ``x - disparity``, so shifting the right image by ``k``
  update-resolution pixels is the same, for the features a block reads, as moving the
  estimate by ``k`` pixels in one direction only. Three passes set every estimate through
  the blocks' outputs: ``a + k`` on the pair, ``a`` on the pair with its right image
  shifted by ``+k`` and by ``-k`` (crops of one wider texture, shifts a multiple of 8
  update pixels, so pyramids and volumes shift by whole cells). The features match under
  one of the two shifts only; which one is the sign. Lookups that do not move with the
  estimate this way (DEFOM's scaled lookups) match under neither, and such calls decide
  nothing; when no call decides, the sign is None ("cannot tell").
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import weakref
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn

from stepreg.estimates import same_estimate
from stepreg.hooks import UpdateReader, encoder_width

from .spec import ModelSpec, model_names, model_spec, spec_for

__all__ = ["ModelFacts", "probe_model", "facts_for", "choose_spec", "measure", "plain_call", "RELATIONS", "effective_update"]

RELATIONS = ("add", "mul", "replace", "effective")
SHIFT = 8  # update-resolution pixels: the right image's shift and the probes' estimate offset
DECISIVE = 0.25  # feature distance ratio below it (or above its inverse): the sign is told


@dataclasses.dataclass(frozen=True)
class ModelFacts:
    """What :func:`probe_model` measured.

    Attributes:
        updates: update calls in one forward pass of the probe.
        relations: block name -> ``"add"`` / ``"mul"`` / ``"replace"`` / ``"effective"``.
        widths: block name -> channels of the features its calls pass (None: no features).
        estimate_sign: +1 (disparity), -1 (flow = -disparity) or None (cannot tell).
        sign_ratio: distance of the features under the ``+k`` shift over the one under
            ``-k`` (small: +1; large: -1; near 1: cannot tell); NaN when nothing compared.
        error: why the probe could not run (None when it ran).
    """

    updates: int = 0
    relations: Dict[str, str] = dataclasses.field(default_factory=dict)
    widths: Dict[str, Optional[int]] = dataclasses.field(default_factory=dict)
    estimate_sign: Optional[int] = None
    sign_ratio: float = float("nan")
    error: Optional[str] = None

    def describe_sign(self) -> str:
        if self.error is not None:
            return f"the probe forward pass failed ({self.error})"
        if self.estimate_sign is None:
            return (f"the features its update blocks read moved with neither direction of the estimate "
                    f"(distance ratio {self.sign_ratio:.2f})")
        what = "disparity" if self.estimate_sign > 0 else "flow = -disparity"
        return f"its update blocks iterate on {what} (feature distance ratio {self.sign_ratio:.3g})"


def effective_update(relation: str, prev: torch.Tensor, out: torch.Tensor,
                     next_prev: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The additive update a call made, from the estimate it read (``prev``, detached) and
    what it returned (``out``, with its graph): ``out`` ("add"), ``prev * (out - 1)``
    ("mul"), ``out - prev`` ("replace"); "effective": the value ``next_prev - prev`` with
    the gradient of ``out`` (straight through), ``out`` when there is no next estimate."""
    if relation == "add":
        return out
    if relation == "mul":
        return prev * (out - 1)
    if relation == "replace":
        return out - prev
    if next_prev is None:
        return out
    return out + (next_prev - prev - out).detach()


def chain_successors(prevs: Sequence[torch.Tensor], outs: Sequence[torch.Tensor]) -> Tuple[List[Optional[int]],
                                                                                            List[Optional[str]]]:
    """For every call ``j``: the later call that reads its result and the relation that
    makes it (None, None where no later call does). One host sync per comparison."""
    n = len(prevs)
    succ: List[Optional[int]] = [None] * n
    rel: List[Optional[str]] = [None] * n
    taken = set()
    for j in range(n):
        candidates = {"add": prevs[j] + outs[j], "mul": prevs[j] * outs[j], "replace": outs[j]}
        for i in range(j + 1, n):
            if i in taken:
                continue
            hit = next((r for r, value in candidates.items() if same_estimate(prevs[i], value)), None)
            if hit is not None:
                succ[j], rel[j] = i, hit
                taken.add(i)
                break
    return succ, rel


@contextlib.contextmanager
def _isolated(model: nn.Module):
    """No gradients; the model's buffers (BatchNorm statistics) and the RNG put back after."""
    buffers = [(b, b.detach().clone()) for b in model.buffers()]
    rng = torch.random.get_rng_state()
    try:
        with torch.no_grad():
            yield
    finally:
        with torch.no_grad():
            for b, saved in buffers:
                b.copy_(saved)
        torch.random.set_rng_state(rng)


class _Pass:
    """Hooks for one probe pass: record every update call; optionally force every call's
    result (its next estimate, first channel) to ``target``."""

    def __init__(self, blocks: Sequence[Tuple[str, nn.Module]], reader: UpdateReader,
                 relations: Optional[Dict[str, str]] = None, target: Optional[float] = None) -> None:
        self.calls: List[Tuple[str, torch.Tensor, torch.Tensor, Optional[torch.Tensor]]] = []
        self.blocks, self.reader, self.relations, self.target = blocks, reader, relations, target
        self.handles: list = []

    def hook(self, name: str):
        def fn(_module, args, kwargs, output):
            call = self.reader.read(args, kwargs, output)
            if call is None:
                return None
            feats = call.features if isinstance(call.features, torch.Tensor) else None
            self.calls.append((name, call.disp[:, :1].float().clone(), call.delta[:, :1].float().clone(),
                               None if feats is None else feats.float().clone()))
            if self.target is None or self.relations is None:
                return None
            relation = self.relations.get(name, "add")
            prev = call.disp[:, :1]
            if relation == "add":
                value = self.target - prev
            elif relation == "mul":  # where the estimate is 0 no factor reaches the target: left at 1
                safe = prev.abs() > 1e-6
                value = torch.where(safe, self.target / torch.where(safe, prev, torch.ones_like(prev)), 1.0)
            elif relation == "replace":
                value = torch.full_like(prev, self.target)
            else:
                return None
            delta = call.delta.clone()
            delta[:, :1] = value.to(delta.dtype)
            return self.reader.with_delta(output, delta)
        return fn

    def __enter__(self) -> "_Pass":
        self.handles = [b.register_forward_hook(self.hook(n), with_kwargs=True) for n, b in self.blocks]
        return self

    def __exit__(self, *exc) -> None:
        for h in self.handles:
            h.remove()


def _texture(h: int, w: int, device, dtype, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, 3, h, w, generator=g)
    smooth = F.avg_pool2d(F.pad(noise, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    return (255 * (0.5 * noise + 0.5 * smooth)).to(device=device, dtype=dtype)


def probe_model(model: nn.Module, blocks: Sequence[Tuple[str, nn.Module]], reader: UpdateReader,
                call: Callable[..., Any], *, size: Tuple[int, int] = (64, 512), iters: Optional[int] = None,
                sign: bool = True) -> ModelFacts:
    """Measure :class:`ModelFacts` on ``model`` (the bare module) with its update ``blocks``
    read by ``reader`` and called as ``call(model, left, right, iters)``; ``size`` the probe
    pair's (H, W) (the model's multiple), ``iters`` passed on (None: the model's default).
    ``sign=False`` skips the three sign passes. A probe pass that raises gives facts with
    ``error`` set."""
    param = next(model.parameters(), None)
    device = param.device if param is not None else torch.device("cpu")
    dtype = param.dtype if param is not None and param.is_floating_point() else torch.float32
    h, w = size
    try:
        with _isolated(model):
            pair = _texture(h, w, device, dtype)
            with _Pass(blocks, reader) as plain:
                call(model, pair, pair, iters)
            if not plain.calls:
                return ModelFacts(error="no update block call was recognised")
            prevs = [c[1] for c in plain.calls]
            outs = [c[2] for c in plain.calls]
            succ, rel = chain_successors(prevs, outs)
            relations: Dict[str, str] = {}
            for (name, *_), r in zip(plain.calls, rel):
                if r is not None:
                    relations.setdefault(name, r)
                    if relations[name] != r:
                        relations[name] = "effective"
            for j, (name, *_) in enumerate(plain.calls):
                # a call some later call follows but by none of the relations: effective
                if rel[j] is None and j + 1 < len(plain.calls) and name not in relations and _continues(j, succ):
                    relations[name] = "effective"
            for name, _ in blocks:
                relations.setdefault(name, "add")  # no call of it is followed: the layout's default
            widths = {name: None for name, _ in blocks}
            for name, _, _, feats in plain.calls:
                if widths.get(name) is None and feats is not None and feats.dim() == 4:
                    widths[name] = int(feats.shape[1])
            lw = prevs[0].shape[-1]
            factor = w // lw if lw and w % lw == 0 else None
            facts = ModelFacts(updates=len(plain.calls), relations=relations, widths=widths)
            if not sign or factor is None or len(plain.calls) < 2:
                return facts
            ratio = _sign_ratio(model, blocks, reader, call, relations, h, w, factor, iters, device, dtype)
            told = None if ratio != ratio else (1 if ratio < DECISIVE else -1 if ratio > 1 / DECISIVE else None)
            return dataclasses.replace(facts, estimate_sign=told, sign_ratio=ratio)
    except Exception as exc:  # any failure of the model on the probe pair: reported, never raised here
        return ModelFacts(error=f"{type(exc).__name__}: {exc}")


def _continues(j: int, succ: Sequence[Optional[int]]) -> bool:
    """Whether call ``j + 1`` is read by no earlier call's result (so it plausibly continues ``j``)."""
    return (j + 1) not in set(s for s in succ[:j + 1] if s is not None)


def _sign_ratio(model, blocks, reader, call, relations, h, w, factor, iters, device, dtype) -> float:
    kf = SHIFT * factor
    base = _texture(h, w + 2 * kf, device, dtype, seed=1)
    left, right_a = base[..., kf:kf + w], base[..., kf:kf + w]
    feats = {}
    for key, right, target in (("a", right_a, 2.0 * SHIFT), ("+", base[..., 0:w], float(SHIFT)),
                               ("-", base[..., 2 * kf:2 * kf + w], float(SHIFT))):
        with _Pass(blocks, reader, relations, target) as p:
            call(model, left, right, iters)
        feats[key] = [(c[1], c[3]) for c in p.calls]
    n = min(len(v) for v in feats.values())
    votes: List[float] = []  # log distance ratio of every call whose estimate was set and that decides
    for j in range(1, n):
        (pa, fa), (pp, fp), (pm, fm) = feats["a"][j], feats["+"][j], feats["-"][j]
        if fa is None or fp is None or fm is None or not (fa.shape == fp.shape == fm.shape) or fa.dim() != 4:
            continue
        if not (same_estimate(pa, torch.full_like(pa, 2.0 * SHIFT)) and same_estimate(pp, torch.full_like(pp, float(SHIFT)))
                and same_estimate(pm, torch.full_like(pm, float(SHIFT)))):
            continue  # this call's estimate was not the one set (the first call, a chain start)
        m = fa.shape[-1] // 3  # the middle third: lookups near the borders see different zero padding
        sl = (slice(None), slice(None), slice(None), slice(m, fa.shape[-1] - m))
        dp, dm = float(((fa[sl] - fp[sl]) ** 2).sum()), float(((fa[sl] - fm[sl]) ** 2).sum())
        if dp + dm > 0 and math.isfinite(dp + dm):
            votes.append(math.log(max(dp, 1e-30) / max(dm, 1e-30)))
    decisive = [v for v in votes if abs(v) > math.log(1 / DECISIVE)]
    if not votes:
        return float("nan")
    if not decisive or (any(v > 0 for v in decisive) and any(v < 0 for v in decisive)):
        return 1.0  # no call decides, or decisive calls disagree: cannot tell
    return math.exp(sum(decisive) / len(decisive))


# --------------------------------------------------------------------------- facts of a model, and its family
def plain_call(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters: Optional[int],
               **kwargs: Any) -> Any:
    """How RAFT-Stereo, IGEV-Stereo and most descendants are called: ``model(left, right, iters=iters)``
    (``iters`` None: the model's own default)."""
    if iters is None:
        return model(left, right, **kwargs)
    return model(left, right, iters=iters, **kwargs)


_FACTS: "weakref.WeakKeyDictionary[nn.Module, Dict[Any, ModelFacts]]" = weakref.WeakKeyDictionary()


def facts_for(model: nn.Module, blocks: Sequence[Tuple[str, nn.Module]], reader: UpdateReader,
              call: Callable[..., Any], spec: Optional[ModelSpec] = None) -> ModelFacts:
    """The :class:`ModelFacts` of ``model`` (bare) read through ``blocks`` / ``reader``:
    known by construction for this package's own implementation of ``spec``'s family
    (:attr:`ModelSpec.own_classes`), measured by :func:`probe_model` for any other model
    (once per model, blocks and reader: the facts are structural)."""
    names = tuple(n for n, _ in blocks)
    if spec is not None and type(model) in spec.own_classes:
        return ModelFacts(relations={n: "add" for n in names}, widths={n: encoder_width(b) for n, b in blocks},
                          estimate_sign=int(spec.sign))
    key = (names, reader, call)  # the objects themselves: two dict_call()s of other keys are two calls
    per_model = _FACTS.setdefault(model, {})
    if key not in per_model:
        mult = max(spec.multiple(model) if spec is not None else 32, 32)
        per_model[key] = probe_model(model, blocks, reader, call, size=(2 * mult, 16 * mult))
    return per_model[key]


def choose_spec(model: nn.Module, kind: Union[str, ModelSpec, None], facts: ModelFacts) -> Tuple[ModelSpec, str]:
    """The family whose conventions and loss defaults (m, max_disp) apply to ``model``, and a
    line saying how it was chosen.

    ``kind`` given: that family; refused (``ValueError``) when the measured sign of the
    estimate contradicts it. Otherwise the family recognised from the structure
    (:func:`spec_for`) when the measured sign agrees with it; when it does not, or none is
    recognised, the registered family that iterates with the measured sign (structure is a
    hint, the measurement decides: IGEV++ and DEFOM-Stereo, RAFT-shaped by their module
    names, iterate on positive disparity and are read as IGEV-Stereo's family). Nothing
    measured (the probe failed or could not tell): ``kind`` is required."""
    name = type(model).__name__
    sign = facts.estimate_sign
    if kind is not None:
        spec = model_spec(kind, argument="kind")
        if sign is not None and sign != int(spec.sign):
            fits = [s.name for s in _families(sign)]
            raise ValueError(f"kind={spec.name!r} iterates on {_what(int(spec.sign))}, but {name}'s update blocks "
                             f"iterate on {_what(sign)} ({facts.describe_sign()}): pass kind= one of {fits}, or "
                             f"reader=UpdateReader(disp_arg=...) if the recorded tensor is not the estimate")
        how = "given" if sign is None else "given, and its sign measured"
        return spec, f"{spec.name} ({how})"
    try:
        hint: Optional[ModelSpec] = spec_for(model)
    except ValueError:
        hint = None
    if sign is None:
        if hint is not None and type(model) in hint.own_classes:
            return hint, f"{hint.name} (this package's implementation)"
        raise ValueError(f"cannot tell whether {name}'s update blocks iterate on disparity or on flow = -disparity: "
                         f"{facts.describe_sign()}. {_fix(facts)}Pass kind= one of {model_names()} (its family, "
                         f"whose sign is then taken), and reader=UpdateReader(...) if the blocks' call is not (net, inp, "
                         f"features, disp) -> (net, mask, delta)")
    if hint is not None and int(hint.sign) == sign:
        return hint, f"{hint.name} (recognised from its structure; its sign measured)"
    fits = _families(sign)
    if not fits:
        raise ValueError(f"{name}'s update blocks iterate on {_what(sign)} ({facts.describe_sign()}), and no "
                         f"registered family does: register a ModelSpec with sign={sign:+d}")
    spec = fits[0]
    was = f"its structure suggested {hint.name}, but " if hint is not None else ""
    return spec, (f"{spec.name} ({was}its update blocks iterate on {_what(sign)}, as {spec.title}'s do; "
                  f"pass kind= to choose another family)")


def measure(model: nn.Module, blocks: Sequence[Tuple[str, nn.Module]], reader: UpdateReader,
            call: Callable[..., Any], kind: Union[str, ModelSpec, None] = None
            ) -> Tuple[ModelFacts, ModelSpec, str]:
    """``(facts, family, how it was chosen)`` of ``model`` (bare): :func:`facts_for` with the
    family its structure suggests (``kind`` when given) as the hint, then :func:`choose_spec`."""
    try:
        hint: Optional[ModelSpec] = spec_for(model, kind)
    except ValueError:
        if kind is not None:
            raise
        hint = None
    facts = facts_for(model, blocks, reader, call, hint)
    spec, how = choose_spec(model, kind, facts)
    return facts, spec, how


def _fix(facts: ModelFacts) -> str:
    if facts.error is None:
        return ""
    return ("If the model is not called as model(left, right, iters=...), pass call= (stepreg.adapters.dict_call() "
            "for forward(data: dict) -> dict). ")


def _families(sign: int) -> List[ModelSpec]:
    """The registered families whose update blocks iterate with ``sign``, in registration order."""
    return [s for s in map(model_spec, model_names()) if int(s.sign) == sign]


def _what(sign: int) -> str:
    return "disparity" if sign > 0 else "flow = -disparity"
