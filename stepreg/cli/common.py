"""Command-line vocabulary shared by the programs that run a trained model: the model flags,
checked one way and loaded through :func:`stepreg.engine.load_model`, ``--width``, and range checks."""
from __future__ import annotations

import argparse
import math
from typing import Optional, Sequence

import torch

from stepreg.adapters import model_names, model_spec
from stepreg.engine import load_model
from stepreg.engine.models import MAX_PIXELS, LoadedModel
from stepreg.engine.objectives import OBJECTIVES
from stepreg.engine.recipe import AMP_MODES, select_device

__all__ = ["add_model_arguments", "check_model_arguments", "load_model_from_args", "describe", "add_width_argument",
           "input_width", "require"]


def add_model_arguments(parser: argparse.ArgumentParser, *, checkpoint_required: bool = True,
                        checkpoint_help: str = "stepreg, upstream or SR-Stereo weights") -> None:
    """Add the model flags to ``parser``."""
    g = parser.add_argument_group("model")
    g.add_argument("--checkpoint", required=checkpoint_required, default=None, metavar="CKPT", help=checkpoint_help)
    g.add_argument("--model", choices=model_names(), default=None,
                   help="model family (default: from the checkpoint, else raft_stereo)")
    presets = "; ".join(f"{name}: {', '.join(model_spec(name).presets)}" for name in model_names())
    g.add_argument("--config", default=None, metavar="PRESET",
                   help=f"model preset (default: from the checkpoint, else the published one) — {presets}")
    g.add_argument("--objective", choices=tuple(OBJECTIVES), default=None,
                   help="only whether an SRU is attached matters here (default: from the checkpoint; "
                   "SRU weights are also detected by name)")
    g.add_argument("--m", type=float, default=None,
                   help="SRU clip-range unit (default: from the checkpoint, else the family's: 5 RAFT-Stereo, 2 IGEV)")
    g.add_argument("--valid-iters", type=int, default=32, metavar="N", help="updates per forward (32)")
    g.add_argument("--amp", choices=AMP_MODES, default="off", help="autocast: off, fp16 (CUDA), bf16")
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: CUDA when available, else CPU")


def check_model_arguments(args: argparse.Namespace) -> torch.device:
    """Check the model flags; returns the device. ``ValueError`` naming the flag otherwise."""
    if args.valid_iters < 1:
        raise ValueError(f"--valid-iters must be >= 1, got {args.valid_iters}")
    if args.m is not None and not (math.isfinite(args.m) and args.m > 0):
        raise ValueError(f"--m must be a positive number, got {args.m}")
    if args.model is not None and args.config is not None:
        presets = model_spec(args.model).presets
        if args.config not in presets:
            raise ValueError(f"--config must be one of {', '.join(presets)} for {args.model}, got {args.config!r}")
    return select_device(args.device, amp=args.amp)


def load_model_from_args(args: argparse.Namespace, device: torch.device) -> LoadedModel:
    """:func:`stepreg.engine.load_model` with the model flags; errors name the checkpoint."""
    try:
        return load_model(args.checkpoint, model=args.model, preset=args.config, objective=args.objective,
                          m=args.m, device=device)
    except (ValueError, RuntimeError) as exc:  # RuntimeError: an embedded estimator that does not fit
        where = f"--checkpoint {args.checkpoint}: " if args.checkpoint else ""
        raise ValueError(f"{where}{exc}") from None


def describe(loaded: LoadedModel, device: torch.device) -> str:
    """One line saying what was loaded, e.g. ``raft_stereo (tiny, SRU m=5) from run/checkpoint.pt, device cpu``."""
    extras = (f", SRU m={loaded.m:g}" if loaded.sru else "") + (", DAPE edge estimator" if loaded.estimator else "")
    return f"{loaded.name} ({loaded.preset}{extras}) from {loaded.checkpoint or 'random init'}, device {device}"


def add_width_argument(parser: argparse.ArgumentParser, what: str = "the pairs") -> None:
    """``--width W|auto|native`` (default auto): the width at which the model sees ``what``."""
    parser.add_argument("--width", default="auto", metavar="W|auto|native",
                        help=f"width at which the model sees {what} (aspect kept; the disparity is resized back "
                        "and scaled): auto = the width of the synthetic scenes it was trained on (saved in stepreg "
                        "checkpoints; native when it was not trained on them), native = as they are")


def input_width(args: argparse.Namespace, saved: dict) -> Optional[int]:
    """The width ``--width`` asks for, given a checkpoint's saved run config (None: native;
    ``auto``: the ``scene_width`` of the synthetic scenes it was trained on, docs/programs.md
    "Predict"). ``ValueError`` naming ``--width`` for other values."""
    if args.width == "native":
        return None
    if args.width == "auto":
        return int(round(saved["scene_width"])) if saved.get("scene_width") else None
    try:
        width = int(args.width)
    except ValueError:
        raise ValueError(f"--width must be a number, 'auto' or 'native', got {args.width!r}") from None
    if not 8 <= width <= MAX_PIXELS:
        raise ValueError(f"--width must be in [8, {MAX_PIXELS}] pixels, got {width}")
    return width


def require(parser: argparse.ArgumentParser, args: argparse.Namespace, *, ge1: Sequence[str] = (),
            ge0: Sequence[str] = (), positive: Sequence[str] = (), fraction: Sequence[str] = ()) -> None:
    """``parser.error`` (exit 2) naming the first flag out of its range, e.g.
    ``--steps must be >= 1, got 0``: those of ``ge1`` must be >= 1, ``ge0`` >= 0,
    ``positive`` finite numbers > 0, ``fraction`` in (0, 1). Flags left at None pass."""
    rules = ((ge1, lambda v: v >= 1, "must be >= 1"), (ge0, lambda v: v >= 0, "must be >= 0"),
             (positive, lambda v: v > 0 and math.isfinite(v), "must be a positive number"),
             (fraction, lambda v: 0.0 < v < 1.0, "must be a fraction in (0, 1)"))
    for names, ok, what in rules:
        for name in names:
            value = getattr(args, name)
            if value is not None and not ok(value):
                parser.error(f"--{name.replace('_', '-')} {what}, got {value}")
