"""Facts about a model's iteration measured on the model itself, a few forward passes on a synthetic
pair (:func:`probe_model` -> :class:`Measurement`); docs/plugin.md ("Models nobody here wrote") says
how each is measured."""
from __future__ import annotations

import contextlib
import dataclasses
import math
import random
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stepreg.estimates import additive_update, block_output, cosine, same_estimate
from stepreg.reader import UpdateReader

from .spec import candidates, measured_factor

__all__ = ["Measurement", "probe_model", "plain_call", "match_predictions", "relations_of", "relative_sign",
           "prediction_gap", "Gap", "GAP_TOLERANCE"]

SHIFT = 8  # update-resolution pixels: the right image's shift and the probes' estimate offset
DECISIVE = 0.25  # feature distance ratio below it (or above its inverse): the sign is told
SIGN_THRESHOLD = 0.5  # |cosine| of predictions and estimates below it: their relative sign cannot be told


class Gap(NamedTuple):
    """How far a prediction is from the upsampled estimate (:func:`prediction_gap`): the ``share``
    of its pixels outside the tolerance, and the largest excess ``px`` (update-resolution pixels)."""

    share: float
    px: float

    @property
    def ok(self) -> bool:
        return not self.share > GAP_TOLERANCE["share"]


#: A prediction matches its estimate when at most ``share`` of its pixels lie outside the estimate's 3x3
#: range (at the update resolution, zero padded) by more than ``px + rel * |estimate|``.
GAP_TOLERANCE = {"px": 0.25, "rel": 0.02, "share": 0.01}


@torch.no_grad()
def prediction_gap(pred: torch.Tensor, estimate: torch.Tensor) -> Gap:
    """Whether a prediction ``[B,1,H,W]`` is an upsampling of the estimate ``[B,1,h,w]`` (the same
    sign): any convex upsampling puts ``pred / f`` inside the range of the estimate's zero-padded 3x3
    neighbourhood, ``f = W / w``. Returns the :class:`Gap`; one host sync. ``ValueError`` when
    ``W / w`` and ``H / h`` are not the same whole number."""
    f = measured_factor(pred, estimate)
    if f is None:
        raise ValueError(f"a prediction of {tuple(pred.shape[-2:])} is no whole-number upsampling of an estimate of "
                         f"{tuple(estimate.shape[-2:])}")
    est = estimate[:, :1].float()
    padded = F.pad(est, (1, 1, 1, 1), value=0.0)
    hi, lo = F.max_pool2d(padded, 3, stride=1), -F.max_pool2d(-padded, 3, stride=1)
    tol = GAP_TOLERANCE["px"] + GAP_TOLERANCE["rel"] * torch.maximum(hi.abs(), lo.abs())
    up = lambda t: t.repeat_interleave(f, dim=-2).repeat_interleave(f, dim=-1)  # noqa: E731
    v = pred[:, :1].float() / f
    excess = torch.relu(up(lo - tol) - v) + torch.relu(v - up(hi + tol))
    finite = torch.isfinite(excess)
    excess = torch.where(finite, excess, torch.zeros_like(excess))
    count = finite.sum().clamp_min(1)
    share, px, any_finite = torch.stack([(excess > 0).sum() / count, excess.max(), finite.any().float()]).tolist()
    return Gap(share=share, px=px if any_finite else float("nan"))


@dataclasses.dataclass(frozen=True)
class Measurement:
    """What :func:`probe_model` measured (None where it could not tell).

    Attributes:
        relations, widths, factors, estimate_sign: as in :class:`~stepreg.adapters.facts.ModelFacts`.
        sign_ratio: distance of the features under the ``+k`` shift over the one under ``-k``.
        relative: the predictions' sign relative to the estimates' (+1, -1; NaN: cannot tell).
        gap: ``(call, block, Gap)`` of the first prediction that is no upsampling of its estimate.
        last_effective: block of the pass's last call when its update could not be measured.
        coverage: ``(calls, lengths)`` when no list of predictions fits the hooked calls.
        error: why the probe could not run (None when it ran).
    """

    relations: Dict[str, Optional[str]] = dataclasses.field(default_factory=dict)
    widths: Dict[str, Optional[int]] = dataclasses.field(default_factory=dict)
    factors: Dict[str, Tuple[int, ...]] = dataclasses.field(default_factory=dict)
    estimate_sign: Optional[int] = None
    sign_ratio: float = float("nan")
    relative: float = float("nan")
    gap: Optional[Tuple[int, str, Gap]] = None
    last_effective: Optional[str] = None
    coverage: Optional[Tuple[int, Tuple[int, ...]]] = None
    error: Optional[str] = None


def chain_successors(prevs: Sequence[torch.Tensor], outs: Sequence[torch.Tensor]) -> Tuple[List[Optional[int]],
                                                                                            List[Optional[str]]]:
    """For every call ``j``: the later call that reads its result and the relation that
    makes it (None, None where no later call does). One host sync per comparison."""
    n = len(prevs)
    succ: List[Optional[int]] = [None] * n
    rel: List[Optional[str]] = [None] * n
    taken = set()
    for j in range(n):
        nexts = {r: prevs[j] + additive_update(r, prevs[j], outs[j]) for r in ("add", "mul", "replace")}
        for i in (k for k in range(j + 1, n) if k not in taken):
            hit = next((r for r, value in nexts.items() if same_estimate(prevs[i], value)), None)
            if hit is not None:
                succ[j], rel[j] = i, hit
                taken.add(i)
                break
    return succ, rel


@contextlib.contextmanager
def _isolated(model: nn.Module):
    """No gradients; the model's buffers (BatchNorm statistics) and every random generator a model
    may draw from (torch's CPU and CUDA ones, Python's ``random``, numpy's global one) put back."""
    buffers = [(b, b.detach().clone()) for b in model.buffers()]
    states = random.getstate(), np.random.get_state()
    cuda = range(torch.cuda.device_count()) if torch.cuda.is_available() and torch.cuda.is_initialized() else []
    try:
        with torch.random.fork_rng(devices=cuda, device_type="cuda"), torch.no_grad():
            yield
    finally:
        with torch.no_grad():
            for b, saved in buffers:
                b.copy_(saved)
        random.setstate(states[0])
        np.random.set_state(states[1])


@contextlib.contextmanager
def _recorded(blocks: Sequence[Tuple[str, nn.Module]], reader: UpdateReader,
              relations: Optional[Dict[str, Optional[str]]] = None, target: Optional[float] = None):
    """One probe pass, reseeded (the same draws whatever the caller's seed): yields the list of
    every update call ``(block, prev, delta, features)``; with ``target``, every call's result
    (its next estimate, first channel) is forced to it."""
    calls: List[Tuple[str, torch.Tensor, torch.Tensor, Optional[torch.Tensor]]] = []

    def hook_for(name: str):
        def fn(_module, args, kwargs, output):
            call = reader.read(args, kwargs, output)
            if call is None:
                return None
            calls.append((name, call.disp[:, :1].float().clone(), call.delta[:, :1].float().clone(),
                          call.features.float().clone() if isinstance(call.features, torch.Tensor) else None))
            relation = (relations or {}).get(name)
            if target is None or relation not in ("add", "mul", "replace"):
                return None
            prev = call.disp[:, :1]
            delta = call.delta.clone()
            delta[:, :1] = block_output(relation, prev, target - prev, call.delta[:, :1]).to(delta.dtype)
            return reader.with_delta(output, delta)
        return fn

    torch.manual_seed(0)
    random.seed(0)
    np.random.seed(0)
    handles = [b.register_forward_hook(hook_for(n), with_kwargs=True) for n, b in blocks]
    try:
        yield calls
    finally:
        for h in handles:
            h.remove()


def _texture(h: int, w: int, device, dtype, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, 3, h, w, generator=g)
    smooth = F.avg_pool2d(F.pad(noise, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    return (255 * (0.5 * noise + 0.5 * smooth)).to(device=device, dtype=dtype)


def plain_call(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters: Optional[int],
               **kwargs: Any) -> Any:
    """How RAFT-Stereo, IGEV-Stereo and most descendants are called: ``model(left, right, iters=iters)``
    (``iters`` None: the model's own default)."""
    if iters is None:
        return model(left, right, **kwargs)
    return model(left, right, iters=iters, **kwargs)


PROBE_ITERS = 4  # updates per probe pass (the model's default when a block is not reached in as many)


def probe_model(model: nn.Module, blocks: Sequence[Tuple[str, nn.Module]], reader: UpdateReader,
                call: Callable[..., Any], size: Tuple[int, int]) -> Measurement:
    """Measure ``model`` (the bare module) with its update ``blocks`` read by ``reader``, called as
    ``call(model, left, right, iters)`` on a pair of ``size``. A pass that does not reach every
    block is measured again at the model's default ``iters``; a pass that raises gives a
    measurement with ``error`` set."""
    m = _probe(model, blocks, reader, call, size, PROBE_ITERS)
    if m.error is None and any(r is None for r in m.relations.values()):
        m = _probe(model, blocks, reader, call, size, None)
    return m


def _probe(model, blocks, reader, call, size, iters) -> Measurement:
    param = next(model.parameters(), None)
    device = param.device if param is not None else torch.device("cpu")
    dtype = param.dtype if param is not None and param.is_floating_point() else torch.float32
    h, w = size
    try:
        with _isolated(model):
            pair = _texture(h, w, device, dtype)
            with _recorded(blocks, reader) as calls:
                output = call(model, pair, pair, iters)
            if not calls:
                return Measurement(error="no update block call was recognised")
            names, prevs, outs, _ = map(list, zip(*calls))
            every = [p for _, p in candidates(output)]
            relations, succ, lists = relations_of([n for n, _ in blocks], names, prevs, outs, every)
            factors = {n: tuple(sorted({w // c[1].shape[-1] for c in calls if c[0] == n
                                        and w % c[1].shape[-1] == 0})) for n, _ in blocks}
            widths = {n: next((int(c[3].shape[1]) for c in calls if c[0] == n and c[3] is not None
                               and c[3].dim() == 4), None) for n, _ in blocks}
            coverage = None if lists or not every else (len(prevs), tuple(sorted({len(p) for p in every})))
            last = (names[-1] if relations.get(names[-1]) == "effective" and succ[-1] is None and coverage is None
                    else None)
            # the estimate after every call: the next one a later call reads, else the relation applied, else None
            ests = [prevs[s] if s is not None else prev + additive_update(r, prev, o) if r in ("add", "mul", "replace")
                    else None for prev, o, r, s in zip(prevs, outs, [relations.get(n) for n in names], succ)]
            relative, gap = _check_predictions(lists, ests, names)
            m = Measurement(relations=relations, widths=widths, factors=factors,
                            relative=relative, gap=gap, last_effective=last, coverage=coverage)
            finest = min((f for fs in factors.values() for f in fs), default=None)
            if finest is None or len(calls) < 2:
                return m
            ratio = _sign_ratio(model, blocks, reader, call, relations, h, w, finest, iters, device, dtype)
            told = None if ratio != ratio else (1 if ratio < DECISIVE else -1 if ratio > 1 / DECISIVE else None)
            return dataclasses.replace(m, estimate_sign=told, sign_ratio=ratio)
    except Exception as exc:  # any failure of the model on the probe pair: reported, never raised here
        return Measurement(error=f"{type(exc).__name__}: {exc}")


def relations_of(blocks: Sequence[str], names: Sequence[str], prevs: Sequence[torch.Tensor],
                 outs: Sequence[torch.Tensor], lists: Sequence[Sequence[torch.Tensor]]):
    """``(relations, successors, lists)`` of one pass (``names[k]``: the block of call k, ``prevs`` /
    ``outs``: what it read and returned): each block's relation from the calls a later call follows
    (:func:`chain_successors`), else from the model's last prediction; None for a block never called."""
    succ, rel = chain_successors(prevs, outs)
    lists = [p for p in lists if len(p) in (len(prevs), len(prevs) + 1)]
    relations: Dict[str, Optional[str]] = {}
    for name, r in zip(names, rel):
        if r is not None:
            relations[name] = r if relations.get(name, r) == r else "effective"
    for name in names[:-1]:
        relations.setdefault(name, "effective")  # later calls read other estimates than any relation gives
    if names and names[-1] not in relations:  # called at the last update only: matched with the last prediction
        j = len(names) - 1
        last = [p[j] for p in lists if len(p) > j]
        relations[names[j]] = next((r for r in ("add", "mul", "replace") for p in last for s in (1.0, -1.0)
                                    if _upsamples(s * p, prevs[j] + additive_update(r, prevs[j], outs[j]))),
                                   "effective")
    for name in blocks:
        relations.setdefault(name, None)  # never called on this pass: not measured
    return relations, succ, lists


def _upsamples(pred: torch.Tensor, est: torch.Tensor) -> bool:
    try:
        return prediction_gap(pred, est).ok
    except ValueError:
        return False


def match_predictions(preds: Sequence[torch.Tensor], ests: Sequence[Optional[torch.Tensor]],
                      sign: float) -> Optional[Tuple[int, Gap]]:
    """``(prediction index, its smallest gap)`` of the first prediction that is no upsampling of any
    estimate after an update (each used once, the same position first: MonSter's list interleaves
    two chains), or None. Predictions beyond the estimates and estimates that are None are skipped."""
    free = set(range(len(ests)))
    for k, pred in enumerate(list(preds)[:len(ests)]):
        best: Optional[Gap] = None
        for j in [k] + sorted(free - {k}):
            if j not in free or ests[j] is None:
                continue
            try:
                g = prediction_gap(sign * pred, ests[j])
            except ValueError:
                continue
            if g.ok:
                free.discard(j)
                break
            best = g if best is None or g.share < best.share else best
        else:
            if best is not None:
                return k, best
    return None


def pooled_cosine(preds: Sequence[torch.Tensor], ests: Sequence[Optional[torch.Tensor]]) -> float:
    """The cosine of the predictions pooled to each estimate's resolution with the estimates in
    full-resolution pixels (NaN without any estimate). One host sync."""
    pairs = [(F.adaptive_avg_pool2d(p[:, :1].detach().float(), tuple(e.shape[-2:])),
              e.detach().float() * (p.shape[-1] / e.shape[-1])) for p, e in zip(preds, ests) if e is not None]
    return float(cosine(pairs)) if pairs else float("nan")


def relative_sign(preds: Sequence[torch.Tensor], ests: Sequence[Optional[torch.Tensor]]
                  ) -> Tuple[Optional[int], float, Optional[Tuple[int, Gap]]]:
    """``(sign, cosine, miss)`` of predictions against the estimates after each update: the sign
    under which every prediction is an upsampling of its estimate (:func:`match_predictions`) when
    only one sign makes it so, else the sign of the cosine of the pooled predictions with the
    estimates when ``|cosine| >= SIGN_THRESHOLD``, else None; ``miss`` the first prediction that
    matches no estimate under that sign (under the closer one when neither matches), or None."""
    cos = pooled_cosine(preds, ests)
    told = 1 if cos >= SIGN_THRESHOLD else -1 if cos <= -SIGN_THRESHOLD else None
    plus, minus = match_predictions(preds, ests, 1.0), match_predictions(preds, ests, -1.0)
    if (plus is None) != (minus is None):
        return (1, cos, None) if plus is None else (-1, cos, None)
    if plus is None:
        return told, cos, None
    closer = 1 if plus[1].share <= minus[1].share else -1
    sign = told if told is not None else closer
    return sign, cos, plus if sign > 0 else minus


def _check_predictions(lists, ests, names) -> Tuple[float, Optional[Tuple[int, str, Gap]]]:
    """The relative sign of the predictions (+-1, NaN: cannot tell) and the first prediction that is
    no upsampling of any estimate, over the candidate list that fits best."""
    best: Tuple[float, Optional[Tuple[int, str, Gap]]] = (float("nan"), None)
    for preds in lists:
        sign, _, miss = relative_sign(preds, ests)
        result = (float("nan") if sign is None else float(sign),
                  None if miss is None else (miss[0], names[min(miss[0], len(names) - 1)], miss[1]))
        if miss is None and sign is not None:
            return result
        if best[1] is None and not math.isfinite(best[0]) or (miss is not None and best[1] is not None
                                                               and miss[1].share < best[1][2].share):
            best = result
    return best


def _sign_ratio(model, blocks, reader, call, relations, h, w, factor, iters, device, dtype) -> float:
    kf = SHIFT * factor
    base = _texture(h, w + 2 * kf, device, dtype, seed=1)
    left = base[..., kf:kf + w]
    runs = []  # per pass (no shift, +k, -k): (estimate, features, the estimate set) of every call
    for right, target in ((base[..., kf:kf + w], 2.0 * SHIFT), (base[..., 0:w], float(SHIFT)),
                          (base[..., 2 * kf:2 * kf + w], float(SHIFT))):
        with _recorded(blocks, reader, relations, target) as calls:
            call(model, left, right, iters)
        runs.append([(c[1], c[3], target) for c in calls])
    votes: List[float] = []  # log distance ratio of every call whose estimate was set and that decides
    for j, calls in enumerate(zip(*runs)):
        fa, fp, fm = (c[1] for c in calls)
        if j == 0 or any(f is None or f.dim() != 4 or f.shape != fa.shape for f in (fa, fp, fm)):
            continue
        if not all(same_estimate(p, torch.full_like(p, t)) for p, _, t in calls):
            continue  # this call's estimate was not the one set (the first call, a chain start)
        m = fa.shape[-1] // 3  # the middle third: lookups near the borders see different zero padding
        dp, dm = (float(((fa[..., m:fa.shape[-1] - m] - f[..., m:fa.shape[-1] - m]) ** 2).sum()) for f in (fp, fm))
        if dp + dm > 0 and math.isfinite(dp + dm):
            votes.append(math.log(max(dp, 1e-30) / max(dm, 1e-30)))
    decisive = [v for v in votes if abs(v) > math.log(1 / DECISIVE)]
    if not votes:
        return float("nan")
    if not decisive or (any(v > 0 for v in decisive) and any(v < 0 for v in decisive)):
        return 1.0  # no call decides, or decisive calls disagree: cannot tell
    return math.exp(sum(decisive) / len(decisive))
