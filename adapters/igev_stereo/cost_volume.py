"""IGEV-Stereo's cost volume: the group-wise correlation and its 3D regularisation.

Follows upstream's ``build_gwc_volume`` / ``groupwise_correlation``
(``core/submodule.py``) and ``hourglass`` (``core/igev_stereo.py``), which
turns the correlation volume into the geometry encoding volume.  Volumes are
``[B, C, D, H, W]`` with ``D`` disparity planes, in pixels of the 1/4 resolution.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from .submodule import BasicConv, FeatureAtt

__all__ = ["groupwise_correlation", "build_gwc_volume", "Hourglass"]


def groupwise_correlation(fea1: torch.Tensor, fea2: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Mean of ``fea1 * fea2`` within each of ``num_groups`` channel groups.

    ``[B, C, H, W] x2 -> [B, num_groups, H, W]``; ``C`` must divide evenly.
    """
    b, c, h, w = fea1.shape
    return (fea1 * fea2).view(b, num_groups, c // num_groups, h, w).mean(dim=2)


def build_gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """Group-wise correlation volume.

    Args:
        left, right: ``[B, C, H, W]`` descriptors (``C % num_groups == 0``).
        max_disp: number D of disparity planes (in pixels of this resolution).
        num_groups: groups G.

    Returns:
        ``[B, G, D, H, W]``: plane ``d`` correlates left pixel ``x`` with right
        pixel ``x - d``; entries with ``x < d`` (no match in the image) are 0.
    """
    b, c, h, w = left.shape
    if c % num_groups:
        raise ValueError(f"channels {c} are not divisible into {num_groups} groups")
    volume = left.new_zeros((b, num_groups, max_disp, h, w))
    for d in range(min(max_disp, w)):
        if d == 0:
            volume[:, :, 0] = groupwise_correlation(left, right, num_groups)
        else:
            volume[:, :, d, :, d:] = groupwise_correlation(left[..., d:], right[..., :-d], num_groups)
    return volume.contiguous()


def _conv3d(in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1) -> BasicConv:
    return BasicConv(in_ch, out_ch, is_3d=True, kernel_size=kernel, stride=stride, padding=kernel // 2)


def _deconv3d(in_ch: int, out_ch: int, bn: bool = True, relu: bool = True) -> BasicConv:
    return BasicConv(in_ch, out_ch, deconv=True, is_3d=True, bn=bn, relu=relu,
                     kernel_size=(4, 4, 4), padding=(1, 1, 1), stride=(2, 2, 2))


class Hourglass(nn.Module):
    """3D encoder-decoder that turns the correlation volume into the geometry encoding volume.

    Three stride-2 stages (widths ``2C, 4C, 6C``) guided by :class:`FeatureAtt`
    with the image features at 1/8, 1/16, 1/32, then two upsampling stages with
    skip concatenation, and a final transposed convolution back to ``C``
    channels (no norm, no activation).

    Args:
        in_channels: C, channels of the input volume (the volume groups).
        feat_channels: channels of the 1/8, 1/16 and 1/32 image features.

    ``forward(x, features)``: ``x`` ``[B, C, D, H, W]`` at 1/4 (D, H, W
    multiples of 8); ``features`` the :class:`Feature` list (1/4 .. 1/32).
    Returns ``[B, C, D, H, W]``.
    """

    def __init__(self, in_channels: int, feat_channels: Sequence[int] = (64, 192, 160)) -> None:
        super().__init__()
        c = in_channels
        f8, f16, f32 = feat_channels
        self.conv1 = nn.Sequential(_conv3d(c, 2 * c, stride=2), _conv3d(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_conv3d(2 * c, 4 * c, stride=2), _conv3d(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_conv3d(4 * c, 6 * c, stride=2), _conv3d(6 * c, 6 * c))

        self.conv3_up = _deconv3d(6 * c, 4 * c)
        self.conv2_up = _deconv3d(4 * c, 2 * c)
        self.conv1_up = _deconv3d(2 * c, c, bn=False, relu=False)

        self.agg_0 = nn.Sequential(_conv3d(8 * c, 4 * c, kernel=1), _conv3d(4 * c, 4 * c), _conv3d(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_conv3d(4 * c, 2 * c, kernel=1), _conv3d(2 * c, 2 * c), _conv3d(2 * c, 2 * c))

        self.feature_att_8 = FeatureAtt(2 * c, f8)
        self.feature_att_16 = FeatureAtt(4 * c, f16)
        self.feature_att_32 = FeatureAtt(6 * c, f32)
        self.feature_att_up_16 = FeatureAtt(4 * c, f16)
        self.feature_att_up_8 = FeatureAtt(2 * c, f8)

    def forward(self, x: torch.Tensor, features: Sequence[torch.Tensor]) -> torch.Tensor:
        conv1 = self.feature_att_8(self.conv1(x), features[1])
        conv2 = self.feature_att_16(self.conv2(conv1), features[2])
        conv3 = self.feature_att_32(self.conv3(conv2), features[3])

        conv2 = self.agg_0(torch.cat((self.conv3_up(conv3), conv2), dim=1))
        conv2 = self.feature_att_up_16(conv2, features[2])

        conv1 = self.agg_1(torch.cat((self.conv2_up(conv2), conv1), dim=1))
        conv1 = self.feature_att_up_8(conv1, features[1])

        return self.conv1_up(conv1)
