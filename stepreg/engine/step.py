"""One optimisation step: the training forward (:class:`TrainingModule`), every loss
term (:func:`compute_losses`) and the step in upstream's order (:func:`train_step`)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, Mapping, Optional, Tuple, Union

import torch
import torch.distributed as dist
from torch import nn

from stepreg.adapters import ModelSpec, wrap
from stepreg import StepwiseOutput, _checks
from stepreg.dape import edge_aware_loss, scale_image
from stepreg.distributed import CountReduce, mean_count
from stepreg import StepwiseConfig, stepwise_loss

from .config import ESTIMATOR_LOSSES, TrainConfig
from .objectives import check_sru_m
from .recipe import autocast, fast_forward

__all__ = ["TrainingModule", "compute_losses", "StepResult", "NonFiniteLossError", "train_step"]


class TrainingModule(nn.Module):
    """One training forward: the stereo model (through :func:`stepreg.adapters.wrap`)
    and, optionally, DAPE's edge estimator.

    ``forward(left, right, iters)`` returns ``(StepwiseOutput, edge_pred or None)``.
    With ``config`` (the objective it will be trained with) an attached SRU's
    ``m`` is checked against the objective's (:func:`check_sru_m`). The estimator
    reads what the family's spec says (``edge_input``): the initial disparity (not
    detached, as the authors' code) or the final prediction, detached, with the left
    image scaled to [-1, 1]. Wrap this module in DDP: every parameter is a submodule's.
    """

    def __init__(self, model: nn.Module, estimator: Optional[nn.Module] = None, *,
                 config: Optional[StepwiseConfig] = None, kind: Union[str, ModelSpec, None] = None) -> None:
        super().__init__()
        if config is not None:
            check_sru_m(model, config)
        self.net = wrap(model, kind)
        self.estimator = estimator

    @property
    def model(self) -> nn.Module:
        return self.net.model

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 12):
        out = self.net(left, right, iters=iters)
        edge = None
        if self.estimator is not None:
            disp = out.init if self.net.spec.edge_input == "init" else out.preds[-1].detach()
            edge = self.estimator(disp, scale_image(left))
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
    estimator_loss: Union[str, Callable[..., torch.Tensor]] = "authors",
    count_reduce: CountReduce = None,
) -> Dict[str, torch.Tensor]:
    """Every loss term of one step, float32 scalars: ``total``, ``init``, ``clip``,
    ``full`` (:func:`stepreg.stepwise_loss`), ``edge`` (DAPE's
    :func:`~stepreg.dape.edge_aware_loss` against ``pseudo_edge``, times ``edge_weight``;
    0 without) and ``estimator`` (``estimator_loss`` of ``edge_pred``: a name of
    ``ESTIMATOR_LOSSES`` or a callable with their signature, times ``estimator_weight``;
    0 without). ``count_reduce`` goes to every loss.
    """
    parts = stepwise_loss(out.preds, gt, valid, init=out.init, prevs=out.prevs, deltas=out.deltas,
                          config=config, count_reduce=count_reduce, return_terms=True)
    edge = est = torch.zeros((), device=gt.device)
    if pseudo_edge is not None:
        edge = edge_weight * edge_aware_loss(out.preds, pseudo_edge, init=out.init, t=edge_t,
                                             count_reduce=count_reduce)
    if edge_pred is not None:
        loss = estimator_loss if callable(estimator_loss) \
            else ESTIMATOR_LOSSES[_checks.one_of("estimator_loss", estimator_loss, tuple(ESTIMATOR_LOSSES))]
        est = estimator_weight * loss(edge_pred, gt, valid, max_disp=config.max_disp, count_reduce=count_reduce)
    return {"total": parts.total + edge + est, "init": parts.init, "clip": parts.clip, "full": parts.full,
            "edge": edge, "estimator": est}


class NonFiniteLossError(RuntimeError):
    """A step's loss (or gradient norm) was not finite; ``parts`` holds the loss values."""

    def __init__(self, message: str, parts: Dict[str, float]) -> None:
        super().__init__(message)
        self.parts = parts


@dataclass
class StepResult:
    """What :func:`train_step` did: loss parts (floats, averaged over ranks), the
    gradient norm before clipping, the learning rate used, whether the step was skipped
    (non-finite), the stop flag agreed over ranks; :func:`~stepreg.engine.fit` adds the
    messages of the batch's unreadable items that were replaced."""

    parts: Dict[str, float]
    grad_norm: float
    lr: float
    skipped: bool = False
    stop: bool = False
    unreadable: Tuple[str, ...] = ()


def train_step(
    module: nn.Module,
    batch: Mapping[str, Any],
    cfg: TrainConfig,
    *,
    optimizer: torch.optim.Optimizer,
    scheduler,
    scaler: "torch.amp.GradScaler",
    device: Union[str, torch.device] = "cpu",
    stop_requested: bool = False,
) -> StepResult:
    """One optimisation step in upstream's order: forward (autocast), losses (float32, over
    :func:`stepreg.distributed.mean_count`: a step on N ranks equals one step of one process on the
    whole batch), scaled backward, unscale, gradient clipping, optimizer, scheduler and scaler steps.

    Args:
        module: a :class:`TrainingModule`, or DDP around one.
        batch: ``left``, ``right`` [B,3,H,W] (0..255), ``disp`` [B,1,H,W],
            ``valid`` [B,1,H,W]; optional ``edge`` (DAPE pseudo labels).
        cfg: what the step computes (:class:`~stepreg.engine.TrainConfig`). With
            ``skip_nonfinite``, a non-finite loss (or, without fp16 loss scaling,
            gradient norm) skips the step (the scheduler still advances) instead of
            raising :class:`NonFiniteLossError`.
        stop_requested: this rank's stop flag; under DDP it is agreed over ranks in the
            same collective as the losses (and the non-finite flags, before anyone
            calls backward), so every rank skips and stops at the same step.
    """
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    device = torch.device(device)
    b = {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    optimizer.zero_grad(set_to_none=True)
    with autocast(device, cfg.amp):
        out, edge_pred = module(b["left"], b["right"], iters=cfg.iters)
    parts = compute_losses(out, b["disp"], b.get("valid"), cfg.objective, pseudo_edge=b.get("edge"),
                           edge_weight=cfg.edge_weight, edge_t=cfg.edge_t, edge_pred=edge_pred,
                           estimator_weight=cfg.estimator_weight, estimator_loss=cfg.estimator_loss,
                           count_reduce=mean_count)
    names = list(parts)
    stats = torch.stack([parts[k].detach().float() for k in names]
                        + [(~torch.isfinite(parts["total"].detach())).float(),
                           torch.tensor(float(stop_requested), device=device)])
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(stats, op=dist.ReduceOp.SUM)
        stats[: len(names)] /= dist.get_world_size()
    *values, nonfinite, stop = stats.tolist()
    floats, stop = dict(zip(names, values)), stop > 0
    lr = float(optimizer.param_groups[0]["lr"])
    if nonfinite > 0:
        return _nonfinite(floats, lr, optimizer, scheduler, cfg.skip_nonfinite, stop, "loss")
    scaler.scale(parts["total"]).backward()
    scaler.unscale_(optimizer)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm))
    if not math.isfinite(grad_norm) and not scaler.is_enabled():
        return _nonfinite(floats, lr, optimizer, scheduler, cfg.skip_nonfinite, stop, "gradient norm")
    scaler.step(optimizer)
    scheduler.step()
    scaler.update()
    return StepResult(floats, grad_norm, lr, False, stop)


def _nonfinite(floats, lr, optimizer, scheduler, skip, stop, what) -> StepResult:
    optimizer.zero_grad(set_to_none=True)
    if not skip:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in floats.items())
        raise NonFiniteLossError(f"non-finite {what} ({shown})", floats)
    fast_forward(scheduler, scheduler.last_epoch + 1)  # a skipped step: the scheduler still advances
    return StepResult(floats, float("nan"), lr, True, stop)
