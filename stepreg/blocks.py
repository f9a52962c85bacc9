"""The residual block shared by the SRU, the DAPE edge estimator and the vendored models, in
RAFT-Stereo's layout and parameter names (``norm3`` is one module registered twice: as ``norm3``
and as ``downsample.1``), so that published weights load."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["make_norm", "ResidualBlock", "NORM_FNS"]

_NORMS = {"group": lambda c: nn.GroupNorm(num_groups=c // 8, num_channels=c), "batch": nn.BatchNorm2d,
          "instance": nn.InstanceNorm2d, "none": lambda c: nn.Sequential()}
#: The values of ``norm_fn``.
NORM_FNS = tuple(_NORMS)


def make_norm(norm_fn: str, channels: int) -> nn.Module:
    """Normalisation layer by RAFT-Stereo's name for it: GroupNorm (``channels // 8`` groups),
    BatchNorm2d, InstanceNorm2d (no affine parameters, as upstream) or identity (``"none"``)."""
    if norm_fn not in NORM_FNS:
        raise ValueError(f"norm_fn must be one of {NORM_FNS}, got {norm_fn!r}")
    return _NORMS[norm_fn](channels)


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection.

    Args:
        in_planes, planes: input and output channels C_in, C_out.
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
        self.downsample: nn.Module | None = None
        if stride != 1 or in_planes != planes:
            self.norm3 = make_norm(norm_fn, planes)
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride), self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)
