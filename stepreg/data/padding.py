"""Padding to a multiple of the network stride (RAFT-Stereo's ``InputPadder``)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

__all__ = ["InputPadder"]


class InputPadder:
    """Pad images so that height and width are divisible by ``divis_by``.

    Same convention as RAFT-Stereo / IGEV-Stereo: replicate padding; in
    ``"sintel"`` mode the padding is split between both sides of each axis
    (the extra pixel, if odd, goes right/bottom); in ``"kitti"`` mode the
    width is split the same way but all vertical padding goes to the bottom.

    Args:
        shape: the shape of the tensors to pad; only the last two entries
            (``H, W``) are used, so ``x.shape`` of a ``[B, C, H, W]`` tensor works.
        divis_by: required divisor (8 for RAFT-Stereo at 1/4 resolution with
            ``n_downsample=2``; 32 is what the upstream evaluation scripts use).
        mode: ``"sintel"`` or ``"kitti"``.

    ``pad(*tensors)`` returns a list of padded tensors (each ``[..., H, W]``
    with at least 3 dims; 2-D ``[H, W]`` tensors are also accepted);
    ``unpad(x)`` crops a padded result (e.g. the predicted disparity) back to
    ``H x W``.
    """

    def __init__(self, shape: Sequence[int], divis_by: int = 8, mode: str = "sintel"):
        if mode not in ("sintel", "kitti"):
            raise ValueError(f"mode must be 'sintel' or 'kitti', got {mode!r}")
        if int(divis_by) < 1:
            raise ValueError("divis_by must be >= 1")
        self.ht, self.wd = int(shape[-2]), int(shape[-1])
        d = int(divis_by)
        pad_ht = (-self.ht) % d
        pad_wd = (-self.wd) % d
        if mode == "sintel":
            self._pad = [pad_wd // 2, pad_wd - pad_wd // 2, pad_ht // 2, pad_ht - pad_ht // 2]
        else:
            self._pad = [pad_wd // 2, pad_wd - pad_wd // 2, 0, pad_ht]
        self.mode = mode
        self.divis_by = d

    @property
    def padding(self) -> tuple:
        """``(left, right, top, bottom)`` in pixels."""
        return tuple(self._pad)

    def _pad_one(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2:] != (self.ht, self.wd):
            raise ValueError(f"expected [..., {self.ht}, {self.wd}], got {tuple(x.shape)}")
        if not any(self._pad):
            return x
        lead = x.shape[:-2]
        # replicate padding needs a float tensor with 3-5 dims: fold the leading dims
        y = x.reshape(-1, 1, self.ht, self.wd)
        is_float = y.is_floating_point()
        y = F.pad(y if is_float else y.float(), self._pad, mode="replicate")
        if not is_float:
            y = y.to(x.dtype)
        return y.reshape(*lead, y.shape[-2], y.shape[-1])

    def pad(self, *inputs: torch.Tensor):
        return [self._pad_one(x) for x in inputs]

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        ht, wd = x.shape[-2:]
        left, right, top, bottom = self._pad
        return x[..., top : ht - bottom, left : wd - right]
