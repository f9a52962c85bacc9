"""What a training run computes, in one object: :class:`TrainConfig`, read by
:func:`~stepreg.engine.train_step` and :func:`~stepreg.engine.fit`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Union

import torch

from stepreg import _checks
from stepreg.dape import edge_estimator_bce_loss, edge_estimator_loss
from stepreg import StepwiseConfig

from .recipe import AMP_MODES

__all__ = ["TrainConfig", "ESTIMATOR_LOSSES"]

#: The edge estimator's loss options: the authors' (the reference) and a class-weighted one.
ESTIMATOR_LOSSES: Dict[str, Callable[..., torch.Tensor]] = {
    "authors": edge_estimator_loss,
    "balanced": edge_estimator_bce_loss,
}


@dataclass(frozen=True)
class TrainConfig:
    """The settings of a training run that change what it computes.

    Attributes:
        objective: the stepwise objective (:class:`stepreg.StepwiseConfig`).
        steps: optimisation steps of the whole run (>= 1).
        batch_size: the global batch (split over the DDP ranks; >= 1).
        iters: updates per training forward (>= 1).
        lr, weight_decay, warmup, extra_steps: the upstream recipe
            (:func:`~stepreg.engine.recipe.build_optimizer`; ``warmup`` in (0, 1)).
        amp: ``"off"``, ``"fp16"`` (CUDA, with loss scaling) or ``"bf16"``.
        max_grad_norm: gradient clipping (> 0; upstream 1.0).
        skip_nonfinite: skip a step whose loss (or gradient norm) is not finite
            instead of raising :class:`~stepreg.engine.step.NonFiniteLossError`.
        use_edges: False drops the items' DAPE ``edge`` maps (no edge-aware term).
        edge_weight, edge_t: coefficient and background threshold of DAPE's edge-aware term.
        estimator_weight, estimator_loss: coefficient and loss of DAPE's edge
            estimator: a name of ``ESTIMATOR_LOSSES`` or a callable with their signature.
        seed: the batch stream's seed (:class:`~stepreg.engine.data.StepBatchSampler`).
        num_workers: DataLoader workers (>= 0; the items are the same either way).

    Raises ``TypeError`` for a value of the wrong type and ``ValueError`` naming the
    field for a value out of range.

    Examples:
        >>> import dataclasses
        >>> from stepreg import StepwiseConfig
        >>> cfg = TrainConfig(StepwiseConfig.paper("raft_stereo"), steps=360, batch_size=4, iters=8, lr=2e-3)
        >>> dataclasses.replace(cfg, steps=720).steps
        720
    """

    objective: StepwiseConfig
    steps: int
    batch_size: int
    iters: int
    lr: float = 2e-4
    weight_decay: float = 1e-5
    warmup: float = 0.01
    extra_steps: int = 100
    amp: str = "off"
    max_grad_norm: float = 1.0
    skip_nonfinite: bool = False
    use_edges: bool = True
    edge_weight: float = 1.0
    edge_t: float = 0.25
    estimator_weight: float = 1.0
    estimator_loss: Union[str, Callable[..., torch.Tensor]] = "authors"
    seed: int = 0
    num_workers: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.objective, StepwiseConfig):
            raise TypeError(f"objective must be a StepwiseConfig, got {type(self.objective).__name__}")
        for name, low in (("steps", 1), ("batch_size", 1), ("iters", 1), ("extra_steps", 0), ("seed", None),
                          ("num_workers", 0)):
            _checks.integer(name, getattr(self, name), low=low)
        _checks.positive("lr", self.lr)
        _checks.non_negative("weight_decay", self.weight_decay)
        _checks.number("warmup", self.warmup, low=0.0, high=1.0, low_open=True, high_open=True)
        _checks.positive("max_grad_norm", self.max_grad_norm, allow_inf=True)
        for name in ("edge_weight", "edge_t", "estimator_weight"):
            _checks.number(name, getattr(self, name))
        _checks.boolean("skip_nonfinite", self.skip_nonfinite)
        _checks.boolean("use_edges", self.use_edges)
        if not isinstance(self.amp, str):
            raise TypeError(f"amp must be a str, got {type(self.amp).__name__}")
        _checks.one_of("amp", self.amp, AMP_MODES)
        if not callable(self.estimator_loss):
            if not isinstance(self.estimator_loss, str):
                raise TypeError(f"estimator_loss must be a str or a callable, got {type(self.estimator_loss).__name__}")
            _checks.one_of("estimator_loss", self.estimator_loss, tuple(ESTIMATOR_LOSSES))
