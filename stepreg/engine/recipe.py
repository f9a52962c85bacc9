"""The upstream training recipe (docs/programs.md, "Train") and the run's module modes:
AdamW + OneCycleLR, frozen BatchNorm, device choice, autocast, loss scaling, eval mode."""
from __future__ import annotations

import contextlib
import warnings
from typing import Any, Iterator, Optional, Union

import torch
from torch import nn

from stepreg import _checks

__all__ = ["AMP_MODES", "freeze_bn", "eval_mode", "build_optimizer", "fast_forward", "select_device", "available", "autocast",
           "make_scaler"]

#: The ``--amp`` values: off, float16 or bfloat16 autocast.
AMP_MODES = ("off", "fp16", "bf16")


def freeze_bn(module: nn.Module) -> int:
    """Put every BatchNorm of ``module`` in eval mode, as upstream's trainers do after
    ``model.train()`` (the affine parameters still train). Returns the count."""
    norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.eval()
    return len(norms)


def build_optimizer(parameters, lr: float, steps: int, *, weight_decay: float = 1e-5, eps: float = 1e-8,
                    extra_steps: int = 100, warmup: float = 0.01):
    """Upstream's recipe: ``AdamW(lr, weight_decay, eps)`` and
    ``OneCycleLR(lr, steps + extra_steps, pct_start=warmup, cycle_momentum=False,
    anneal_strategy="linear")``. Returns ``(optimizer, scheduler)``.

    ``extra_steps`` is upstream's ``+ 100`` (0: anneal to almost zero at the last step);
    ``warmup``, the fraction of the schedule rising from ``lr / 25`` to ``lr``.

    Examples:
        >>> import torch
        >>> from stepreg.engine.recipe import build_optimizer
        >>> w = torch.nn.Parameter(torch.zeros(3))
        >>> optimizer, scheduler = build_optimizer([w], 2e-3, 100, warmup=0.25, extra_steps=0)
        >>> round(optimizer.param_groups[0]["lr"] / 2e-3, 3)  # starts at lr / 25
        0.04
    """
    lr = _checks.positive("lr", lr)
    steps = _checks.integer("steps", steps, low=1)
    extra_steps = _checks.integer("extra_steps", extra_steps, low=0)
    warmup = _checks.number("warmup", warmup, low=0.0, high=1.0, low_open=True, high_open=True)
    optimizer = torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay, eps=eps)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, lr, steps + max(extra_steps, 1), pct_start=warmup, cycle_momentum=False, anneal_strategy="linear"
    )
    return optimizer, scheduler


def fast_forward(scheduler: Any, step: int) -> None:
    """Put a freshly built scheduler at ``step`` of its own plan, setting the
    optimizer's learning rate to the plan's value there."""
    scheduler.last_epoch = step - 1
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()": intended here
        warnings.simplefilter("ignore", UserWarning)
        scheduler.step()


def select_device(choice: str = "auto", amp: Optional[str] = None) -> torch.device:
    """``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``; ``ValueError`` when CUDA
    is asked for but missing, or ``amp`` (if given) does not work on the device."""
    _checks.one_of("device", choice, ("auto", "cpu", "cuda"))
    device = available(choice if choice != "auto" else "cuda" if torch.cuda.is_available() else "cpu")
    return device if amp is None else _check_amp(amp, device)


def available(device: Union[str, torch.device]) -> torch.device:
    """``device`` as a ``torch.device``; ``ValueError`` when it is not a device, or a CUDA one
    where CUDA is not available (checked once, where a program picks its device)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device must be 'cpu', 'cuda' or a torch.device, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} is CUDA, but CUDA is not available")
    return dev


def _check_amp(amp: str, device: Union[str, torch.device]) -> torch.device:
    """``device`` as a ``torch.device``, checked to run ``amp``."""
    device = torch.device(device)
    if amp not in AMP_MODES:
        raise ValueError(f"amp must be one of {AMP_MODES}, got {amp!r}")
    if amp == "fp16" and device.type == "cpu":
        raise ValueError("amp 'fp16' needs CUDA; on CPU use 'bf16' or 'off'")
    return device


def autocast(device: Union[str, torch.device], amp: str = "off"):
    """``torch.autocast`` for ``amp`` in ``{"off", "fp16", "bf16"}`` (CPU: bf16 or off)."""
    device = _check_amp(amp, device)
    if amp == "off":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.float16 if amp == "fp16" else torch.bfloat16)


def make_scaler(device: Union[str, torch.device], amp: str = "off") -> "torch.amp.GradScaler":
    """A ``GradScaler``, enabled only for fp16 (bf16 and fp32 need no loss scaling)."""
    device = _check_amp(amp, device)
    return torch.amp.GradScaler(device.type, enabled=amp == "fp16")


@contextlib.contextmanager
def eval_mode(*modules: Optional[nn.Module]) -> Iterator[None]:
    """Put ``modules`` (None entries are skipped) in eval mode for the ``with`` block,
    then restore every submodule's own flag (BatchNorms frozen by :func:`freeze_bn`
    stay frozen)."""
    saved = [(m, m.training) for module in modules if module is not None for m in module.modules()]
    for module in modules:
        if module is not None:
            module.eval()
    try:
        yield
    finally:
        for m, training in saved:
            m.training = training
