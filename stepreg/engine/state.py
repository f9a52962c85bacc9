"""Run state on disk and in memory: atomic and training checkpoints, RNG states, and a
parameter digest to compare processes."""
from __future__ import annotations

import copy
import hashlib
import random
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import torch
from torch import nn

from stepreg.adapters.checkpoint import extract_state_dict, read_checkpoint
from stepreg.data.io import atomic_write

__all__ = [
    "seed_everything",
    "capture_rng_state",
    "restore_rng_state",
    "save_checkpoint",
    "load_training_checkpoint",
    "training_state",
    "restore_training_state",
    "parameter_digest",
    "config_dict",
]


def seed_everything(seed: int) -> None:
    """Seed the three generators a run draws from (torch, numpy's global, Python's
    ``random``); the same ones :func:`capture_rng_state` saves."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def capture_rng_state() -> Dict[str, Any]:
    """torch (CPU and CUDA), numpy and Python RNG states, in types ``torch.load(weights_only=True)`` reads."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state: Dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Union[str, Path], **state: Any) -> Path:
    """Write ``state`` with ``torch.save`` through :func:`stepreg.data.io.atomic_write`:
    a process killed at any moment, or a full disk, leaves the previous checkpoint or the
    new one, never a torn file. A failed write raises ``OSError`` naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: torch.save(state, f))


def load_training_checkpoint(path: Union[str, Path]) -> Dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only=True``:
    nothing in it is executed). Raises ``FileNotFoundError`` / ``ValueError``."""
    obj = read_checkpoint(path)
    if not isinstance(obj, dict) or "model" not in obj:
        raise ValueError(f"{path} is not a stepreg training checkpoint (no 'model' entry)")
    return obj


def training_state(*, model: nn.Module, optimizer, scheduler, scaler, step: int,
                   data: Optional[Mapping[str, Any]] = None, config: Optional[Mapping[str, Any]] = None,
                   **extra: Any) -> Dict[str, Any]:
    """The dict :func:`save_checkpoint` writes: the bare model's state dict (an
    attached SRU as ``sru.*``), optimizer, scheduler, scaler, step, RNG states,
    data-order state, the run's config, and ``extra`` entries (e.g. ``edge_estimator``)."""
    return {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict(),
        "step": int(step),
        "rng": capture_rng_state(),
        "data": dict(data or {}),
        "config": dict(config or {}),
        **extra,
    }


def _check_model_state(model: nn.Module, state: Mapping[str, Any]) -> None:
    """``ValueError`` unless ``state`` has exactly the model's keys with its shapes."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = [f"{k}: checkpoint {tuple(state[k].shape)}, model {tuple(own[k].shape)}" for k in own
             if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape)]
    problems = [f"{what} {keys[:5]}" + (f" (+{len(keys) - 5})" if len(keys) > 5 else "")
                for what, keys in (("missing", missing), ("unexpected", unexpected)) if keys]
    problems += [f"{len(wrong)} tensor(s) of another shape, e.g. {wrong[0]}"] if wrong else []
    if problems:
        raise ValueError("its model weights do not fit this model: " + "; ".join(problems))


def _check_optimizer_state(optimizer: torch.optim.Optimizer, saved: Any) -> None:
    """``ValueError`` unless ``saved`` is an optimizer state for ``optimizer``'s
    parameter groups, with per-parameter tensors of the parameters' shapes."""
    if not isinstance(saved, Mapping) or not isinstance(saved.get("param_groups"), list) \
            or not isinstance(saved.get("state"), Mapping):
        raise ValueError("its optimizer entry is not an optimizer state dict")
    groups = optimizer.param_groups
    sizes = [len(g.get("params", ())) if isinstance(g, Mapping) else -1 for g in saved["param_groups"]]
    if sizes != [len(g["params"]) for g in groups]:
        raise ValueError(f"its optimizer state is for parameter groups of sizes {sizes}, this run has "
                         f"{[len(g['params']) for g in groups]} (another model or objective)")
    params = {pid: p for g_saved, g in zip(saved["param_groups"], groups) for pid, p in zip(g_saved["params"], g["params"])}
    for pid, entry in saved["state"].items():
        if pid not in params or not isinstance(entry, Mapping):
            raise ValueError(f"its optimizer state has an entry {pid!r} for no parameter of this run")
        shape = params[pid].shape
        for name, value in entry.items():
            if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape != shape:
                raise ValueError(f"its optimizer state {name!r} of a parameter has shape {tuple(value.shape)}, "
                                 f"the parameter {tuple(shape)} (another model)")


def restore_training_state(ckpt: Mapping[str, Any], *, model: nn.Module, optimizer, scheduler,
                           scaler) -> int:
    """Load model, optimizer, scheduler, scaler and RNG states from a checkpoint of
    :func:`training_state`; returns its step. All or nothing: the entries are checked
    first (every key and shape), and a load that still fails midway is undone. Raises
    ``ValueError`` saying what does not fit, with nothing changed."""
    if not isinstance(ckpt, Mapping):
        raise ValueError(f"a training checkpoint is a dict, got {type(ckpt).__name__}")
    missing = [k for k in ("model", "optimizer", "scheduler", "scaler", "step") if k not in ckpt]
    if missing:
        raise ValueError(f"it is not a training checkpoint: no {', '.join(missing)} entr"
                         f"{'y' if len(missing) == 1 else 'ies'} (model.pt holds weights only; resume from checkpoint.pt)")
    step = ckpt["step"]
    if isinstance(step, torch.Tensor) and step.numel() == 1:
        step = step.item()
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"its step entry must be an integer >= 0, got {step!r}")
    state = extract_state_dict(ckpt["model"])
    _check_model_state(model, state)
    _check_optimizer_state(optimizer, ckpt["optimizer"])
    for name in ("scheduler", "scaler"):
        if not isinstance(ckpt[name], Mapping):
            raise ValueError(f"its {name} entry is not a state dict")
    parts = {"optimizer": optimizer, "scheduler": scheduler, "scaler": scaler}
    before = {name: copy.deepcopy(part.state_dict()) for name, part in parts.items()}
    weights, rng = {k: v.detach().clone() for k, v in model.state_dict().items()}, capture_rng_state()
    try:
        model.load_state_dict(state, strict=True)
        for name, part in parts.items():
            part.load_state_dict(ckpt[name])
        if "rng" in ckpt:
            restore_rng_state(ckpt["rng"])
    except Exception as exc:
        model.load_state_dict(weights, strict=True)
        for name, part in parts.items():
            part.load_state_dict(before[name])
        restore_rng_state(rng)
        raise ValueError(f"it does not fit this run ({type(exc).__name__}: {exc}); nothing was changed") from None
    return int(step)


def parameter_digest(module: nn.Module) -> str:
    """SHA-256 of every parameter and buffer (names, dtypes, bytes): equal digests
    mean bitwise-equal states (used to check that DDP ranks agree)."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(f"{name}{t.dtype}".encode())  # the same digest as two updates
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes()
                 if t.numel() else b"")
    return h.hexdigest()


def _plain(value: Any) -> Any:
    """A value as a checkpoint's config stores it (tuples as lists, paths as strings)."""
    return list(value) if isinstance(value, tuple) else str(value) if isinstance(value, Path) else value


def config_dict(namespace: Any) -> Dict[str, Any]:
    """``vars(namespace)`` with paths as strings and tuples as lists (what a checkpoint stores)."""
    return {k: _plain(v) for k, v in vars(namespace).items()}
