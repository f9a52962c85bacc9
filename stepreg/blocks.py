"""Convolutional building blocks shared by the SRU, the DAPE edge estimator and
the vendored models.

The residual block follows the layout of RAFT-Stereo's feature extractor (and of
IGEV-Stereo's and SR-Stereo's, which reuse it), so that published weights load
under the same parameter names:

``conv1 (3x3, stride) -> norm1 -> ReLU -> conv2 (3x3) -> norm2 -> ReLU``, a
shortcut ``downsample = Sequential(conv 1x1 (stride), norm3)`` when the shape
changes, and ``ReLU(shortcut + residual)``.  ``norm3`` is *one* module that is
registered twice (as ``norm3`` and as ``downsample.1``): a state dict lists both
names for the same tensors while ``parameters()`` yields them once.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["make_norm", "ResidualBlock", "NORM_FNS"]

#: The values of ``norm_fn``.
NORM_FNS = ("group", "batch", "instance", "none")


def make_norm(norm_fn: str, channels: int) -> nn.Module:
    """Normalisation layer by RAFT-Stereo's name for it.

    ``"group"``: GroupNorm with ``channels // 8`` groups; ``"batch"``:
    BatchNorm2d; ``"instance"``: InstanceNorm2d without affine parameters (as
    upstream, so it has no state-dict entries); ``"none"``: an empty
    ``nn.Sequential`` (identity).
    """
    if norm_fn == "group":
        return nn.GroupNorm(num_groups=channels // 8, num_channels=channels)
    if norm_fn == "batch":
        return nn.BatchNorm2d(channels)
    if norm_fn == "instance":
        return nn.InstanceNorm2d(channels)
    if norm_fn == "none":
        return nn.Sequential()
    raise ValueError(f"norm_fn must be one of {NORM_FNS}, got {norm_fn!r}")


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection.

    Args:
        in_planes: input channels C_in.
        planes: output channels C_out.
        norm_fn: ``"group" | "batch" | "instance" | "none"`` (see :func:`make_norm`).
        stride: stride of the first convolution and of the shortcut.

    Shape: ``[B, C_in, H, W] -> [B, C_out, ceil(H / stride), ceil(W / stride)]``.
    """

    def __init__(self, in_planes: int, planes: int, norm_fn: str = "group", stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.norm1 = make_norm(norm_fn, planes)
        self.norm2 = make_norm(norm_fn, planes)
        needs_shortcut = not (stride == 1 and in_planes == planes)
        if needs_shortcut:
            # Registered under its own name first, then inside the shortcut: the
            # same module object, hence shared parameters (upstream layout).
            self.norm3 = make_norm(norm_fn, planes)
            self.downsample: nn.Module | None = nn.Sequential(
                nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride), self.norm3
            )
        else:
            self.downsample = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)
