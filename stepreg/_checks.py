"""Argument checks shared by the public functions (shapes and values -> ValueError)."""
from __future__ import annotations

from typing import Sequence

import torch


def positive(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def non_negative(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and value >= 0):
        raise ValueError(f"{name} must be a non-negative number, got {value!r}")
    return float(value)


def one_of(name: str, value: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def disparity_map(name: str, x: torch.Tensor) -> torch.Tensor:
    """Check a [B,1,H,W] disparity map."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a tensor of shape [B,1,H,W], got {type(x).__name__}")
    if x.dim() != 4 or x.shape[1] != 1:
        raise ValueError(f"{name} must have shape [B,1,H,W], got {list(x.shape)}")
    return x


def same_shape(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if x.shape != ref.shape:
        raise ValueError(f"{name} has shape {list(x.shape)} but {ref_name} has shape {list(ref.shape)}")


def valid_mask(valid: torch.Tensor | None, gt: torch.Tensor, name: str = "valid") -> torch.Tensor | None:
    """Bring a [B,1,H,W] or [B,H,W] mask (bool or float) to [B,1,H,W]; None stays None."""
    if valid is None:
        return None
    if not isinstance(valid, torch.Tensor):
        raise ValueError(f"{name} must be a tensor or None, got {type(valid).__name__}")
    if valid.dim() == 3:
        valid = valid.unsqueeze(1)
    if valid.shape != gt.shape:
        raise ValueError(
            f"{name} must have shape [B,1,H,W] or [B,H,W] matching gt {list(gt.shape)}, got {list(valid.shape)}"
        )
    return valid


def as_bool_mask(valid: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """valid >= 0.5 as bool (the upstream convention); all true when None."""
    if valid is None:
        return torch.ones(like.shape, dtype=torch.bool, device=like.device)
    if valid.dtype == torch.bool:
        return valid
    return valid >= 0.5
