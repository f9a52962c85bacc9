"""Convolution blocks of IGEV-Stereo, under upstream's parameter names.

Follows upstream's ``core/submodule.py`` (``BasicConv``, ``BasicConv_IN``,
``Conv2x`` / ``Conv2x_IN``, ``FeatureAtt``) and the instance-normalised stems
of ``core/igev_stereo.py``.  2D maps are ``[B, C, H, W]``, 3D volumes
``[B, C, D, H, W]``.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BasicConv", "BasicConvIN", "UpConcat", "FeatureAtt", "instance_norm_stem"]


class BasicConv(nn.Module):
    """Convolution (bias-free) -> BatchNorm -> LeakyReLU(0.01), 2D or 3D.

    Args:
        in_channels, out_channels: channels.
        deconv: transposed convolution instead of a convolution.
        is_3d: ``Conv3d`` / ``BatchNorm3d`` on ``[B, C, D, H, W]`` volumes.
        bn: apply the BatchNorm.  As upstream, ``bn`` is registered even when
            unused, so that checkpoint keys (e.g. ``cost_agg.conv1_up.bn``) exist.
        relu: apply the LeakyReLU (negative slope 0.01).
        **conv_kwargs: ``kernel_size``, ``stride``, ``padding``, ...
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        deconv: bool = False,
        is_3d: bool = False,
        bn: bool = True,
        relu: bool = True,
        **conv_kwargs: Any,
    ) -> None:
        super().__init__()
        self.use_bn = bn
        self.relu = relu
        if is_3d:
            conv_cls = nn.ConvTranspose3d if deconv else nn.Conv3d
            norm_cls = nn.BatchNorm3d
        else:
            conv_cls = nn.ConvTranspose2d if deconv else nn.Conv2d
            norm_cls = nn.BatchNorm2d
        self.conv = conv_cls(in_channels, out_channels, bias=False, **conv_kwargs)
        self.bn = norm_cls(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.use_bn:
            x = self.bn(x)
        if self.relu:
            x = F.leaky_relu(x, negative_slope=0.01)
        return x


class BasicConvIN(nn.Module):
    """2D convolution (bias-free) -> InstanceNorm (no affine) -> LeakyReLU(0.01).

    Upstream's ``BasicConv_IN`` as IGEV uses it; it has only the ``conv``
    weight in a state dict.  ``deconv`` selects a transposed convolution.
    """

    def __init__(self, in_channels: int, out_channels: int, deconv: bool = False, **conv_kwargs: Any) -> None:
        super().__init__()
        conv_cls = nn.ConvTranspose2d if deconv else nn.Conv2d
        self.conv = conv_cls(in_channels, out_channels, bias=False, **conv_kwargs)
        self.IN = nn.InstanceNorm2d(out_channels)  # upstream's attribute name

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(self.IN(self.conv(x)), negative_slope=0.01)


class UpConcat(nn.Module):
    """Upsample x2, concatenate a skip connection, fuse (upstream ``Conv2x`` / ``Conv2x_IN``).

    ``conv1``: 4x4 stride-2 transposed convolution ``in -> out`` (+ norm +
    LeakyReLU); the result is resized (nearest) to the skip's size if the two
    differ; ``conv2``: 3x3 convolution on the concatenation ``2*out -> 2*out``.

    Args:
        in_channels: channels of the coarse input.
        out_channels: channels after upsampling; the skip must have as many.
        instance_norm: InstanceNorm blocks (``Conv2x_IN``) instead of
            BatchNorm ones (``Conv2x``).

    ``forward(x, skip)``: ``[B, in, h, w]``, ``[B, out, H, W]`` -> ``[B, 2*out, H, W]``.
    """

    def __init__(self, in_channels: int, out_channels: int, instance_norm: bool) -> None:
        super().__init__()
        if instance_norm:
            self.conv1 = BasicConvIN(in_channels, out_channels, deconv=True, kernel_size=4, stride=2, padding=1)
            self.conv2 = BasicConvIN(2 * out_channels, 2 * out_channels, kernel_size=3, stride=1, padding=1)
        else:
            self.conv1 = BasicConv(in_channels, out_channels, deconv=True, kernel_size=4, stride=2, padding=1)
            self.conv2 = BasicConv(2 * out_channels, 2 * out_channels, kernel_size=3, stride=1, padding=1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        if x.shape[-2:] != skip.shape[-2:]:
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
        return self.conv2(torch.cat((x, skip), dim=1))


class FeatureAtt(nn.Module):
    """Channel attention of a cost volume from image features.

    ``feat_att`` = 1x1 ``BasicConv`` (``feat -> feat // 2``) -> 1x1 conv
    (``-> cv``); ``forward(cv, feat)`` returns ``sigmoid(att)[:, :, None] * cv``
    for ``cv`` ``[B, cv_chan, D, H, W]`` and ``feat`` ``[B, feat_chan, H, W]``.
    """

    def __init__(self, cv_chan: int, feat_chan: int) -> None:
        super().__init__()
        self.feat_att = nn.Sequential(
            BasicConv(feat_chan, feat_chan // 2, kernel_size=1, stride=1, padding=0),
            nn.Conv2d(feat_chan // 2, cv_chan, 1),
        )

    def forward(self, cv: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        att = self.feat_att(feat).unsqueeze(2)
        return torch.sigmoid(att) * cv


def instance_norm_stem(in_ch: int, out_ch: int, stride: int) -> nn.Sequential:
    """``BasicConvIN`` (3x3, stride) -> 3x3 conv -> InstanceNorm -> ReLU: IGEV's
    ``stem_2``, ``stem_4`` and ``spx_4``.

    ``[B, in_ch, H, W] -> [B, out_ch, H / stride, W / stride]`` (rounded up).
    """
    return nn.Sequential(
        BasicConvIN(in_ch, out_ch, kernel_size=3, stride=stride, padding=1),
        nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False),
        nn.InstanceNorm2d(out_ch),
        nn.ReLU(),
    )
