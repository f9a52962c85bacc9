"""Training building blocks for RAFT-Stereo / IGEV-Stereo with stepreg's objectives.

``examples/train.py`` and ``examples/dape.py`` are thin programs over these
functions; use them from your own scripts too:

* models and objectives: :func:`build_model` (model name + config preset),
  :func:`build_objective` (objective name -> :class:`Objective`: the
  :class:`~stepreg.StepwiseConfig`, whether an SRU is attached, ``m``),
  :func:`prepare_model` (both, SRU attached), :func:`restore_weights`
  (published or stepreg checkpoints);
* the upstream recipe: :func:`build_optimizer` (AdamW + OneCycleLR),
  :func:`freeze_bn`, :func:`autocast`, :func:`make_scaler`;
* one optimisation step: :class:`TrainingModule` (model + optional DAPE edge
  estimator, one forward -> everything the losses need), :func:`compute_losses`
  and :func:`train_step` (GradScaler, gradient clipping at 1.0, non-finite
  detection agreed across DDP ranks);
* data: :func:`build_dataset`, :func:`build_augmentor`, :class:`TrainingSet`
  (augmentation, DAPE edges and sparsification drawn from seeds derived from
  ``(seed, epoch, index)``) and :class:`StepBatchSampler` (the global batch of
  every step a pure function of ``(seed, step)``, split across DDP ranks), so
  that a resumed run sees exactly the data stream of an uninterrupted one;
* checkpoints: :func:`save_checkpoint` (atomic: temporary file, fsync,
  ``os.replace``), :func:`load_training_checkpoint`, :func:`restore_training_state`,
  :func:`capture_rng_state` / :func:`restore_rng_state`.

Objective names (``OBJECTIVES``):

=============  ===============================================================
``baseline``   ``StepwiseConfig.baseline``: the upstream L1 sequence loss
               (IGEV-Stereo: with its SmoothL1 init term and max_disp 192)
``ros``        ``StepwiseConfig.paper`` with DCB off (``h=None``): ROS targets only
``ros_dcb``    ``StepwiseConfig.paper``: ROS + DCB (the paper's objective)
``sru``        ``StepwiseConfig.paper`` + the Stepwise Regression Unit attached
``reference``  ``StepwiseConfig.reference`` + SRU: the authors' released SR-Stereo
=============  ===============================================================

``m`` is 5 for RAFT-Stereo and 2 for IGEV-Stereo unless given; the paper
preset uses ``max_disp`` 700 for RAFT-Stereo and 192 for IGEV-Stereo (the
reference preset keeps its 192).
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import random
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset, Sampler

from stepreg.adapters import attach_sru, load_checkpoint, wrap
from stepreg.adapters.checkpoint import extract_state_dict, read_checkpoint
from stepreg.adapters.wrapper import StepwiseOutput
from stepreg.distributed import CountReduce, mean_count
from stepreg.losses import MODEL_DEFAULTS, StepwiseConfig, stepwise_loss

__all__ = [
    "MODELS",
    "OBJECTIVES",
    "DATASETS",
    "DEFAULT_M",
    "Objective",
    "config_presets",
    "default_preset",
    "build_model",
    "model_multiple",
    "build_objective",
    "prepare_model",
    "restore_weights",
    "freeze_bn",
    "build_optimizer",
    "select_device",
    "autocast",
    "make_scaler",
    "TrainingModule",
    "check_sru_m",
    "compute_losses",
    "StepResult",
    "NonFiniteLossError",
    "train_step",
    "build_dataset",
    "build_augmentor",
    "TrainingSet",
    "StepBatchSampler",
    "derive_seed",
    "capture_rng_state",
    "restore_rng_state",
    "save_checkpoint",
    "load_training_checkpoint",
    "restore_training_state",
    "parameter_digest",
]

MODELS = ("raft_stereo", "igev_stereo")
DEFAULT_M = {name: values["m"] for name, values in MODEL_DEFAULTS.items()}

OBJECTIVES: Dict[str, str] = {
    "baseline": "StepwiseConfig.baseline(model): the upstream L1 sequence loss "
                "(IGEV-Stereo: with its SmoothL1 init term and max_disp 192); no SRU",
    "ros": "StepwiseConfig.paper(model, h=None): ROS targets, DCB off; no SRU",
    "ros_dcb": "StepwiseConfig.paper(model): ROS + DCB, the paper's objective; no SRU",
    "sru": "StepwiseConfig.paper(model) + the Stepwise Regression Unit attached (attach_sru)",
    "reference": "StepwiseConfig.reference(model) + SRU attached: the authors' released SR-Stereo",
}

DATASETS = ("synthetic", "synthetic_target", "sceneflow", "kitti2012", "kitti2015", "middlebury", "eth3d")
SYNTHETIC = ("synthetic", "synthetic_target")
SPARSE_DATASETS = ("kitti2012", "kitti2015", "middlebury", "eth3d")
AMP_MODES = ("off", "fp16", "bf16")
SPARSIFY_MODES = ("fresh", "fixed")

RAFT_PRESETS = ("sceneflow", "middlebury", "eth3d", "realtime", "instance_norm", "tiny")
IGEV_PRESETS = ("default", "tiny")


def _check_model_name(model: str) -> str:
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    return model


# --------------------------------------------------------------------------- models
def config_presets(model: str) -> Tuple[str, ...]:
    """The config presets of ``model``'s config class (``RAFTStereoConfig`` /
    ``IGEVStereoConfig`` classmethods), ``"tiny"`` included."""
    return RAFT_PRESETS if _check_model_name(model) == "raft_stereo" else IGEV_PRESETS


def default_preset(model: str) -> str:
    """The preset of the published checkpoints: ``"sceneflow"`` (RAFT-Stereo) or ``"default"`` (IGEV-Stereo)."""
    return "sceneflow" if _check_model_name(model) == "raft_stereo" else "default"


def build_model(model: str, preset: Optional[str] = None) -> nn.Module:
    """A fresh ``RAFTStereo`` or ``IGEVStereo`` from a config preset.

    Args:
        model: ``"raft_stereo"`` or ``"igev_stereo"``.
        preset: one of :func:`config_presets` (default :func:`default_preset`).
    """
    _check_model_name(model)
    preset = default_preset(model) if preset is None else preset
    if preset not in config_presets(model):
        raise ValueError(f"preset must be one of {config_presets(model)} for {model}, got {preset!r}")
    if model == "raft_stereo":
        from stepreg.adapters.raft_stereo import RAFTStereo, RAFTStereoConfig

        return RAFTStereo(getattr(RAFTStereoConfig, preset)())
    from stepreg.adapters.igev_stereo import IGEVStereo, IGEVStereoConfig

    return IGEVStereo(getattr(IGEVStereoConfig, preset)())


def model_multiple(model: nn.Module) -> int:
    """What H and W of the input must be divisible by: 32 for IGEV-Stereo, and for
    RAFT-Stereo the stride of its coarsest GRU, ``2 ** (n_downsample + n_gru_layers - 1)``."""
    from stepreg.adapters.wrapper import model_kind

    cfg = getattr(model, "config", None) or getattr(model, "args", None)
    if model_kind(model) == "igev_stereo":
        return 32
    n_down = int(getattr(cfg, "n_downsample", 2))
    n_gru = int(getattr(cfg, "n_gru_layers", 3))
    return 2 ** (n_down + n_gru - 1)


@dataclass(frozen=True)
class Objective:
    """What an objective name means: ``config`` for :func:`stepreg.stepwise_loss`,
    ``sru`` (attach the Stepwise Regression Unit) and its ``m``."""

    name: str
    config: StepwiseConfig
    sru: bool
    m: float


def build_objective(name: str, model: str, m: Optional[float] = None) -> Objective:
    """Map an objective name (see the module docstring) to an :class:`Objective`.

    Args:
        name: one of ``OBJECTIVES``.
        model: ``"raft_stereo"`` (m = 5, paper max_disp 700) or ``"igev_stereo"``
            (m = 2, max_disp 192).
        m: overrides the clip-range unit (for the loss and the SRU).
    """
    _check_model_name(model)
    if name not in OBJECTIVES:
        raise ValueError(f"objective must be one of {tuple(OBJECTIVES)}, got {name!r}")
    m = DEFAULT_M[model] if m is None else m
    if isinstance(m, bool) or not isinstance(m, (int, float)) or not (math.isfinite(m) and m > 0):
        raise ValueError(f"m must be a positive finite number, got {m!r}")
    m = float(m)
    if name == "baseline":
        config = StepwiseConfig.baseline(model, m=m)
    elif name == "ros":
        config = StepwiseConfig.paper(model, m=m, h=None)
    elif name in ("ros_dcb", "sru"):
        config = StepwiseConfig.paper(model, m=m)
    else:
        config = StepwiseConfig.reference(model, m=m)
    return Objective(name, config, name in ("sru", "reference"), m)


def prepare_model(model: str, preset: Optional[str], objective: Union[str, Objective],
                  m: Optional[float] = None) -> Tuple[nn.Module, Objective]:
    """:func:`build_model` + :func:`build_objective`, with the SRU attached
    (``model.sru``) when the objective has one. Returns ``(model, objective)``."""
    net = build_model(model, preset)
    obj = objective if isinstance(objective, Objective) else build_objective(objective, model, m)
    if obj.sru:
        attach_sru(net, m=obj.m)
    return net, obj


def restore_weights(model: nn.Module, source: Union[str, Path, Mapping[str, torch.Tensor]]):
    """Load a published checkpoint (RAFT-Stereo, IGEV-Stereo, SR-Stereo) or a
    stepreg training checkpoint into ``model`` via
    :func:`stepreg.adapters.load_checkpoint`.

    Every key must match, except that an attached SRU may be missing from the
    checkpoint (``sru.*``: it starts fresh, e.g. SR-Stereo fine-tuning from a
    RAFT-Stereo checkpoint). Returns the :class:`~stepreg.adapters.LoadResult`
    (its ``edge_estimator`` holds SR-Stereo's DAPE estimator weights, if any).
    Raises ``ValueError`` naming the offending keys otherwise.
    """
    return load_checkpoint(model, source, allow_missing=("sru.",))


def freeze_bn(module: nn.Module) -> int:
    """Put every BatchNorm of ``module`` (1d/2d/3d, SyncBatchNorm) in eval mode, as
    upstream's trainers do after ``model.train()``: running statistics are used
    and not updated; the affine parameters still train. (Upstream IGEV-Stereo
    freezes only its BatchNorm2d layers; this freezes all.) Returns the count."""
    count = 0
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()
            count += 1
    return count


def build_optimizer(parameters, lr: float, steps: int, *, weight_decay: float = 1e-5, eps: float = 1e-8):
    """Upstream's recipe: ``AdamW(lr, weight_decay, eps)`` and
    ``OneCycleLR(lr, steps + 100, pct_start=0.01, cycle_momentum=False,
    anneal_strategy="linear")``. Returns ``(optimizer, scheduler)``."""
    if not (isinstance(lr, (int, float)) and lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be a positive finite number, got {lr!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    optimizer = torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay, eps=eps)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, lr, steps + 100, pct_start=0.01, cycle_momentum=False, anneal_strategy="linear"
    )
    return optimizer, scheduler


def select_device(choice: str = "auto", amp: Optional[str] = None) -> torch.device:
    """``"auto"`` (CUDA when available, else CPU), ``"cpu"`` or ``"cuda"``;
    ``ValueError`` when CUDA is asked for but missing, or when ``amp`` (one of
    ``AMP_MODES``, if given) does not work on the chosen device (fp16 needs CUDA)."""
    if choice not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {choice!r}")
    if choice == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' but CUDA is not available")
    device = torch.device("cuda" if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()) else "cpu")
    if amp is not None:
        _check_amp(amp, device)
    return device


def _check_amp(amp: str, device: torch.device) -> None:
    if amp not in AMP_MODES:
        raise ValueError(f"amp must be one of {AMP_MODES}, got {amp!r}")
    if amp == "fp16" and device.type == "cpu":
        raise ValueError("amp 'fp16' needs CUDA; on CPU use 'bf16' or 'off'")


def autocast(device: Union[str, torch.device], amp: str = "off"):
    """``torch.autocast`` for ``amp`` in ``{"off", "fp16", "bf16"}`` (CPU: bf16 or off)."""
    device = torch.device(device)
    _check_amp(amp, device)
    if amp == "off":
        return contextlib.nullcontext()
    dtype = torch.float16 if amp == "fp16" else torch.bfloat16
    return torch.autocast(device_type=device.type, dtype=dtype)


def make_scaler(device: Union[str, torch.device], amp: str = "off") -> "torch.amp.GradScaler":
    """A ``GradScaler``, enabled only for fp16 (bf16 and fp32 need no loss scaling)."""
    device = torch.device(device)
    _check_amp(amp, device)
    return torch.amp.GradScaler(device.type, enabled=amp == "fp16")


def check_sru_m(model: nn.Module, config: StepwiseConfig) -> None:
    """Raise ``ValueError`` when an attached SRU bounds the updates with another
    ``m`` than the objective's targets (``|Δ| <= 1.5 m`` must be the same m as
    the low-resolution targets' ``clip(…, ±1.5 m)``)."""
    sru = getattr(model, "sru", None)
    m = getattr(sru, "m", None)
    if m is not None and float(m) != float(config.m):
        raise ValueError(
            f"the attached SRU has m={float(m):g} but the objective has m={config.m:g}: build both with the same m "
            f"(attach_sru(model, m={config.m:g}) or StepwiseConfig.<preset>(..., m={float(m):g}))"
        )


# --------------------------------------------------------------------------- one step
class TrainingModule(nn.Module):
    """One training forward: the stereo model (through :func:`stepreg.adapters.wrap`)
    and, optionally, DAPE's edge estimator.

    ``forward(left, right, iters)`` returns ``(StepwiseOutput, edge_pred or None)``.
    With ``config`` (the objective it will be trained with) an attached SRU's
    ``m`` is checked against the objective's (:func:`check_sru_m`).
    The estimator reads, as :func:`stepreg.dape.edge_estimator_loss` recommends,
    IGEV-Stereo's full-resolution ``init`` disparity (not detached: the
    estimator loss also trains the init path, as the authors' code) or
    RAFT-Stereo's final prediction, detached, plus the left image scaled to
    [-1, 1]. Wrap this module in DDP: all parameters (SRU, estimator) are
    registered submodules.
    """

    def __init__(self, model: nn.Module, estimator: Optional[nn.Module] = None, *,
                 config: Optional[StepwiseConfig] = None) -> None:
        super().__init__()
        if config is not None:
            check_sru_m(model, config)
        self.net = wrap(model)
        self.estimator = estimator

    @property
    def model(self) -> nn.Module:
        return self.net.model

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 12):
        out = self.net(left, right, iters=iters)
        edge = None
        if self.estimator is not None:
            disp = out.init if out.init is not None else out.preds[-1].detach()
            edge = self.estimator(disp, 2.0 * (left / 255.0) - 1.0)
        return out, edge


def compute_losses(
    out: StepwiseOutput,
    gt: torch.Tensor,
    valid: Optional[torch.Tensor],
    config: StepwiseConfig,
    *,
    pseudo_edge: Optional[torch.Tensor] = None,
    edge_weight: float = 1.0,
    edge_t: float = 0.25,
    edge_pred: Optional[torch.Tensor] = None,
    estimator_weight: float = 1.0,
    count_reduce: CountReduce = None,
) -> Dict[str, torch.Tensor]:
    """Every loss term of one step, float32 scalars: ``total``, ``init``, ``clip``,
    ``full`` (:func:`stepreg.stepwise_loss`), ``edge`` (DAPE's
    :func:`~stepreg.dape.edge_aware_loss` on init + predictions against
    ``pseudo_edge`` with background threshold ``edge_t``, times
    ``edge_weight``; 0 without pseudo edges) and
    ``estimator`` (:func:`~stepreg.dape.edge_estimator_loss` of ``edge_pred``
    against the ground truth's edges, times ``estimator_weight``; 0 without).
    ``count_reduce`` goes to every loss (:func:`stepreg.distributed.mean_count` under DDP).
    """
    parts = stepwise_loss(out.preds, gt, valid, init=out.init, prevs=out.prevs, deltas=out.deltas,
                          config=config, count_reduce=count_reduce)
    zero = torch.zeros((), device=gt.device)
    edge = zero
    if pseudo_edge is not None:
        from stepreg.dape import edge_aware_loss

        edge = edge_weight * edge_aware_loss(out.preds, pseudo_edge, init=out.init, t=edge_t,
                                             count_reduce=count_reduce)
    est = zero
    if edge_pred is not None:
        from stepreg.dape import edge_estimator_loss

        est = estimator_weight * edge_estimator_loss(edge_pred, gt, valid, max_disp=config.max_disp,
                                                     count_reduce=count_reduce)
    return {"total": parts.total + edge + est, "init": parts.init, "clip": parts.clip, "full": parts.full,
            "edge": edge, "estimator": est}


class NonFiniteLossError(RuntimeError):
    """A step produced a non-finite loss (or gradient norm); ``parts`` holds the loss values."""

    def __init__(self, message: str, parts: Dict[str, float]) -> None:
        super().__init__(message)
        self.parts = parts


@dataclass
class StepResult:
    """What :func:`train_step` did: loss parts (floats; averaged over ranks, which
    with ``mean_count`` equals the whole batch's loss), the gradient norm before
    clipping, the learning rate used, whether the step was skipped (non-finite),
    and the stop flag agreed over ranks (see ``stop_requested``)."""

    parts: Dict[str, float]
    grad_norm: float
    lr: float
    skipped: bool = False
    stop: bool = False


def _to_device(batch: Mapping[str, Any], device: torch.device) -> Dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def train_step(
    module: nn.Module,
    batch: Mapping[str, Any],
    *,
    config: StepwiseConfig,
    optimizer: torch.optim.Optimizer,
    scheduler,
    scaler: "torch.amp.GradScaler",
    iters: int,
    device: Union[str, torch.device],
    amp: str = "off",
    edge_weight: float = 1.0,
    edge_t: float = 0.25,
    estimator_weight: float = 1.0,
    max_grad_norm: float = 1.0,
    skip_nonfinite: bool = False,
    stop_requested: bool = False,
    count_reduce: CountReduce = mean_count,
) -> StepResult:
    """One optimisation step, upstream's order: zero_grad, forward (autocast),
    losses (float32), ``scaler.scale(loss).backward()``, ``unscale_``, clip the
    gradient norm to ``max_grad_norm``, ``scaler.step``, ``scheduler.step``,
    ``scaler.update``.

    Args:
        module: a :class:`TrainingModule`, or DDP around one.
        batch: ``left``, ``right`` [B,3,H,W] (0..255), ``disp`` [B,1,H,W],
            ``valid`` [B,1,H,W]; optional ``edge`` (DAPE pseudo labels: adds the
            edge-aware term).
        config: the objective; iters: updates per forward.
        edge_weight, estimator_weight: coefficients of the DAPE terms.
        edge_t: the edge-aware term's background threshold (pseudo-edge
            values ``<= edge_t`` are supervised; the authors' 0.25).
        skip_nonfinite: on a non-finite loss (or, without fp16 loss scaling, a
            non-finite gradient norm) skip the step (no parameter update; the
            scheduler still advances) instead of raising :class:`NonFiniteLossError`.
        stop_requested: this rank's stop flag (e.g. Ctrl-C seen); under DDP it is
            agreed over ranks in the same collective as the losses and returned
            in :attr:`StepResult.stop`, so every rank stops at the same step.
        count_reduce: passed to every loss; :func:`stepreg.distributed.mean_count`
            (the default) is the identity without a process group and makes a
            step on N ranks equal one step of one process on the whole batch.

    The decision to skip/stop is the same on every rank: the non-finite flags
    are summed over ranks before anyone calls backward.
    """
    device = torch.device(device)
    b = _to_device(batch, device)
    optimizer.zero_grad(set_to_none=True)
    with autocast(device, amp):
        out, edge_pred = module(b["left"], b["right"], iters=iters)
    parts = compute_losses(out, b["disp"], b.get("valid"), config, pseudo_edge=b.get("edge"),
                           edge_weight=edge_weight, edge_t=edge_t, edge_pred=edge_pred, estimator_weight=estimator_weight,
                           count_reduce=count_reduce)
    names = list(parts)
    stats = torch.stack([parts[k].detach().float() for k in names]
                        + [(~torch.isfinite(parts["total"].detach())).float(),
                           torch.tensor(float(stop_requested), device=device)])
    if _is_distributed():
        dist.all_reduce(stats, op=dist.ReduceOp.SUM)
        world = dist.get_world_size()
        stats[: len(names)] /= world
    values = stats.tolist()
    floats = dict(zip(names, values[: len(names)]))
    nonfinite, stop = values[len(names)] > 0, values[len(names) + 1] > 0
    lr = float(optimizer.param_groups[0]["lr"])
    if nonfinite:
        return _nonfinite(floats, lr, optimizer, scheduler, skip_nonfinite, stop, "loss")
    scaler.scale(parts["total"]).backward()
    scaler.unscale_(optimizer)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_grad_norm))
    if not math.isfinite(grad_norm) and not scaler.is_enabled():
        return _nonfinite(floats, lr, optimizer, scheduler, skip_nonfinite, stop, "gradient norm")
    scaler.step(optimizer)
    scheduler.step()
    scaler.update()
    return StepResult(floats, grad_norm, lr, False, stop)


def _nonfinite(floats, lr, optimizer, scheduler, skip, stop, what) -> StepResult:
    optimizer.zero_grad(set_to_none=True)
    if not skip:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in floats.items())
        raise NonFiniteLossError(f"non-finite {what} ({shown})", floats)
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": intended here
        warnings.simplefilter("ignore", UserWarning)
        scheduler.step()
    return StepResult(floats, float("nan"), lr, True, stop)


# --------------------------------------------------------------------------- data
def derive_seed(*keys: int) -> int:
    """A 63-bit seed from integer keys (``numpy.random.SeedSequence``)."""
    return int(np.random.SeedSequence([int(k) & 0xFFFFFFFFFFFFFFFF for k in keys]).generate_state(1, np.uint64)[0] >> 1)


def build_dataset(
    name: str,
    root: Optional[Union[str, Path]] = None,
    *,
    split: str = "train",
    size: Sequence[int] = (64, 128),
    num_samples: int = 1000,
    seed: int = 0,
    edge_root: Optional[Union[str, Path]] = None,
    max_disp: Optional[float] = None,
) -> Dataset:
    """A dataset by name, raw (no augmentation).

    Args:
        name: one of ``DATASETS``: ``synthetic`` (the procedural source domain,
            :meth:`~stepreg.data.SyntheticStereo.source_domain`),
            ``synthetic_target`` (its target domain), ``sceneflow``,
            ``kitti2012``, ``kitti2015``, ``middlebury`` (MiddEval3 F), ``eth3d``.
        root: the dataset folder (required for the real ones; ignored by synthetic).
        split: ``"train"`` or ``"val"``: the synthetic sets draw held-out scenes
            for ``"val"`` (other seeds); SceneFlow uses its TEST split; the other
            real sets have one split (hold samples out with :func:`holdout_split`).
        size: (H, W) of the synthetic scenes (their disparity range scales with W).
        num_samples: synthetic dataset length.
        seed: synthetic scene seed.
        edge_root: DAPE pseudo labels (real sets: the readers' ``edge_root``;
            synthetic sets: see :class:`TrainingSet`).
        max_disp: readers' ground-truth limit.

    Raises ``FileNotFoundError`` for missing data and ``ValueError`` for bad arguments.
    """
    from stepreg.data import ETH3D, KITTI, Middlebury, SceneFlow, SyntheticStereo

    if name not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {name!r}")
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    if name in SYNTHETIC:
        size = (int(size[0]), int(size[1]))
        base_seed = seed if split == "train" else seed + 1_000_003
        if name == "synthetic":
            return SyntheticStereo.source_domain(num_samples, size=size, seed=base_seed)
        return SyntheticStereo.target_domain(num_samples, size=size, seed=base_seed + 1)
    if root is None:
        raise ValueError(f"dataset {name!r} needs a root folder (--root)")
    kwargs: Dict[str, Any] = dict(edge_root=edge_root, max_disp=max_disp)
    if name == "sceneflow":
        return SceneFlow(root, split="train" if split == "train" else "test", **kwargs)
    if name in ("kitti2012", "kitti2015"):
        return KITTI(root, year=int(name[-4:]), **kwargs)
    if name == "middlebury":
        return Middlebury(root, **kwargs)
    return ETH3D(root, **kwargs)


def holdout_split(dataset: Dataset, num_val: int) -> Tuple[Dataset, Dataset]:
    """``(train, val)``: the last ``num_val`` samples held out (at least one stays for training)."""
    from torch.utils.data import Subset

    n = len(dataset)
    if n < 2:
        return dataset, dataset
    k = max(1, min(int(num_val), n - 1))
    return Subset(dataset, range(n - k)), Subset(dataset, range(n - k, n))


def build_augmentor(crop: Sequence[int], sparse: bool):
    """Upstream-style augmentation to a ``crop`` (H, W): dense
    :class:`~stepreg.data.StereoAugmentor` or sparse
    :class:`~stepreg.data.SparseStereoAugmentor` (real sets, sparsified labels)."""
    from stepreg.data import SparseStereoAugmentor, StereoAugmentor

    crop = (int(crop[0]), int(crop[1]))
    if min(crop) < 8:
        raise ValueError(f"crop must be at least 8 x 8, got {crop}")
    cls = SparseStereoAugmentor if sparse else StereoAugmentor
    return cls(crop, min_scale=-0.2, max_scale=0.4)


def _sample_name(dataset: Dataset, index: int) -> Optional[str]:
    """Name of item ``index`` without loading it, where the dataset allows."""
    from torch.utils.data import Subset

    from stepreg.data import SyntheticStereo

    if isinstance(dataset, Subset):
        return _sample_name(dataset.dataset, dataset.indices[index])
    if isinstance(dataset, SyntheticStereo):
        return f"synthetic/{int(index) % len(dataset):06d}"
    records = getattr(dataset, "records", None)
    if records is not None:
        return records[index].name
    return None


class TrainingSet(Dataset):
    """Deterministic training items around a raw dataset.

    Items are addressed by ``(epoch, index)`` (what :class:`StepBatchSampler`
    yields; a plain int means epoch 0). Everything random is drawn from seeds
    derived from the keys, never from global state, so an item is the same in
    every process, worker and run:

    * augmentation: ``numpy.random.default_rng(SeedSequence([seed, epoch, index]))``;
    * DAPE sparsification (:func:`stepreg.dape.sparsify`, needs edges):
      ``"fixed"``: one mask per sample (generator seeded by ``(seed, index)``),
      drawn at native resolution before augmentation (use a sparse augmentor);
      ``"fresh"``: a new mask per load (``(seed, epoch, index)``), after augmentation.

    Args:
        base: a raw dataset (items as :mod:`stepreg.data` produces).
        augmentor: ``callable(sample, rng=...)`` or None.
        seed: base seed.
        edge_root: pseudo labels for datasets whose items carry no ``"edge"``
            (the synthetic sets): the 8/16-bit PNG ``edge_root / f"{name}.png"``
            per item (``name`` e.g. ``"synthetic/000012"``); checked to exist.
        sparsify, sparsify_t, sparsify_keep: see above.

    Items: ``left``, ``right``, ``disp``, ``valid`` and, with edges, ``edge``.
    """

    KEYS = ("left", "right", "disp", "valid", "edge")

    def __init__(self, base: Dataset, *, augmentor: Optional[Callable] = None, seed: int = 0,
                 edge_root: Optional[Union[str, Path]] = None, sparsify: Optional[str] = None,
                 sparsify_t: float = 0.25, sparsify_keep: float = 0.5) -> None:
        if sparsify not in (None,) + SPARSIFY_MODES:
            raise ValueError(f"sparsify must be None or one of {SPARSIFY_MODES}, got {sparsify!r}")
        self.base, self.augmentor, self.seed = base, augmentor, int(seed)
        self.edge_root = None if edge_root is None else Path(edge_root)
        self.sparsify, self.sparsify_t, self.sparsify_keep = sparsify, float(sparsify_t), float(sparsify_keep)
        if self.edge_root is not None:
            if not self.edge_root.is_dir():
                raise FileNotFoundError(f"no such directory: {self.edge_root}")
            for i in sorted({0, len(base) - 1}):
                name = _sample_name(base, i)
                if name is not None and not (self.edge_root / f"{name}.png").is_file():
                    raise FileNotFoundError(f"no pseudo label for sample {name}: {self.edge_root / (name + '.png')}")

    def __len__(self) -> int:
        return len(self.base)

    def _sparsify(self, sample: dict, seed: int) -> None:
        from stepreg.data.datasets import sparsify_sample

        sparsify_sample(sample, t=self.sparsify_t, keep=self.sparsify_keep,
                        generator=torch.Generator().manual_seed(seed))

    def __getitem__(self, key) -> dict:
        epoch, index = (0, key) if isinstance(key, int) else (int(key[0]), int(key[1]))
        sample = dict(self.base[index])
        if "edge" not in sample and self.edge_root is not None:
            from stepreg.data.datasets import read_edge_map

            sample["edge"] = read_edge_map(self.edge_root / f"{sample['name']}.png", sample["disp"].shape[-2:])
        if self.sparsify == "fixed":
            self._sparsify(sample, derive_seed(self.seed, index, 2))
        if self.augmentor is not None:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, epoch, index]))
            sample = self.augmentor(sample, rng=rng)
        if self.sparsify == "fresh":
            self._sparsify(sample, derive_seed(self.seed, epoch, index, 1))
        out = {k: sample[k] for k in self.KEYS if k in sample}
        out["valid"] = out["valid"].bool()
        return out


class StepBatchSampler(Sampler):
    """The batches of a run, one per optimisation step, deterministic in ``(seed, step)``.

    Epoch ``e`` is the permutation ``torch.randperm(n)`` drawn from a generator
    seeded by ``(seed, e)``; step ``s`` takes the global batch
    ``perm[b*B:(b+1)*B]`` of epoch ``s // (n // B)``, ``b = s % (n // B)``
    (the last incomplete batch of an epoch is dropped) and yields this rank's
    contiguous share ``[rank*B/W, (rank+1)*B/W)`` as ``(epoch, index)`` keys
    (see :class:`TrainingSet`). It plays DistributedSampler's role, but a run
    resumed at ``start_step`` sees exactly the stream of an uninterrupted one,
    and the union of the ranks' batches is the batch a single process would
    see with the whole batch size.

    Args:
        num_samples: dataset length; batch_size: the *global* batch B
            (divisible by world_size); seed; num_steps: total steps of the run;
        start_step: first step to yield; rank, world_size: this process's share.
    """

    def __init__(self, num_samples: int, batch_size: int, *, seed: int, num_steps: int, start_step: int = 0,
                 rank: int = 0, world_size: int = 1, shuffle: bool = True) -> None:
        if batch_size < 1 or batch_size % world_size:
            raise ValueError(f"batch_size ({batch_size}) must be a positive multiple of world_size ({world_size})")
        if num_samples < batch_size:
            raise ValueError(f"the dataset has {num_samples} samples, fewer than the batch size {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
        self.num_samples, self.batch_size, self.seed = int(num_samples), int(batch_size), int(seed)
        self.num_steps, self.start_step = int(num_steps), int(start_step)
        self.rank, self.world_size, self.shuffle = int(rank), int(world_size), bool(shuffle)
        self.batches_per_epoch = self.num_samples // self.batch_size
        self._perm: Tuple[int, Optional[torch.Tensor]] = (-1, None)

    def _permutation(self, epoch: int) -> torch.Tensor:
        if self._perm[0] != epoch:
            if self.shuffle:
                g = torch.Generator().manual_seed(derive_seed(self.seed, epoch, 3))
                perm = torch.randperm(self.num_samples, generator=g)
            else:
                perm = torch.arange(self.num_samples)
            self._perm = (epoch, perm)
        return self._perm[1]

    def global_batch(self, step: int) -> List[Tuple[int, int]]:
        """The ``(epoch, index)`` keys of the whole batch of ``step``."""
        epoch, b = divmod(int(step), self.batches_per_epoch)
        idx = self._permutation(epoch)[b * self.batch_size:(b + 1) * self.batch_size]
        return [(epoch, int(i)) for i in idx]

    def state_dict(self) -> Dict[str, int]:
        return {"seed": self.seed, "batch_size": self.batch_size, "num_samples": self.num_samples,
                "start_step": self.start_step}

    def __iter__(self) -> Iterator[List[Tuple[int, int]]]:
        share = self.batch_size // self.world_size
        for step in range(self.start_step, self.num_steps):
            keys = self.global_batch(step)
            yield keys[self.rank * share:(self.rank + 1) * share]

    def __len__(self) -> int:
        return max(0, self.num_steps - self.start_step)


# --------------------------------------------------------------------------- checkpoints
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
