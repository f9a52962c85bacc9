"""SR-Stereo's stepwise regression unit (SRU) and its range control, ``|delta| <= 1.5 m``; its
parameters are named as the ``unnet`` of the authors' checkpoints (docs/plugin.md)."""
from __future__ import annotations

import torch
from torch import nn

from stepreg import _checks
from stepreg.blocks import ResidualBlock

__all__ = ["StepwiseRegressionUnit", "range_control"]


def range_control(delta: torch.Tensor, weight_map: torch.Tensor, m: float = 2.0) -> torch.Tensor:
    """SR-Stereo's range-controlled disparity clip ``m * tanh(delta / m) * (1 + 0.5 * w)``.

    Args:
        delta: raw update ``[B, 1, h, w]`` or ``[B, 2, h, w]`` (RAFT-Stereo's flow-shaped one),
            any float dtype, in pixels at the update resolution.
        weight_map: ``[B, 1, h, w]`` or the shape of ``delta``; values in ``[0, 1]``.
        m: half range of the clip before the weight stretch (the authors'
            ``xga_uncertain_aft_m``). Must be > 0.

    Returns:
        float32 tensor of ``delta``'s shape, ``|out| <= 1.5 m`` for any ``delta`` (+-inf too).

    Raises:
        ValueError: ``m`` not a positive finite number, or shapes that do not fit.

    Example:
        >>> import torch
        >>> delta = torch.tensor([-100.0, 0.0, 100.0]).reshape(1, 1, 1, 3)
        >>> range_control(delta, torch.ones(1, 1, 1, 3), m=2.0).flatten()   # bounded by 1.5 m
        tensor([-3.,  0.,  3.])
    """
    m = _checks.positive("m", m)
    if delta.dim() != 4 or delta.shape[1] not in (1, 2):
        raise ValueError(f"delta must be [B, 1, h, w] or [B, 2, h, w], got shape {tuple(delta.shape)}")
    if weight_map.dim() != 4 or weight_map.shape[1] not in (1, delta.shape[1]) or (
        weight_map.shape[0] != delta.shape[0] or weight_map.shape[2:] != delta.shape[2:]
    ):
        raise ValueError(
            f"weight_map must be [B, 1, h, w] or delta's shape {tuple(delta.shape)}, "
            f"got shape {tuple(weight_map.shape)}"
        )
    return m * torch.tanh(delta.float() / m) * (1.0 + 0.5 * weight_map.float())


class StepwiseRegressionUnit(nn.Module):
    """Range-controlled disparity update of SR-Stereo (weight branch = the authors' ``unnet``).

    Args:
        feature_channels: channels ``C`` of the features ``f_G`` (162 for IGEV-Stereo, 36 for
            RAFT-Stereo's correlation lookup).
        m: clip half range in pixels at the update resolution. Must be > 0.

    Shapes: ``features [B, C, h, w]``, ``delta [B, 1, h, w]`` or ``[B, 2, h, w]``. It computes in
    float32 with autocast disabled (unlike one of the authors' files, which clips under autocast).

    Example:
        >>> import torch
        >>> sru = StepwiseRegressionUnit(feature_channels=8, m=2.0)
        >>> delta, features = 50 * torch.randn(2, 1, 6, 10), torch.randn(2, 8, 6, 10)
        >>> out = sru(delta, features)
        >>> out.shape, out.dtype, bool(out.abs().max() <= 1.5 * 2.0)
        (torch.Size([2, 1, 6, 10]), torch.float32, True)
        >>> sru.weight_map(features).shape
        torch.Size([2, 1, 6, 10])
    """

    def __init__(self, feature_channels: int = 162, m: float = 2.0) -> None:
        super().__init__()
        _checks.integer("feature_channels", feature_channels, low=1)
        self.feature_channels = feature_channels
        self.m = _checks.positive("m", m)
        self.layer1 = nn.Sequential(
            ResidualBlock(feature_channels, 64, "batch"),
            ResidualBlock(64, 32, "batch"),
        )
        self.conv3 = nn.Conv2d(32, 1, kernel_size=1)

    def extra_repr(self) -> str:
        return f"feature_channels={self.feature_channels}, m={self.m}"

    def weight_map(self, features: torch.Tensor) -> torch.Tensor:
        """Weight map ``w = sigmoid(conv3(layer1(f_G)))``: ``[B, C, h, w] -> [B, 1, h, w]`` float32 in (0, 1)."""
        if features.dim() != 4 or features.shape[1] != self.feature_channels:
            raise ValueError(
                f"features must be [B, {self.feature_channels}, h, w], got shape {tuple(features.shape)}"
            )
        with torch.autocast(device_type=features.device.type, enabled=False):
            return torch.sigmoid(self.conv3(self.layer1(features.float())))

    def forward(self, delta: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The range-controlled update of a raw ``delta`` (pixels at the features' resolution)."""
        if delta.shape[0] != features.shape[0] or delta.shape[2:] != features.shape[2:]:
            raise ValueError(
                f"delta {tuple(delta.shape)} and features {tuple(features.shape)} must share batch and (h, w)"
            )
        return range_control(delta, self.weight_map(features), self.m)
