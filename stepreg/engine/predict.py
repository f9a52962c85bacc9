"""Inference at any image size: the final disparity of a model (padded to its
multiple and cropped back), and DAPE's edge map of a pair from a model and its
edge estimator."""
from __future__ import annotations

from typing import Any, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn

from stepreg import _checks
from stepreg.adapters import ModelSpec, facts_of
from stepreg.adapters.facts import ModelFacts
from stepreg.reader import unwrap
from stepreg.adapters.spec import candidates
from stepreg.dape import scale_image
from stepreg.data import InputPadder
from stepreg.hooks import UpdateRecorder

from .recipe import autocast

__all__ = ["predict", "predict_edge"]


def _checked(model: nn.Module, left: object, right: object, iters: object, multiple: Optional[int],
             width: Optional[int], kind, facts) -> Tuple[ModelFacts, int, int, Optional[int]]:
    """``(record, iters, multiple, width)`` of a call of :func:`predict` or :func:`predict_edge`, checked."""
    record = facts_of(model, kind=kind, **facts)
    spec = record.require_spec()
    _checks.image_map("left", left, 3)
    _checks.real("right", right)
    if right.shape != left.shape:
        raise ValueError(f"right must have left's shape {tuple(left.shape)}, got {tuple(right.shape)}")
    iters, width = _checks.integer("iters", iters, low=1), _check_width(width)
    multiple = spec.multiple(model) if multiple is None else _checks.integer("multiple", multiple, low=1)
    return record, iters, multiple, width


def _empty(left: torch.Tensor) -> torch.Tensor:
    """The ``[B,1,H,W]`` float32 result of a pair with no pixel (B, H or W = 0)."""
    return left.new_zeros((left.shape[0], 1, *left.shape[-2:]), dtype=torch.float32)


def _padded(left: torch.Tensor, right: torch.Tensor, multiple: int, min_size=None):
    """``(padder, left, right)``: the pair as float32, padded to ``multiple`` and ``min_size``."""
    padder = InputPadder(left.shape, divis_by=multiple, min_size=min_size or (0, 0))
    return (padder, *padder.pad(left.float(), right.float()))


def _run_padded(run, record: ModelFacts, left: torch.Tensor, right: torch.Tensor, multiple: int) -> torch.Tensor:
    """``run(left, right)`` on the pair padded to the model's multiple and smallest size, cropped
    back. For a model whose smallest size is not known, an input below the size it is known to run
    at that fails is padded to that size, which is then recorded as its smallest (measured)."""
    padder, l, r = _padded(left, right, multiple, record.min_size)
    below = record.min_size is None and record.runs_at is not None and (
        l.shape[-2] < record.runs_at[0] or l.shape[-1] < record.runs_at[1])
    try:
        return padder.unpad(run(l, r))
    except (RuntimeError, ValueError):  # a layer's size error, or the model's own size check
        if not below:
            raise
    size = (max(l.shape[-2], record.runs_at[0]), max(l.shape[-1], record.runs_at[1]))
    padder, l, r = _padded(left, right, multiple, size)
    out = padder.unpad(run(l, r))
    record.min_size, record.source["min_size"] = record.runs_at, "measured"
    return out


def _check_width(width: Optional[int]) -> Optional[int]:
    return None if width is None else _checks.integer("width", width, low=8)


def _resize(x: torch.Tensor, size) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)


def _at_width(left: torch.Tensor, right: torch.Tensor, width: Optional[int]):
    """The pair resized to ``width`` (aspect kept, height >= 8), or None when it is already that wide
    or ``width`` is None."""
    h, w = left.shape[-2:]
    if width is None or width == w:
        return None
    size = (max(8, int(round(h * width / w))), width)
    return _resize(left.float(), size), _resize(right.float(), size)


@torch.no_grad()
def predict(model: nn.Module, left: torch.Tensor, right: torch.Tensor, *, iters: int = 32, amp: str = "off",
            multiple: Optional[int] = None, kind: Union[str, ModelSpec, None] = None,
            width: Optional[int] = None, **facts: Any) -> torch.Tensor:
    """Final disparity of a model (RAFT-Stereo, IGEV-Stereo, any registered family) for images of any size.

    Args:
        model: the bare model (put it in eval mode first); on the images' device.
        left, right: ``[B,3,H,W]`` in 0..255.
        iters: updates; amp: ``"off" | "fp16" | "bf16"`` autocast.
        multiple: pad H, W to a multiple of this (default: the family's,
            :meth:`ModelSpec.multiple`), cropped back afterwards.
        kind, facts: the model's one record of facts (:func:`stepreg.adapters.facts_of`:
            the family, ``call``, ``reader``, the signs, ...).
        width: run the model on the pair resized to this width (aspect ratio kept,
            antialiased bilinear); the disparity is resized back to ``W`` and scaled by
            ``W / width``. None: the input as it is.

    Returns ``[B,1,H,W]`` float32 positive disparity in pixels (of the input); the sign
    of the model's output is measured on every call and checked against its record
    (``ValueError`` on a contradiction, or a sign nothing tells).

    Examples:
        >>> import torch
        >>> from stepreg.engine import build_model, predict
        >>> model = build_model("raft_stereo", "tiny").eval()
        >>> left = torch.rand(1, 3, 40, 70) * 255  # any size: padded to the family's multiple, cropped back
        >>> predict(model, left, left, iters=2).shape
        torch.Size([1, 1, 40, 70])
    """
    record, iters, multiple, width = _checked(model, left, right, iters, multiple, width, kind, facts)
    if left.numel() == 0:  # an empty batch or an empty image: an empty result, without running the model
        return _empty(left)
    resized = _at_width(left, right, width)
    disp = _run_padded(lambda l, r: _final_disparity(model, record, l, r, iters, amp), record,
                       *(resized or (left, right)), multiple)
    if resized is None:
        return disp
    h, w = left.shape[-2:]
    return F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=False) * (w / width)


def _final_disparity(model: nn.Module, facts: ModelFacts, left: torch.Tensor, right: torch.Tensor, iters: int,
                     amp: str) -> torch.Tensor:
    """The test-mode forward's final prediction as positive disparity, float32."""
    named = dict(unwrap(model).named_modules())
    recorder = UpdateRecorder([named[n] for n in facts.blocks], negate=facts.require_sign() < 0, reader=facts.reader)
    with autocast(left.device, amp), recorder:
        out = facts.call(model, left, right, iters, test_mode=True)  # the record's call (dict_call, ...)
    final = facts.require_spec().final_output(out)[:, :1].float()
    if not recorder.prevs:
        return float(facts.require_output_sign()) * final
    # the sign measured against the last recorded update (ports of RAFT-Stereo that return positive
    # disparity exist), kept in / checked against the record
    est = recorder.prevs[-1].float() + recorder.deltas[-1].float()
    return float(facts.note_output_sign([final], [est], where="on a test-mode forward")) * final


@torch.no_grad()
def predict_edge(model: nn.Module, estimator: nn.Module, left: torch.Tensor, right: torch.Tensor, *,
                 iters: int = 32, amp: str = "off", multiple: Optional[int] = None,
                 kind: Union[str, ModelSpec, None] = None, width: Optional[int] = None, **facts: Any) -> torch.Tensor:
    """DAPE edge map ``[B,1,H,W]`` in [0, 1] of a pair from a stereo model and its edge estimator.

    The estimator reads what the family's spec says (``edge_input``, as
    :class:`~stepreg.engine.TrainingModule` feeds it): the initial disparity (a one-update
    forward) or the final prediction after ``iters`` updates, padded to ``multiple``
    (default: the family's) and cropped back, with the unpadded left image scaled to
    [-1, 1]. Put the modules in eval mode first. ``amp`` applies to the stereo model (the
    estimator runs in float32); ``width``: as :func:`predict`, the edge map resized back
    (bilinear, clamped to [0, 1]).
    """
    record, iters, multiple, width = _checked(model, left, right, iters, multiple, width, kind, facts)
    if left.numel() == 0:
        return _empty(left)
    resized = _at_width(left, right, width)

    def disparity(l: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        if record.require_spec().edge_input != "init":
            return _final_disparity(model, record, l, r, iters, amp)
        with autocast(l.device, amp):
            init, _ = next(iter(candidates(record.call(model, l, r, 1))), (None, None))
        if init is None:
            raise ValueError(f"{record.name}'s output has no initial disparity for the edge estimator to read")
        return (record.require_output_sign() * init[:, :1]).float()

    l, r = resized or (left, right)
    edge = estimator(_run_padded(disparity, record, l, r, multiple).contiguous(), scale_image(l)).float()
    return edge if resized is None else _resize(edge, left.shape[-2:]).clamp(0.0, 1.0)
