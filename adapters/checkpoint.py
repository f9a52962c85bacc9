"""Loading published checkpoints (RAFT-Stereo, IGEV-Stereo, SR-Stereo) safely."""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Dict, Mapping, NamedTuple, Optional, Sequence, Union

import torch
from torch import nn

__all__ = ["load_checkpoint", "LoadResult", "extract_state_dict", "read_checkpoint", "strip_module_prefix"]

Source = Union[str, Path, Mapping[str, torch.Tensor]]


class LoadResult(NamedTuple):
    """What :func:`load_checkpoint` did.

    ``edge_estimator``: the ``edge_estimator.*`` entries of an SR-Stereo
    checkpoint with the prefix removed (load them into
    :class:`stepreg.dape.EdgeEstimator`), or None; ``missing`` / ``unexpected``:
    key lists from ``load_state_dict`` (with ``strict=True``: only keys under
    ``allow_missing``).
    """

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
        ValueError: the file needs arbitrary pickled code to unpickle (refused,
            never executed) or is not a readable torch file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        text = str(err)
        detail = _weights_unpickler_detail(text)
        if "Unsupported global" in text:
            raise ValueError(
                f"refusing to load {what} {path}: it needs arbitrary pickled code to unpickle, which "
                f"stepreg never executes (torch.load weights_only=True said: {detail})"
            ) from None
        raise ValueError(f"cannot read {what} {path}: not a torch checkpoint ({detail})") from None
    except Exception as err:  # truncated zip, wrong format, ...
        raise ValueError(f"cannot read {what} {path}: {str(err).splitlines()[0]}") from None


def _weights_unpickler_detail(text: str) -> str:
    """The informative line of torch's weights-only error (it is wrapped in advice)."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    for k, line in enumerate(lines):
        if "WeightsUnpickler error" in line:
            rest = line.split("WeightsUnpickler error:", 1)[-1].strip()
            return (rest or (lines[k + 1] if k + 1 < len(lines) else line)).split(". Please use")[0]
    return lines[0] if lines else "unpickling failed"


def strip_module_prefix(state_dict: Mapping[str, torch.Tensor], prefix: str = "module.") -> Dict[str, torch.Tensor]:
    """The state dict with every leading ``prefix`` (DataParallel/DDP's
    ``module.``, possibly repeated when wrappers were nested) removed from each key."""
    out: Dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        while prefix and key.startswith(prefix):
            key = key[len(prefix):]
        out[key] = value
    return out


def load_checkpoint(model: nn.Module, source: Source, *, strict: bool = True,
                    allow_missing: Sequence[str] = ()) -> LoadResult:
    """Load a checkpoint into ``model`` (our classes or upstream-structured ones).

    Args:
        model: the model; attach the SRU first (``attach_sru``) when the
            checkpoint carries SR-Stereo's ``unnet.*`` weights.
        source: a path (read with ``torch.load(weights_only=True,
            map_location="cpu")``: a file that needs pickled code is refused,
            never executed) or a state dict.
        strict: as ``load_state_dict``; missing or unexpected keys are listed by
            name in the error.
        allow_missing: key prefixes that may be missing even with ``strict``
            (e.g. ``("sru.",)``: an SRU attached for fine-tuning from a checkpoint
            without one starts fresh); they are still listed in ``missing``.

    Key mapping: ``module.`` prefixes left by DataParallel/DDP are stripped;
    SR-Stereo's ``unnet.*`` go to the attached SRU (``sru.*``); its
    ``edge_estimator.*`` are returned in :class:`LoadResult` for
    :class:`stepreg.dape.EdgeEstimator`. SR-Stereo's released code lacks its
    feature-extractor file, so a full SR-Stereo checkpoint is loaded assuming
    IGEV-Stereo's structure for everything but ``unnet`` and ``edge_estimator``.
    """
    state = strip_module_prefix(extract_state_dict(source if isinstance(source, Mapping) else read_checkpoint(source)))
    mapped: Dict[str, torch.Tensor] = {}
    edge: Dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if key.startswith("edge_estimator."):
            edge[key[len("edge_estimator."):]] = value
            continue
        if key.startswith("unnet."):
            if "sru" not in model._modules:
                raise ValueError(
                    "the checkpoint carries SR-Stereo's SRU weights (unnet.*): attach the SRU "
                    "first (stepreg.adapters.<model>.attach_sru(model)), then load"
                )
            key = "sru." + key[len("unnet."):]
        mapped[key] = value
    result = model.load_state_dict(mapped, strict=False)
    missing, unexpected = list(result.missing_keys), list(result.unexpected_keys)
    not_allowed = [k for k in missing if not k.startswith(tuple(allow_missing))]
    if strict and (not_allowed or unexpected):
        raise ValueError(
            f"checkpoint does not match {type(model).__name__}: "
            f"{len(not_allowed)} missing key(s) {not_allowed[:20]}{' ...' if len(not_allowed) > 20 else ''}; "
            f"{len(unexpected)} unexpected key(s) {unexpected[:20]}{' ...' if len(unexpected) > 20 else ''}"
        )
    return LoadResult(edge or None, missing, unexpected)
