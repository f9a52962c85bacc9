"""Loading published checkpoints (RAFT-Stereo, IGEV-Stereo, SR-Stereo) safely."""
from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Any, Dict, Mapping, NamedTuple, Optional, Sequence, Union

import torch
from torch import nn

from .spec import unwrap

__all__ = ["load_checkpoint", "LoadResult", "extract_state_dict", "read_checkpoint", "strip_module_prefix"]

Source = Union[str, Path, Mapping[str, torch.Tensor]]


class LoadResult(NamedTuple):
    """What :func:`load_checkpoint` did: ``edge_estimator``, an SR-Stereo checkpoint's
    ``edge_estimator.*`` entries without the prefix (for :class:`stepreg.dape.EdgeEstimator`), or
    None; ``missing`` / ``unexpected``: key lists from ``load_state_dict``."""

    edge_estimator: Optional[Dict[str, torch.Tensor]]
    missing: list
    unexpected: list


def extract_state_dict(obj) -> Dict[str, torch.Tensor]:
    """The tensor dict of a loaded checkpoint: a bare state dict, or one nested
    under ``"model"`` / ``"state_dict"`` (stepreg's training checkpoints)."""
    if isinstance(obj, Mapping):
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return dict(obj)
        for key in ("model", "state_dict", "model_state_dict"):
            if key in obj and isinstance(obj[key], Mapping):
                return extract_state_dict(obj[key])
    raise ValueError(
        f"checkpoint holds no state dict (got {type(obj).__name__} with keys "
        f"{list(obj)[:8] if isinstance(obj, Mapping) else '-'})"
    )


def read_checkpoint(path: Union[str, Path], what: str = "checkpoint") -> Any:
    """The object stored in a checkpoint file, read on the CPU with
    ``torch.load(weights_only=True)``: tensors, containers and plain values only.

    Raises:
        FileNotFoundError: no such file (the message names ``what`` and the path).
        ValueError: the file needs code to unpickle (refused, never executed, naming the global),
            or it is no readable PyTorch checkpoint (empty, truncated, ...: the message says which).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    if path.stat().st_size == 0:
        raise ValueError(f"cannot read {what} {path}: the file is empty (0 bytes); it was not written or "
                         f"copied completely: save or download it again")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - every failure becomes one ValueError naming the file
        text = str(err)
        found = _CODE_NEEDED.search(text) if isinstance(err, pickle.UnpicklingError) else None
        if found:
            raise ValueError(
                f"refusing to load {what} {path}: the file needs code to unpickle (it asks for the global "
                f"{found.group(1) or found.group(2)}), and stepreg never runs code from a checkpoint; use a file "
                f"that holds only tensors and plain values, e.g. one saved with torch.save(model.state_dict(), path)"
            ) from None
        raise ValueError(f"cannot read {what} {path}: {_unreadable(path, err)}") from None


# torch's weights-only unpickler names what it refused: "GLOBAL posix.system ..." or
# "Trying to call reduce for unrecognized function <fn> [which belongs to ...]"
_CODE_NEEDED = re.compile(r"GLOBAL (\S+)|unrecognized function (.+?)(?: which belongs|$)", re.M)
_ZIP_MAGIC = b"PK\x03\x04"
_ZIP_END = b"PK\x05\x06"  # end-of-central-directory record: the last thing written to a zip
_TORCH_ADVICE = ("weights_only", "Weights only load failed", "Check the documentation", "Please file an issue",
                 "This is an internal miniz error", "If you are seeing this error", "trusted source")


def _unreadable(path: Path, err: Exception) -> str:
    """Why ``torch.load`` could not read ``path``: what the file is (from its first and last
    bytes) and torch's reason without its advice (which may suggest ``weights_only=False``)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(0, size - 65_557))  # the end record sits in the last 22 + 65535 bytes
        tail = f.read()
    kept = [s.strip() for s in re.split(r"(?<=\.)\s+|\n+", str(err))
            if s.strip() and not any(a in s for a in _TORCH_ADVICE)]  # torch's advice may say weights_only=False
    reason = " ".join(kept)[:300] or type(err).__name__
    if head.startswith(_ZIP_MAGIC):
        if _ZIP_END not in tail:
            return ("truncated zip archive (the format torch.save writes): its end is missing, so the file was "
                    "not written or copied completely; save or download it again")
        return f"a zip archive, but not a readable PyTorch checkpoint ({reason})"
    if head[:1] == b"\x80":  # pickle PROTO opcode: torch.save's legacy (non-zip) format starts so
        if isinstance(err, EOFError) or "unexpected EOF" in str(err):  # in the pickle / in a tensor's data
            return ("truncated legacy (pickle) checkpoint: the data ends early, so the file was not written "
                    "or copied completely; save or download it again")
        return f"a pickle, but not a PyTorch checkpoint written by torch.save ({reason})"
    return (f"not a PyTorch checkpoint (neither a zip archive nor a legacy pickle; it begins with "
            f"{head!r})")


def strip_module_prefix(state_dict: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """The state dict with every leading ``module.`` (DataParallel/DDP's, possibly repeated when
    wrappers were nested) removed from each key."""
    return {re.sub(r"^(?:module\.)+", "", key): value for key, value in state_dict.items()}


def load_checkpoint(model: nn.Module, source: Source, *, strict: bool = True,
                    allow_missing: Sequence[str] = ()) -> LoadResult:
    """Load a checkpoint into ``model`` (our classes or upstream-structured ones), all or nothing:
    ``module.`` prefixes stripped, SR-Stereo's ``unnet.*`` onto the attached SRU (``sru.*``), its
    ``edge_estimator.*`` returned in :class:`LoadResult`.

    Args:
        model: the model (a wrapper's inner module is loaded); attach the SRU first when the
            checkpoint carries ``unnet.*``.
        source: a path (read as :func:`read_checkpoint`) or a state dict.
        strict: as ``load_state_dict``; a shape that differs from the model's is an error either way.
        allow_missing: key prefixes that may be missing even with ``strict`` (e.g. ``("sru.",)``).

    Raises:
        FileNotFoundError, ValueError: as :func:`read_checkpoint` for a path.
        ValueError: ``unnet.*`` but no SRU attached; with ``strict``, keys missing (outside
            ``allow_missing``) or unexpected; a shape that differs. It names the keys (and
            shapes), and ``model`` is left unchanged.
    """
    model = unwrap(model)
    state = strip_module_prefix(extract_state_dict(source if isinstance(source, Mapping) else read_checkpoint(source)))
    if "sru" not in model._modules and any(key.startswith("unnet.") for key in state):
        raise ValueError(
            "the checkpoint carries SR-Stereo's SRU weights (unnet.*): attach the SRU "
            "first (stepreg.adapters.attach_sru(model)), then load"
        )
    edge = {key[len("edge_estimator."):]: value for key, value in state.items() if key.startswith("edge_estimator.")}
    mapped = {("sru." + key[len("unnet."):] if key.startswith("unnet.") else key): value
              for key, value in state.items() if not key.startswith("edge_estimator.")}
    missing, unexpected, wrong_shape = _compare(model, mapped)
    not_allowed = [k for k in missing if not k.startswith(tuple(allow_missing))]
    problems = []
    if strict and not_allowed:
        problems.append(f"{len(not_allowed)} missing key(s) {_some(not_allowed)}")
    if strict and unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s) {_some(unexpected)}")
    if wrong_shape:
        problems.append(f"{len(wrong_shape)} key(s) with another shape (checkpoint vs model) {_some(wrong_shape, 8)}")
    if problems:
        advice = ("build the model with the configuration the checkpoint was trained with" if wrong_shape else
                  "pass strict=False to load the keys that match, or allow_missing=(prefix, ...) for parts "
                  "that may start fresh")
        raise ValueError(f"checkpoint does not match {type(model).__name__}, nothing was loaded: "
                         f"{'; '.join(problems)}; {advice}")
    result = model.load_state_dict(mapped, strict=False)
    return LoadResult(edge or None, list(result.missing_keys), list(result.unexpected_keys))


def _compare(model: nn.Module, state: Mapping[str, torch.Tensor]):
    """``(missing, unexpected, wrong_shape)`` of ``state`` against ``model`` by the rules of
    ``load_state_dict`` (a BatchNorm's ``num_batches_tracked`` may be absent, a 1-element 1-D
    tensor fills a 0-D one, lazy parameters take any shape)."""
    expected, modules = model.state_dict(), dict(model.named_modules(remove_duplicate=False))
    missing = [k for k in expected if k not in state and not (
        k.rpartition(".")[2] == "num_batches_tracked"
        and isinstance(modules.get(k.rpartition(".")[0]), nn.modules.batchnorm._BatchNorm))]
    unexpected = [k for k in state if k not in expected]
    wrong_shape = []
    for key, value in state.items():
        target = expected.get(key)
        if target is None or nn.parameter.is_lazy(target):
            continue
        fits = value.shape == target.shape or (target.dim() == 0 and value.dim() == 1 and value.numel() > 0)
        if not fits:
            wrong_shape.append(f"{key}: {tuple(value.shape)} vs {tuple(target.shape)}")
    return missing, unexpected, wrong_shape


def _some(items: Sequence[str], most: int = 20) -> str:
    return f"{list(items[:most])}{' ...' if len(items) > most else ''}"
