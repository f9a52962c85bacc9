"""Argument checks shared by the public functions: wrong types raise ``TypeError``,
bad values and shapes ``ValueError``, each naming the argument."""
from __future__ import annotations

import functools
import math
from typing import Any, Callable, Sequence, TypeVar

import torch

F = TypeVar("F", bound=Callable[..., Any])


def _first_tensor(values: Sequence[Any]) -> torch.Tensor | None:
    for v in values:
        if isinstance(v, torch.Tensor):
            return v
        if isinstance(v, (list, tuple)) and v and isinstance(v[0], torch.Tensor):
            return v[0]
    return None


def float32_inside(fn: F) -> F:
    """Run ``fn`` with autocast off on the device of its first tensor argument: a loss computes in
    float32 whatever autocast region it is called from (as the docs promise), and ops autocast
    refuses (CUDA's ``binary_cross_entropy``) run."""
    @functools.wraps(fn)
    def inner(*args: Any, **kwargs: Any) -> Any:
        first = _first_tensor([*args, *kwargs.values()])
        if first is None or first.device.type not in ("cpu", "cuda", "xpu", "mps") \
                or not torch.is_autocast_enabled(first.device.type):  # (meta tensors: no autocast)
            return fn(*args, **kwargs)
        with torch.autocast(first.device.type, enabled=False):
            return fn(*args, **kwargs)
    return inner  # type: ignore[return-value]


def number(name: str, value: object, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, high_open: bool = False, allow_inf: bool = False) -> float:
    """``value`` as a float, checked: a real number (``TypeError`` otherwise; bools are
    not numbers here), not NaN, finite unless ``allow_inf``, and within
    ``[low, high]`` (``low_open`` / ``high_open`` exclude the bound) — ``ValueError``
    naming ``name`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a real number, got {value!r} of type {type(value).__name__}")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low:g}, got {value!r}")
    if high is not None and (value > high or (high_open and value == high)):
        raise ValueError(f"{name} must be {'<' if high_open else '<='} {high:g}, got {value!r}")
    return value


def positive(name: str, value: object, *, allow_inf: bool = False) -> float:
    """A finite (or, with ``allow_inf``, infinite) real number > 0."""
    return number(name, value, low=0.0, low_open=True, allow_inf=allow_inf)


def non_negative(name: str, value: object) -> float:
    """A finite real number >= 0."""
    return number(name, value, low=0.0)


def integer(name: str, value: object, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int, checked: an ``int`` (``TypeError`` otherwise; bools and
    floats such as ``3.0`` are not ints here) within ``[low, high]`` (``ValueError``
    naming ``name`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {value!r} of type {type(value).__name__}")
    if low is not None and value < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high}, got {value!r}")
    return int(value)


def integers(name: str, value: object, length: int, *, low: int | None = None) -> tuple[int, ...]:
    """``value`` as a tuple of ``length`` ints, each >= ``low``: a list or tuple of ints
    (``TypeError`` otherwise, for the sequence or any entry), of that length and
    range (``ValueError`` otherwise); the messages name ``name`` and show all of ``value``."""
    if not isinstance(value, (list, tuple)):
        raise TypeError(f"{name} must be a tuple of {length} ints, got {value!r} of type {type(value).__name__}")
    if any(isinstance(v, bool) or not isinstance(v, int) for v in value):
        raise TypeError(f"{name} must hold ints, got {value!r}")
    if len(value) != length:
        raise ValueError(f"{name} must have {length} entries, got {value!r}")
    if low is not None and any(v < low for v in value):
        raise ValueError(f"{name} entries must be >= {low}, got {value!r}")
    return tuple(int(v) for v in value)


def boolean(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {value!r} of type {type(value).__name__}")
    return value


def one_of(name: str, value: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def real(name: str, x: object, what: str = "a tensor") -> torch.Tensor:
    """``x`` itself when it is a real (not complex) tensor; ``TypeError`` naming ``name`` otherwise.
    The one type rule of every tensor argument: a complex tensor would otherwise reach a loss as
    its real part (torch's ``ComplexHalf``/``discards the imaginary part`` warnings at best)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be {what}, got {type(x).__name__}")
    if x.is_complex():
        raise TypeError(f"{name} must be a real tensor, got dtype {x.dtype}: pass the disparity itself "
                        f"(e.g. x.real or x.abs()), not a complex tensor")
    return x


def image_map(name: str, x: object, channels: int = 1) -> torch.Tensor:
    """Check a ``[B, channels, H, W]`` tensor (``TypeError`` if not a real tensor, ``ValueError`` if another shape)."""
    real(name, x, f"a [B, {channels}, H, W] tensor")
    if x.dim() != 4 or x.shape[1] != channels:
        fix = ""
        if x.dim() == 3 and channels == 1:
            fix = f": a [B, H, W] map gets its channel with {name}.unsqueeze(1)"
        elif x.dim() == 3 and x.shape[0] == channels:
            fix = f": one [{channels}, H, W] image gets its batch dimension with {name}.unsqueeze(0)"
        raise ValueError(f"{name} must be a [B, {channels}, H, W] tensor, got shape {tuple(x.shape)}{fix}")
    return x


def target_map(name: str, x: object) -> torch.Tensor:
    """A ground-truth map as [B,1,H,W]: ``x`` itself, or a [B,H,W] one with its channel added
    (a view), as the masks are taken; the rest as :func:`image_map`."""
    if isinstance(x, torch.Tensor) and x.dim() == 3:
        real(name, x)
        return x.unsqueeze(1)
    return image_map(name, x)


def compute_dtype(*tensors: torch.Tensor | None) -> torch.dtype:
    """float64 when any input is float64, else float32 (half inputs are computed in float32)."""
    return torch.float64 if any(t is not None and t.dtype == torch.float64 for t in tensors) else torch.float32


def broadcasts_to(name: str, x: object, ref_name: str, ref: torch.Tensor) -> torch.Tensor:
    """Check that ``x`` broadcasts to ``ref``'s shape *unchanged*: ``x`` may have fewer
    or size-1 dimensions, but combining the two must never give a shape ``ref`` does
    not have (``[B,1,H,W]`` with ``[B,H,W]`` would silently give ``[B,B,H,W]``).
    ``TypeError`` if ``x`` is not a real tensor, ``ValueError`` naming both shapes otherwise."""
    real(name, x)
    try:
        shape = torch.broadcast_shapes(x.shape, ref.shape)
    except RuntimeError:
        shape = None
    if shape != ref.shape:
        raise ValueError(f"{name} has shape {list(x.shape)}, which does not broadcast to {ref_name}'s shape "
                         f"{list(ref.shape)} (combined: {list(shape) if shape is not None else 'incompatible'})")
    return x


def same_shape(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    """``ValueError`` naming both shapes unless equal, with the fix when one lacks a size-1 dimension."""
    if x.shape != ref.shape:
        raise ValueError(f"{name} has shape {list(x.shape)} but {ref_name} has shape {list(ref.shape)}"
                         + _missing_dim(name, x.shape, ref.shape) + _missing_dim(ref_name, ref.shape, x.shape))


def _missing_dim(name: str, shape: torch.Size, other: torch.Size) -> str:
    """``": name.unsqueeze(i)"`` when ``shape`` is ``other`` less one of its size-1 dimensions."""
    i = dropped_singleton(other, shape)
    return "" if i is None else f": add the missing dimension with {name}.unsqueeze({i})"


def dropped_singleton(longer: torch.Size, shorter: torch.Size) -> int | None:
    """The index of the size-1 dimension of ``longer`` whose removal gives ``shorter``, or None."""
    for i in range(len(longer)):
        if longer[i] == 1 and len(shorter) + 1 == len(longer) \
                and tuple(longer[:i]) + tuple(longer[i + 1:]) == tuple(shorter):
            return i
    return None


def valid_mask(valid: torch.Tensor | None, like: torch.Tensor, name: str = "valid") -> torch.Tensor | None:
    """A mask (bool or float) of ``like``'s shape, a [B,H,W] one for a [B,1,H,W] map brought to
    [B,1,H,W]; None stays None. The one mask rule of every loss."""
    if valid is None:
        return None
    real(name, valid, "a tensor or None")
    if like.dim() == 4 and like.shape[1] == 1 and valid.dim() == 3:
        valid = valid.unsqueeze(1)
    if valid.shape != like.shape:
        raise ValueError(f"{name} must have shape {list(like.shape)} (or [B,H,W] for a [B,1,H,W] map), "
                         f"got {list(valid.shape)}")
    return valid


def as_bool_mask(valid: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """valid >= 0.5 as bool (the upstream convention); all true when None."""
    if valid is None:
        return torch.ones(like.shape, dtype=torch.bool, device=like.device)
    if valid.dtype == torch.bool:
        return valid
    return valid >= 0.5
