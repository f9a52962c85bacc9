"""Loading published checkpoints (RAFT-Stereo, IGEV-Stereo, SR-Stereo) safely."""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Dict, Mapping, NamedTuple, Optional, Union

import torch
from torch import nn

__all__ = ["load_checkpoint", "LoadResult", "extract_state_dict"]

Source = Union[str, Path, Mapping[str, torch.Tensor]]


class LoadResult(NamedTuple):
    """What :func:`load_checkpoint` did.

    ``edge_estimator``: the ``edge_estimator.*`` entries of an SR-Stereo
    checkpoint with the prefix removed (load them into
    :class:`stepreg.dape.EdgeEstimator`), or None; ``missing`` / ``unexpected``:
    key lists from ``load_state_dict`` (empty with ``strict=True``).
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


def _read(source: Source) -> Dict[str, torch.Tensor]:
    if isinstance(source, Mapping):
        return extract_state_dict(source)
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise ValueError(
            f"refusing to load {path}: it needs arbitrary pickled code to unpickle, which "
            f"stepreg never executes (torch.load weights_only=True said: {str(err).splitlines()[0]})"
        ) from None
    return extract_state_dict(obj)


def load_checkpoint(model: nn.Module, source: Source, *, strict: bool = True) -> LoadResult:
    """Load a checkpoint into ``model`` (our classes or upstream-structured ones).

    Args:
        model: the model; attach the SRU first (``attach_sru``) when the
            checkpoint carries SR-Stereo's ``unnet.*`` weights.
        source: a path (read with ``torch.load(weights_only=True,
            map_location="cpu")``: a file that needs pickled code is refused,
            never executed) or a state dict.
        strict: as ``load_state_dict``; missing or unexpected keys are listed by
            name in the error.

    Key mapping: ``module.`` prefixes left by DataParallel/DDP are stripped;
    SR-Stereo's ``unnet.*`` go to the attached SRU (``sru.*``); its
    ``edge_estimator.*`` are returned in :class:`LoadResult` for
    :class:`stepreg.dape.EdgeEstimator`. SR-Stereo's released code lacks its
    feature-extractor file, so a full SR-Stereo checkpoint is loaded assuming
    IGEV-Stereo's structure for everything but ``unnet`` and ``edge_estimator``.
    """
    state = _read(source)
    mapped: Dict[str, torch.Tensor] = {}
    edge: Dict[str, torch.Tensor] = {}
    for key, value in state.items():
        while key.startswith("module."):
            key = key[len("module."):]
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
    if strict and (missing or unexpected):
        raise ValueError(
            f"checkpoint does not match {type(model).__name__}: "
            f"{len(missing)} missing key(s) {missing[:20]}{' ...' if len(missing) > 20 else ''}; "
            f"{len(unexpected)} unexpected key(s) {unexpected[:20]}{' ...' if len(unexpected) > 20 else ''}"
        )
    return LoadResult(edge or None, missing, unexpected)
