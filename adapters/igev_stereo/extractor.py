"""IGEV-Stereo's feature extractor and context encoder.

Follows upstream's ``Feature`` (``core/igev_stereo.py``: MobileNetV2 trunk +
U-Net decoder) and its context encoder, the ``MultiBasicEncoder`` of
``core/extractor.py`` (shared with RAFT-Stereo, :mod:`stepreg.adapters.common.extractor`)
under IGEV's head names.
"""
from __future__ import annotations

from typing import Sequence

import torch

from ..common.extractor import MultiBasicEncoder
from .mobilenetv2 import MobileNetV2Trunk
from .submodule import BasicConvIN, UpConcat

__all__ = ["Feature", "IGEVContextEncoder"]


class Feature(MobileNetV2Trunk):
    """MobileNetV2 trunk + decoder: IGEV's multi-scale matching features.

    The trunk parameters (``conv_stem``, ``bn1``, ``block0`` .. ``block4``) sit
    directly on this module, as in upstream's ``Feature``.  The decoder
    upsamples 1/32 -> 1/16 -> 1/8 -> 1/4, each step concatenating the trunk's
    features of that resolution.

    ``forward(x)``: ``x`` ``[B, 3, H, W]`` in [-1, 1].  Returns
    ``[x4, x8, x16, x32]`` with channels :attr:`IGEVStereoConfig.feature_channels`
    (``48, 64, 192, 160`` at width 1) at 1/4, 1/8, 1/16 and 1/32.
    """

    def __init__(self, width_multiplier: float = 1.0) -> None:
        super().__init__(width_multiplier)
        c = self.channels  # strides 2, 4, 8, 16, 32
        self.deconv32_16 = UpConcat(c[4], c[3], instance_norm=True)
        self.deconv16_8 = UpConcat(2 * c[3], c[2], instance_norm=True)
        self.deconv8_4 = UpConcat(2 * c[2], c[1], instance_norm=True)
        self.conv4 = BasicConvIN(2 * c[1], 2 * c[1], kernel_size=3, stride=1, padding=1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:  # type: ignore[override]
        _, x4, x8, x16, x32 = self.forward_pyramid(x)
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]


class IGEVContextEncoder(MultiBasicEncoder):
    """The shared :class:`~stepreg.adapters.common.extractor.MultiBasicEncoder` under IGEV's head names.

    IGEV-Stereo works at 1/4, so its heads are named after the resolutions
    they produce: ``outputs04`` / ``outputs08`` / ``outputs16`` instead of
    RAFT-Stereo's ``outputs08`` / ``outputs16`` / ``outputs32`` (same modules,
    same order, same widths: ``dim[2]``, ``dim[1]``, ``dim[0]``).

    ``forward(x, num_layers=3)``: ``x`` ``[B, 3, H, W]``; returns a tuple of
    ``num_layers`` lists (1/4 first), each with one tensor per head.
    """

    head_names = ("outputs04", "outputs08", "outputs16")

    def __init__(self, output_dim: Sequence[Sequence[int]], norm_fn: str = "batch",
                 downsample: int = 2, dims: Sequence[int] = (64, 96, 128)) -> None:
        super().__init__(output_dim=output_dim, norm_fn=norm_fn, downsample=downsample, dims=dims)
        heads = (self.outputs08, self.outputs16, self.outputs32)
        del self.outputs08, self.outputs16, self.outputs32
        self.outputs04, self.outputs08, self.outputs16 = heads

    def forward(self, x: torch.Tensor, dual_inp: bool = False, num_layers: int = 3) -> tuple:
        if dual_inp:
            raise NotImplementedError("IGEV-Stereo does not use the shared-backbone (dual_inp) mode")
        return super().forward(x, num_layers=num_layers)
