"""Models for the programs: a fresh one of a registered family and preset, weights
restored from checkpoints, and a whole inference model rebuilt from a checkpoint."""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import os
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch
from torch import nn

from stepreg.adapters import ModelSpec, attach_sru, load_checkpoint, model_spec
from stepreg.adapters.checkpoint import extract_state_dict, read_checkpoint, strip_module_prefix
from stepreg.dape import EdgeEstimator

from .objectives import Objective, build_objective

__all__ = ["build_model", "prepare_model", "restore_weights", "restore_with_estimator", "LoadedModel", "load_model",
           "load_estimator", "check_finite_weights", "check_saved_config", "MAX_PIXELS"]

PathLike = Union[str, "os.PathLike[str]"]


def build_model(model: Union[str, ModelSpec], preset: Optional[str] = None) -> nn.Module:
    """A freshly initialised model of a registered family (``"raft_stereo"``,
    ``"igev_stereo"``, or one registered with :func:`stepreg.adapters.register_model`)
    and one of its presets (default: the preset of the published checkpoints).
    ``ValueError`` names the valid families / presets.

    Examples:
        >>> from stepreg.engine import build_model
        >>> type(build_model("raft_stereo", "tiny")).__name__
        'RAFTStereo'
    """
    return model_spec(model).build(preset)


def prepare_model(model: Union[str, ModelSpec], preset: Optional[str], objective: Union[str, Objective],
                  m: Optional[float] = None) -> Tuple[nn.Module, Objective]:
    """:func:`build_model` + :func:`~stepreg.engine.build_objective`, with the SRU
    attached (``model.sru``) when the objective has one. Returns ``(model, objective)``."""
    net = build_model(model, preset)
    obj = objective if isinstance(objective, Objective) else build_objective(objective, model, m)
    if obj.sru:
        attach_sru(net, m=obj.m)
    return net, obj


def check_finite_weights(state: Mapping[str, Any], where: str = "the checkpoint") -> None:
    """``ValueError`` when a floating-point tensor of ``state`` holds NaN or infinity
    (the weights of a run that diverged): a model built from them predicts NaN."""
    bad = [k for k, t in state.items()
           if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise ValueError(f"{where} has non-finite values (NaN or infinity) in {len(bad)} of {len(state)} tensors, "
                         f"e.g. {bad[0]}: its weights are broken (a training run that diverged?); use an earlier "
                         "checkpoint")


#: The largest width, height or crop side a saved config may hold (KITTI: 1242, Middlebury F: 2988).
MAX_PIXELS = 16384
_SAVED_FIELDS = {  # the saved config's fields that the programs read: (check, what it must be)
    "model": (lambda v: isinstance(v, str), "a model family name"),
    "config": (lambda v: isinstance(v, str), "a preset name"),
    "objective": (lambda v: isinstance(v, str), "an objective name"),
    "m": (lambda v: _number(v) and 0 < v <= 1000, "a positive number of pixels (at most 1000)"),
    "scene_width": (lambda v: _number(v) and 8 <= v <= MAX_PIXELS, f"a width in pixels in [8, {MAX_PIXELS}]"),
    "crop": (lambda v: isinstance(v, (list, tuple)) and len(v) == 2 and all(_integer(x) and 1 <= x <= MAX_PIXELS
                                                                             for x in v),
             f"two integers [H, W] in [1, {MAX_PIXELS}]"),
    "seed": (lambda v: _integer(v) and 0 <= v < 2 ** 63, "a non-negative integer"),
}


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_saved_config(saved: Any, where: str = "the checkpoint") -> Dict[str, Any]:
    """The run config a stepreg checkpoint saved, checked: ``ValueError`` when it is not a
    dict or a field the programs read holds a value of the wrong type, arity or range
    (``crop = [32]``, ``scene_width = 1e9``); ``None`` fields count as absent. Returns it."""
    if not isinstance(saved, dict):
        raise ValueError(f"{where}'s saved config is a {type(saved).__name__}, not a dict of settings")
    for key, (ok, what) in _SAVED_FIELDS.items():
        value = saved.get(key)
        if value is not None and not ok(value):
            raise ValueError(f"{where}'s saved config has {key} = {value!r}, which is not {what}: the checkpoint's "
                             "config is damaged (pass the settings as flags to a program that takes them, or "
                             "rewrite the config)")
    return saved


def restore_weights(model: nn.Module, source: Union[str, Path, Mapping[str, torch.Tensor]]):
    """Load a published or stepreg checkpoint into ``model``
    (:func:`stepreg.adapters.load_checkpoint`): every key must match, except that an
    attached SRU may be missing (``sru.*`` starts fresh). Returns the
    :class:`~stepreg.adapters.checkpoint.LoadResult`. Raises ``ValueError`` naming the
    offending keys, or when the weights are not finite; ``model`` is then unchanged.
    """
    if not isinstance(source, Mapping):
        source = read_checkpoint(source)
    check_finite_weights(extract_state_dict(source), "the checkpoint")
    return load_checkpoint(model, source, allow_missing=("sru.",))


def restore_with_estimator(model: nn.Module, path: PathLike) -> Tuple[Optional[nn.Module], Dict[str, Any]]:
    """:func:`restore_weights` from the checkpoint at ``path`` (read once); returns
    ``(the DAPE edge estimator it carries or None, the run's saved config or {})``.
    Raises ``FileNotFoundError``, or ``ValueError`` when the weights or the estimator do
    not fit or are not finite, or the saved config is damaged (:func:`check_saved_config`)."""
    saved = read_checkpoint(path)
    result = restore_weights(model, saved)
    entry = saved.get("edge_estimator") if isinstance(saved, dict) else None
    estimator = None
    if entry or result.edge_estimator:
        estimator = load_estimator(entry or result.edge_estimator)  # ValueError when its tensors do not fit
        check_finite_weights(estimator.state_dict(), f"{path}'s edge estimator")
    config = saved.get("config") if isinstance(saved, dict) else None
    return estimator, {} if config is None else dict(check_saved_config(config, path))


@dataclass
class LoadedModel:
    """What :func:`load_model` built: the model (eval mode, on the device), the
    DAPE edge estimator if the checkpoint carries one, and how it was built."""

    model: nn.Module
    estimator: Optional[nn.Module]
    name: str
    preset: str
    sru: bool
    m: float
    checkpoint: Optional[str]
    saved_config: Dict[str, Any] = field(default_factory=dict)


def load_model(
    checkpoint: Optional[Union[str, Path]] = None,
    *,
    model: Optional[str] = None,
    preset: Optional[str] = None,
    objective: Optional[str] = None,
    m: Optional[float] = None,
    device: Union[str, torch.device] = "cpu",
) -> LoadedModel:
    """Rebuild a model for inference from a checkpoint (ours or published; without one,
    random weights for smoke tests).

    Arguments left as None are taken from a stepreg checkpoint's saved run config, else
    the defaults (RAFT-Stereo, the published preset, the family's m). The SRU is attached
    when ``objective`` says so or, without one, when the checkpoint holds SRU weights
    (``sru.*`` or SR-Stereo's ``unnet.*``). Weights load strictly; a DAPE edge estimator
    is built when the checkpoint carries one.
    """
    saved: Dict[str, Any] = {}
    est_state = state = None
    if checkpoint is not None:
        obj = read_checkpoint(checkpoint)
        if isinstance(obj, dict):
            if obj.get("config") is not None and ("model" in obj or "edge_estimator" in obj):  # a stepreg checkpoint
                saved = check_saved_config(obj["config"], str(checkpoint))
            if isinstance(obj.get("edge_estimator"), dict):
                est_state = obj["edge_estimator"]
        state = strip_module_prefix(extract_state_dict(obj))
        check_finite_weights(state, str(checkpoint))
        if est_state is not None:
            check_finite_weights(est_state, f"{checkpoint}'s edge estimator")
    spec = model_spec(model or saved.get("model") or "raft_stereo")
    preset = spec.check_preset(preset or saved.get("config"))
    objective = objective or saved.get("objective")
    m = float(m if m is not None else saved.get("m") or spec.default_m)
    if objective is not None:
        sru = build_objective(objective, spec, m).sru
    else:
        sru = state is not None and any(k.startswith(("sru.", "unnet.")) for k in state)
    net = spec.build(preset)
    if sru:
        attach_sru(net, m=m)
    if state is not None:
        est_state = load_checkpoint(net, state, strict=True).edge_estimator or est_state
    estimator = load_estimator(est_state).to(device).eval() if est_state else None
    net.to(device).eval()
    return LoadedModel(net, estimator, spec.name, preset, sru, m, None if checkpoint is None else str(checkpoint),
                       saved)


def load_estimator(source: Union[PathLike, Mapping[str, Any]]) -> nn.Module:
    """An :class:`stepreg.dape.EdgeEstimator` from a file or a loaded checkpoint: an
    estimator state dict, a full SR-Stereo / stepreg checkpoint with ``edge_estimator.*``
    entries, or a checkpoint dict with an ``"edge_estimator"`` sub-dict (the image-only
    variant recognised by its 3-channel ``layer1.conv1.weight``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: no estimator weights in it, or they do not match.
    """
    name = "estimator" if isinstance(source, Mapping) else f"estimator {source}"
    obj = source if isinstance(source, Mapping) else read_checkpoint(source, "estimator")
    if isinstance(obj, Mapping) and isinstance(obj.get("edge_estimator"), Mapping):
        obj = obj["edge_estimator"]
    state = strip_module_prefix(extract_state_dict(obj))
    state = {k[len("edge_estimator."):]: v for k, v in state.items() if k.startswith("edge_estimator.")} or state
    conv = state.get("layer1.conv1.weight")
    est = EdgeEstimator("rgb" if conv is not None and conv.dim() == 4 and conv.shape[1] == 3 else "rgb_disp")
    try:
        result = est.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(f"{name} does not fit an EdgeEstimator: {exc}") from None
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{name} holds no EdgeEstimator weights: missing {result.missing_keys[:6]}, "
            f"unexpected {result.unexpected_keys[:6]} (expected an EdgeEstimator state dict or "
            f"a checkpoint with edge_estimator.* entries)"
        )
    return est
