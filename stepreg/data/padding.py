"""Padding to a multiple of the network stride (RAFT-Stereo's ``InputPadder``)."""

from __future__ import annotations

import numbers
from typing import Sequence

import torch
import torch.nn.functional as F

__all__ = ["InputPadder"]


class InputPadder:
    """Pad images so that height and width are divisible by ``divis_by``, by replication.

    Upstream's signature and convention (RAFT-Stereo / IGEV-Stereo), so ported calls such as
    ``InputPadder(image1.shape, "kitti")`` work unchanged: ``"sintel"`` splits the padding
    between both sides of each axis (the odd pixel right / bottom); ``"kitti"`` splits the width
    the same way and puts all vertical padding at the bottom.

    Args:
        dims: the shape of the tensors to pad; only the last two entries
            (``H, W``) are used, so ``x.shape`` of a ``[B, C, H, W]`` tensor works.
        divis_by: required divisor (8 for RAFT-Stereo at 1/4 resolution with
            ``n_downsample=2``; 32 is what the upstream evaluation scripts use).
        min_size: ``(H, W)`` the padded size must reach at least (a model's smallest
            input, :meth:`stepreg.adapters.ModelSpec.min_size`); stepreg's addition.

    Raises:
        TypeError: ``dims`` is not a sequence of integers (e.g. a tensor was
            passed instead of its ``.shape``), ``mode`` is not a string or
            ``divis_by`` is not an integer.
        ValueError: ``dims`` has fewer than two entries or a negative one,
            ``mode`` is not "sintel"/"kitti", or ``divis_by < 1``.

    Example:
        >>> import torch
        >>> left = right = torch.zeros(1, 3, 30, 61)
        >>> padder = InputPadder(left.shape, divis_by=32)
        >>> left, right = padder.pad(left, right)
        >>> tuple(left.shape), tuple(padder.unpad(left[:, :1]).shape)
        ((1, 3, 32, 64), (1, 1, 30, 61))
    """

    def __init__(self, dims: Sequence[int], mode: str = "sintel", divis_by: int = 8, *,
                 min_size: Sequence[int] = (0, 0)):
        if isinstance(dims, torch.Tensor):
            raise TypeError("InputPadder: dims must be a shape, got a tensor; pass x.shape rather than x")
        if not isinstance(dims, Sequence) or isinstance(dims, (str, bytes)):
            raise TypeError(f"InputPadder: dims must be a shape (a sequence of ints such as x.shape), "
                            f"got {type(dims).__name__}")
        if len(dims) < 2:
            raise ValueError(f"InputPadder: dims must have at least two entries (..., H, W), got {tuple(dims)}")
        hw = tuple(dims[-2:])
        if any(isinstance(v, bool) or not isinstance(v, numbers.Integral) for v in hw):
            raise TypeError(f"InputPadder: the last two entries of dims (H, W) must be integers, got {hw!r}")
        if any(int(v) < 0 for v in hw):
            raise ValueError(f"InputPadder: H and W must be >= 0, got {hw}")
        self.ht, self.wd = int(hw[0]), int(hw[1])
        if not isinstance(mode, str):
            hint = (f" (the second positional argument is mode, as upstream; pass divis_by={mode!r} by keyword)"
                    if isinstance(mode, int) and not isinstance(mode, bool) else "")
            raise TypeError(f"InputPadder: mode must be the string 'sintel' or 'kitti', got "
                            f"{type(mode).__name__} {mode!r}{hint}")
        if mode not in ("sintel", "kitti"):
            raise ValueError(f"InputPadder: mode must be 'sintel' or 'kitti', got {mode!r}")
        if isinstance(divis_by, bool) or not isinstance(divis_by, numbers.Integral):
            raise TypeError(f"InputPadder: divis_by must be an integer, got {type(divis_by).__name__} {divis_by!r}")
        d = int(divis_by)
        if d < 1:
            raise ValueError(f"InputPadder: divis_by must be >= 1, got {d}")
        if len(min_size) != 2 or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0
                                     for v in min_size):
            raise ValueError(f"InputPadder: min_size must be two integers (H, W) >= 0, got {min_size!r}")
        pad_ht = max(self.ht, int(min_size[0]))
        pad_wd = max(self.wd, int(min_size[1]))
        pad_ht += (-pad_ht) % d - self.ht
        pad_wd += (-pad_wd) % d - self.wd
        top = pad_ht // 2 if mode == "sintel" else 0
        #: ``(left, right, top, bottom)`` in pixels.
        self.padding = (pad_wd // 2, pad_wd - pad_wd // 2, top, pad_ht - top)

    def _pad_one(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2:] != (self.ht, self.wd):
            raise ValueError(f"expected [..., {self.ht}, {self.wd}], got {tuple(x.shape)}")
        if not any(self.padding):
            return x
        lead = x.shape[:-2]
        # replicate padding needs a float tensor with 3-5 dims: fold the leading dims
        y = x.reshape(-1, 1, self.ht, self.wd)
        y = F.pad(y if y.is_floating_point() else y.float(), self.padding, mode="replicate").to(x.dtype)
        return y.reshape(*lead, y.shape[-2], y.shape[-1])

    def pad(self, *inputs: torch.Tensor):
        """The padded tensors, a list (each ``[..., H, W]``)."""
        return [self._pad_one(x) for x in inputs]

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` (a padded result, e.g. the predicted disparity) cropped back to ``H x W``."""
        ht, wd = x.shape[-2:]
        left, right, top, bottom = self.padding
        return x[..., top : ht - bottom, left : wd - right]
