"""Run state on disk and in memory: atomic checkpoints, training checkpoints
(model, optimizer, scheduler, scaler, step, RNG states, data order, settings), RNG
seeding/capture/restore, and a parameter digest to compare processes."""
from __future__ import annotations

import contextlib
import hashlib
import os
import random
import tempfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import torch
from torch import nn

from stepreg.adapters import extract_state_dict, read_checkpoint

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
    """Write ``state`` (e.g. model, optimizer, scheduler, scaler, step, rng, data,
    config) with ``torch.save`` to a temporary file in the same folder, fsync it
    and ``os.replace`` it over ``path``: a process killed at any moment leaves
    either the previous checkpoint or the new one, never a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename durable too (best effort)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return path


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
    state = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict(),
        "step": int(step),
        "rng": capture_rng_state(),
        "data": dict(data or {}),
        "config": dict(config or {}),
    }
    state.update(extra)
    return state


def restore_training_state(ckpt: Mapping[str, Any], *, model: nn.Module, optimizer, scheduler, scaler,
                           rng: bool = True) -> int:
    """Load model, optimizer, scheduler, scaler (and RNG states) from a checkpoint
    of :func:`training_state`; returns its step."""
    model.load_state_dict(extract_state_dict(ckpt["model"]), strict=True)
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    scaler.load_state_dict(ckpt["scaler"])
    if rng and "rng" in ckpt:
        restore_rng_state(ckpt["rng"])
    return int(ckpt["step"])


def parameter_digest(module: nn.Module) -> str:
    """SHA-256 of every parameter and buffer (names, dtypes, bytes): equal digests
    mean bitwise-equal states (used to check that DDP ranks agree)."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(t.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes()
                 if t.numel() else b"")
    return h.hexdigest()


def config_dict(namespace: Any) -> Dict[str, Any]:
    """``vars(namespace)`` with paths as strings and tuples as lists (what a checkpoint stores)."""
    out = {}
    for k, v in vars(namespace).items():
        if isinstance(v, Path):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[k] = v
    return out
