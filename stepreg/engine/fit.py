"""The one training loop every program trains through: :func:`fit`, :func:`~stepreg.engine.train_step`
over the deterministic batch stream, with hooks after every step (progress, logs, checkpoints)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from .config import TrainConfig
from .data import StepBatchSampler, UnreadableSample, collate
from .recipe import build_optimizer, make_scaler
from .step import StepResult, train_step

__all__ = ["fit", "FitResult", "LossLog", "Hook"]

#: A callback after each training step: ``hook(step, result)``.
Hook = Callable[[int, StepResult], None]


@dataclass
class FitResult:
    """What :func:`fit` did: the last step reached, whether a stop was requested before
    ``steps``, the wall time of the loop (hooks included) and the time spent in hooks."""

    step: int
    stopped: bool
    seconds: float
    seconds_in_hooks: float

    @property
    def seconds_training(self) -> float:
        return self.seconds - self.seconds_in_hooks


@dataclass
class LossLog:
    """A hook that keeps the mean of every loss part (and of ``skipped``, the share
    of skipped steps) over windows that close at the steps divisible by ``every``:
    ``rows`` = ``[{"step": s, "total": ..., "init": ..., ...}, ...]``, one row per
    window (:meth:`flush` closes a shorter one)."""

    every: int = 1
    rows: List[Dict[str, float]] = field(default_factory=list)
    _window: Dict[str, List[float]] = field(default_factory=dict)

    def __call__(self, step: int, result: StepResult) -> None:
        for key, value in {**result.parts, "skipped": float(result.skipped)}.items():
            self._window.setdefault(key, []).append(value)
        if step % max(1, self.every) == 0:
            self.flush(step)

    def flush(self, step: int) -> None:
        """Close the current window (no-op when it is empty)."""
        if self._window:
            self.rows.append({"step": step, **{k: float(np.mean(v)) for k, v in self._window.items()}})
            self._window = {}


def fit(
    module: nn.Module,
    dataset: Dataset,
    cfg: TrainConfig,
    *,
    device: Union[str, torch.device] = "cpu",
    optimizer: Optional[torch.optim.Optimizer] = None,
    scheduler: Any = None,
    scaler: Optional["torch.amp.GradScaler"] = None,
    params: Optional[Sequence[nn.Parameter]] = None,
    sampler: Optional[StepBatchSampler] = None,
    net: Optional[nn.Module] = None,
    hooks: Sequence[Hook] = (),
    stop: Optional[Callable[[], bool]] = None,
) -> FitResult:
    """Train ``module`` (a :class:`~stepreg.engine.TrainingModule`) for ``cfg.steps``
    steps of :func:`~stepreg.engine.train_step`.

    Args:
        dataset: items addressed by ``(epoch, index)`` keys
            (:class:`~stepreg.engine.data.TrainingSet`).
        optimizer, scheduler: given together (a resumed run's), or neither: then the
            upstream recipe is built from ``cfg`` over ``params`` (default: every
            parameter of ``module`` that requires grad).
        scaler: fp16 loss scaling (default :func:`~stepreg.engine.recipe.make_scaler`).
        sampler: the batch stream (its ``start_step`` says where the run starts; DDP
            ranks pass their share); default one process from step 0 with ``cfg.seed``.
        net: what runs the forward when it differs from ``module`` (DDP around it).
        hooks: called as ``hook(step, result)`` after every step, in order.
        stop: polled before every step (``train_step``'s ``stop_requested``); the
            loop ends after a step whose result says stop.

    Raises :class:`~stepreg.engine.step.NonFiniteLossError` on a non-finite loss
    unless ``cfg.skip_nonfinite``; :class:`~stepreg.engine.data.UnreadableSample` naming the
    file when an item cannot be read; ``TypeError`` when ``cfg`` is not a
    ``TrainConfig``; ``ValueError`` for only one of optimizer and scheduler.
    """
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    device = torch.device(device)
    if optimizer is None or scheduler is None:
        if optimizer is not None or scheduler is not None:
            raise ValueError("pass both optimizer and scheduler, or neither (then cfg builds them)")
        params = [p for p in module.parameters() if p.requires_grad] if params is None else list(params)
        optimizer, scheduler = build_optimizer(params, cfg.lr, cfg.steps, weight_decay=cfg.weight_decay,
                                               warmup=cfg.warmup, extra_steps=cfg.extra_steps)
    scaler = make_scaler(device, cfg.amp) if scaler is None else scaler
    if sampler is None:
        sampler = StepBatchSampler(len(dataset), cfg.batch_size, seed=cfg.seed, num_steps=cfg.steps)
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.num_workers,
                        pin_memory=device.type == "cuda", collate_fn=collate)
    net = module if net is None else net
    step, stopped, in_hooks = sampler.start_step, False, 0.0
    t0 = time.perf_counter()
    for batch in loader:
        unreadable = tuple(batch.pop("unreadable", ()))
        if "left" not in batch:  # an item could not be read (TrainingSet without skip_unreadable)
            raise UnreadableSample(unreadable[0])
        if not cfg.use_edges:
            batch.pop("edge", None)
        result = train_step(net, batch, cfg, optimizer=optimizer, scheduler=scheduler, scaler=scaler, device=device,
                            stop_requested=bool(stop()) if stop is not None else False)
        result.unreadable = unreadable
        step += 1
        t_hooks = time.perf_counter()
        for hook in hooks:
            hook(step, result)
        in_hooks += time.perf_counter() - t_hooks
        if result.stop:
            stopped = step < cfg.steps
            break
    return FitResult(step, stopped, time.perf_counter() - t0, in_hooks)
