"""The one training loop: :func:`fit` runs :func:`~stepreg.engine.train_step` over
the deterministic batch stream of a :class:`~stepreg.engine.StepBatchSampler`, with
the upstream recipe (AdamW + OneCycleLR, unless an optimizer is given), and calls
hooks after every step. ``examples/train.py``, ``examples/dape.py`` and the
experiment grid all train through it; what they do besides (logs, validation,
checkpoints, learning curves) are hooks."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from stepreg.losses import StepwiseConfig

from .data import StepBatchSampler
from .recipe import build_optimizer, make_scaler
from .step import StepResult, train_step

__all__ = ["fit", "FitResult", "LossLog", "Hook"]

Hook = Callable[[int, StepResult], None]


@dataclass
class FitResult:
    """What :func:`fit` did: the last step reached, whether a stop was requested
    (and agreed over ranks) before ``steps``, the wall time of the loop (hooks
    included) and the time spent in hooks."""

    step: int
    stopped: bool
    seconds: float
    seconds_in_hooks: float

    @property
    def seconds_training(self) -> float:
        return self.seconds - self.seconds_in_hooks


@dataclass
class LossLog:
    """A hook that keeps the mean of every loss part over windows of ``every``
    steps: ``rows`` = ``[{"step": s, "total": ..., "init": ..., ...}, ...]``, one
    row per window (the last one may be shorter); ``last`` the latest row."""

    every: int = 1
    rows: List[Dict[str, float]] = field(default_factory=list)
    _window: Dict[str, List[float]] = field(default_factory=dict)
    _steps: int = 0

    def __call__(self, step: int, result: StepResult) -> None:
        for key, value in result.parts.items():
            self._window.setdefault(key, []).append(value)
        self._window.setdefault("skipped", []).append(float(result.skipped))
        self._steps += 1
        if self._steps % max(1, self.every) == 0:
            self.flush(step)

    def flush(self, step: int) -> None:
        """Close the current window (no-op when it is empty)."""
        if self._window:
            self.rows.append({"step": step, **{k: float(np.mean(v)) for k, v in self._window.items()}})
            self._window = {}

    @property
    def last(self) -> Optional[Dict[str, float]]:
        return self.rows[-1] if self.rows else None


def fit(
    module: nn.Module,
    dataset: Dataset,
    *,
    config: StepwiseConfig,
    steps: int,
    batch_size: int,
    iters: int,
    lr: Optional[float] = None,
    weight_decay: float = 1e-5,
    warmup: float = 0.01,
    params: Optional[Sequence[nn.Parameter]] = None,
    optimizer: Optional[torch.optim.Optimizer] = None,
    scheduler: Any = None,
    scaler: Optional["torch.amp.GradScaler"] = None,
    device: Union[str, torch.device] = "cpu",
    amp: str = "off",
    seed: int = 0,
    start_step: int = 0,
    rank: int = 0,
    world_size: int = 1,
    sampler: Optional[StepBatchSampler] = None,
    num_workers: int = 0,
    net: Optional[nn.Module] = None,
    use_edges: bool = True,
    edge_weight: float = 1.0,
    edge_t: float = 0.25,
    estimator_weight: float = 1.0,
    estimator_loss: Union[str, Callable[..., torch.Tensor]] = "authors",
    skip_nonfinite: bool = False,
    hooks: Sequence[Hook] = (),
    stop: Optional[Callable[[], bool]] = None,
) -> FitResult:
    """Train ``module`` (a :class:`~stepreg.engine.TrainingModule`) from
    ``start_step`` to ``steps``.

    Args:
        module: the training module; ``net`` is what runs the forward when it
            differs (DDP around ``module``).
        dataset: items addressed by ``(epoch, index)`` keys
            (:class:`~stepreg.engine.TrainingSet`).
        config: the objective; steps: total steps of the run; batch_size: the
            global batch (split over ``world_size`` ranks); iters: updates per forward.
        lr, weight_decay, warmup, params: build the upstream recipe
            (:func:`~stepreg.engine.build_optimizer` over ``params``, default every
            parameter of ``module`` that requires grad) when ``optimizer`` and
            ``scheduler`` are not given (a resumed run passes its restored ones).
        scaler: fp16 loss scaling (default :func:`~stepreg.engine.make_scaler`).
        seed, start_step, rank, world_size: the batch stream (a pure function of
            ``(seed, step)``; a resumed run sees exactly the uninterrupted stream),
            or ``sampler``: a :class:`~stepreg.engine.StepBatchSampler` built by the
            caller (its ``start_step`` then says where the run starts).
        num_workers: DataLoader workers.
        use_edges: False drops the items' DAPE ``edge`` maps (no edge-aware term).
        edge_weight, edge_t, estimator_weight, estimator_loss, skip_nonfinite, amp, device: see
            :func:`~stepreg.engine.train_step`.
        hooks: called as ``hook(step, result)`` after every step, in order.
        stop: polled before every step; its value goes to ``train_step``'s
            ``stop_requested`` (agreed over ranks), and the loop ends after a
            step whose result says stop.

    Raises :class:`~stepreg.engine.NonFiniteLossError` on a non-finite loss
    unless ``skip_nonfinite``. Returns a :class:`FitResult`.
    """
    device = torch.device(device)
    if optimizer is None or scheduler is None:
        if optimizer is not None or scheduler is not None:
            raise ValueError("pass both optimizer and scheduler, or neither (then lr builds them)")
        if lr is None:
            raise ValueError("lr is needed to build the optimizer (or pass optimizer and scheduler)")
        params = [p for p in module.parameters() if p.requires_grad] if params is None else list(params)
        optimizer, scheduler = build_optimizer(params, lr, steps, weight_decay=weight_decay, warmup=warmup)
    scaler = make_scaler(device, amp) if scaler is None else scaler
    if sampler is None:
        sampler = StepBatchSampler(len(dataset), batch_size, seed=seed, num_steps=steps, start_step=start_step,
                                   rank=rank, world_size=world_size)
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=num_workers,
                        pin_memory=device.type == "cuda")
    net = module if net is None else net
    step, stopped, in_hooks = sampler.start_step, False, 0.0
    t0 = time.perf_counter()
    for batch in loader:
        if not use_edges:
            batch.pop("edge", None)
        result = train_step(net, batch, config=config, optimizer=optimizer, scheduler=scheduler, scaler=scaler,
                            iters=iters, device=device, amp=amp, edge_weight=edge_weight, edge_t=edge_t,
                            estimator_weight=estimator_weight, estimator_loss=estimator_loss,
                            skip_nonfinite=skip_nonfinite,
                            stop_requested=bool(stop()) if stop is not None else False)
        step += 1
        t_hooks = time.perf_counter()
        for hook in hooks:
            hook(step, result)
        in_hooks += time.perf_counter() - t_hooks
        if result.stop:
            stopped = step < steps
            break
    return FitResult(step, stopped, time.perf_counter() - t0, in_hooks)
