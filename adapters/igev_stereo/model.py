"""IGEV-Stereo (Xu et al., CVPR 2023), checkpoint-compatible, in stepreg's own code.

The network (names as in upstream ``gangweiX/IGEV``, folder ``IGEV-Stereo``):

1. ``feature``: a MobileNetV2 trunk (:mod:`stepreg.adapters.igev_stereo.mobilenetv2`) with
   a U-Net style decoder (``deconv32_16``, ``deconv16_8``, ``deconv8_4``,
   ``conv4``) giving features at 1/4, 1/8, 1/16 and 1/32 resolution.
2. ``stem_2`` / ``stem_4``: a small instance-normalised CNN on the raw image at
   1/2 and 1/4; its 1/4 output is concatenated to the 1/4 features.
3. ``conv`` + ``desc``: matching descriptors at 1/4, from which a group-wise
   correlation volume ``[B, G, D, H/4, W/4]`` (``D = max_disp // 4``) is built,
   filtered by ``corr_stem`` / ``corr_feature_att`` and regularised by the 3D
   hourglass ``cost_agg`` into the *geometry encoding volume*.
4. ``classifier`` + soft-argmin give the initial disparity at 1/4.
5. ``cnet`` (context encoder) initialises three ConvGRUs (1/4, 1/8, 1/16); each
   of ``iters`` updates samples the geometry volume and an all-pairs
   correlation around the current disparity (``CombinedGeoEncodingVolume``),
   and ``update_block`` returns a residual ``delta_disp``.
6. Every 1/4 disparity is upsampled to full resolution with learned 3x3
   "superpixel" weights (``spx*`` heads, :func:`context_upsample`).

Conventions: images ``[B, 3, H, W]`` with values in 0..255, ``H`` and ``W``
multiples of 32.  Disparities are **positive**, in pixels *of the resolution
they live at* (1/4-resolution values inside the loop, full-resolution values
in every returned tensor): the left-image pixel ``(x, y)`` matches the
right-image pixel ``(x - d, y)``.  (RAFT-Stereo's flow is ``-d``; IGEV's is not.)

Parameter names, shapes and the forward computation follow upstream, so the
published checkpoints load with ``load_state_dict(strict=True)`` and give the
same outputs to float tolerance.  Deliberate differences, none affecting the
outputs of an upstream configuration:

* MobileNetV2 is our own (no timm); :func:`load_timm_mobilenetv2` copies
  ImageNet weights in.
* Widths upstream hard-codes are config fields (defaults = upstream), so that
  :meth:`IGEVStereoConfig.tiny` can shrink the model for CPU tests.
* ``context_zqr_convs[i]`` is sized from the hidden width of GRU level ``i``
  (upstream indexes ``hidden_dims`` the other way round, which only works when
  all three widths are equal, as in every published model).
* ``update_block`` does not modify the ``net`` list it is given in place.
* Mixed precision uses ``torch.autocast("cuda")`` and only on CUDA tensors;
  CPU runs are float32.
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..common.extractor import MultiBasicEncoder
from ..common.update import FlowHead, cascade_grus, gru_cascade
from .mobilenetv2 import MobileNetV2Trunk, load_timm_mobilenetv2, trunk_channels

__all__ = [
    "attach_sru",
    "IGEVStereoConfig",
    "IGEVStereo",
    "Feature",
    "Hourglass",
    "BasicMultiUpdateBlock",
    "BasicMotionEncoder",
    "CombinedGeoEncodingVolume",
    "IGEVContextEncoder",
    "build_gwc_volume",
    "disparity_regression",
    "context_upsample",
    "load_timm_mobilenetv2",
]

_PRECISION_DTYPES = ("float16", "bfloat16", "float32")


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------
@dataclass
class IGEVStereoConfig:
    """Architecture of :class:`IGEVStereo`.

    The first eight fields are upstream's command-line arguments with their
    defaults (the SceneFlow / KITTI / Middlebury / ETH3D checkpoints all use
    them).  The remaining fields are widths that upstream hard-codes; their
    defaults reproduce upstream exactly and only :meth:`tiny` changes them.

    Attributes:
        hidden_dims: GRU hidden widths, ordered coarse to fine as upstream:
            ``(1/16, 1/8, 1/4)``.
        n_gru_layers: number of GRU levels used (1..3; 3 = 1/4, 1/8, 1/16).
        n_downsample: log2 of the resolution of the GRU / disparity updates;
            IGEV-Stereo is built around 1/4 and only supports 2.
        corr_levels: pyramid levels of the geometry / correlation lookup.
        corr_radius: lookup radius r (2r+1 samples per level), in pixels of
            1/4-resolution disparity.
        max_disp: largest disparity of the cost volume, in full-resolution
            pixels; the volume has ``max_disp // 4`` planes.  Multiple of 32.
        mixed_precision: run convolutions under CUDA autocast (CUDA only).
        precision_dtype: autocast dtype, ``"float16" | "bfloat16" | "float32"``
            (float32 = autocast off).
        backbone_width: MobileNetV2 channel multiplier (1.0 = timm
            ``mobilenetv2_100``).
        stem_dims: widths of ``stem_2`` (1/2) and ``stem_4`` (1/4).
        volume_groups: groups G of the group-wise correlation volume; also the
            channels of the geometry encoding volume and the base width of the
            hourglass (``G, 2G, 4G, 6G``).
        cnet_dims: widths of the context encoder's stem/layer1, layer2 and
            layer3..5.
        motion_dims: motion encoder widths ``(correlation branch, disparity
            branch, output)``; the output includes the disparity channel.
        disp_head_dim: hidden width of the disparity head.
        mask_feat_dim: channels of ``mask_feat_4`` (input of the upsampler).
        spx_dim: width of ``spx_4`` (initial-disparity upsampler).
    """

    hidden_dims: tuple[int, int, int] = (128, 128, 128)
    n_gru_layers: int = 3
    n_downsample: int = 2
    corr_levels: int = 2
    corr_radius: int = 4
    max_disp: int = 192
    mixed_precision: bool = False
    precision_dtype: str = "float32"
    # Widths upstream hard-codes (defaults = upstream).
    backbone_width: float = 1.0
    stem_dims: tuple[int, int] = (32, 48)
    volume_groups: int = 8
    cnet_dims: tuple[int, int, int] = (64, 96, 128)
    motion_dims: tuple[int, int, int] = (64, 64, 128)
    disp_head_dim: int = 256
    mask_feat_dim: int = 32
    spx_dim: int = 24

    def __post_init__(self) -> None:
        for name in ("hidden_dims", "stem_dims", "cnet_dims", "motion_dims"):
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                setattr(self, name, tuple(value))
        self.validate()

    # -- presets -----------------------------------------------------------
    @classmethod
    def default(cls) -> "IGEVStereoConfig":
        """Architecture of the published checkpoints (SceneFlow etc.)."""
        return cls()

    @classmethod
    def tiny(cls) -> "IGEVStereoConfig":
        """A narrow variant for CPU tests and demos (same algorithm, ~3% of the weights).

        MobileNetV2 at width 0.35, 8-wide GRUs and context encoder, a 2-group
        volume over 64 pixels of disparity; all three GRU levels and both
        lookup levels are kept so that every code path runs.  About 0.4 s of
        single-core CPU time per training step at B=2, 64x128, 8 updates: the
        step is bound by per-operator overhead, not by arithmetic (narrower
        widths barely help); ``n_gru_layers=1, corr_levels=1`` saves ~20%.
        """
        return cls(
            hidden_dims=(8, 8, 8),
            max_disp=64,
            backbone_width=0.35,
            stem_dims=(8, 8),
            volume_groups=2,
            cnet_dims=(8, 8, 8),
            motion_dims=(8, 8, 16),
            disp_head_dim=16,
            mask_feat_dim=8,
            spx_dim=8,
        )

    @classmethod
    def from_args(cls, args: Any) -> "IGEVStereoConfig":
        """Build from an upstream-style ``argparse.Namespace`` (or any object / dict).

        Fields the object lacks keep their defaults; unknown attributes (such
        as upstream's ``corr_implementation``) are ignored.
        """
        source = args if isinstance(args, dict) else vars(args)
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in source.items() if k in names})

    # -- validation ----------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field and its value."""

        def positive_ints(name: str, n: int) -> None:
            value = getattr(self, name)
            if not (
                isinstance(value, tuple)
                and len(value) == n
                and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
            ):
                raise ValueError(f"{name} must be {n} positive ints, got {value!r}")

        def positive_int(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
                raise ValueError(f"{name} must be a positive int, got {value!r}")

        positive_ints("hidden_dims", 3)
        if self.n_gru_layers not in (1, 2, 3) or isinstance(self.n_gru_layers, bool):
            raise ValueError(f"n_gru_layers must be 1, 2 or 3, got {self.n_gru_layers!r}")
        if self.n_downsample != 2 or isinstance(self.n_downsample, bool):
            raise ValueError(
                f"n_downsample must be 2 (IGEV-Stereo works at 1/4 resolution), got {self.n_downsample!r}"
            )
        positive_int("corr_levels")
        positive_int("corr_radius")
        positive_int("max_disp")
        if self.max_disp % 32:
            raise ValueError(
                f"max_disp must be a multiple of 32 (the 1/4 volume is halved 3 times), got {self.max_disp!r}"
            )
        if not isinstance(self.mixed_precision, bool):
            raise ValueError(f"mixed_precision must be a bool, got {self.mixed_precision!r}")
        if self.precision_dtype not in _PRECISION_DTYPES:
            raise ValueError(f"precision_dtype must be one of {_PRECISION_DTYPES}, got {self.precision_dtype!r}")
        if not (isinstance(self.backbone_width, (int, float)) and not isinstance(self.backbone_width, bool)
                and self.backbone_width > 0):
            raise ValueError(f"backbone_width must be a positive number, got {self.backbone_width!r}")
        positive_ints("stem_dims", 2)
        positive_int("volume_groups")
        positive_ints("cnet_dims", 3)
        positive_ints("motion_dims", 3)
        if self.motion_dims[2] < 2:
            raise ValueError(
                f"motion_dims[2] must be >= 2 (it includes the disparity channel), got {self.motion_dims!r}"
            )
        positive_int("disp_head_dim")
        positive_int("mask_feat_dim")
        positive_int("spx_dim")
        # The matching descriptors must split evenly into volume_groups groups.
        match_dim = self.feature_channels[0] + self.stem_dims[1]
        if match_dim % self.volume_groups:
            raise ValueError(
                f"volume_groups must divide the 1/4 feature width {match_dim} "
                f"(2 * backbone 1/4 channels + stem_dims[1]), got {self.volume_groups!r}"
            )

    # -- derived widths --------------------------------------------------------
    @property
    def feature_channels(self) -> tuple[int, int, int, int]:
        """Channels of :class:`Feature`'s outputs at 1/4, 1/8, 1/16, 1/32 (``(48, 64, 192, 160)``)."""
        c = trunk_channels(float(self.backbone_width))
        return (2 * c[1], 2 * c[2], 2 * c[3], c[4])

    @property
    def geo_feature_dim(self) -> int:
        """Channels of the lookup ``geo_feat``: ``corr_levels * (2r+1) * (G+1)`` (162)."""
        return self.corr_levels * (2 * self.corr_radius + 1) * (self.volume_groups + 1)


# ---------------------------------------------------------------------------
# Convolution blocks (upstream's submodule.py layouts)
# ---------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------
# Feature extractor and context encoder
# ---------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------
# Cost volumes and disparity helpers
# ---------------------------------------------------------------------------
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


def disparity_regression(prob: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Soft-argmin: expected disparity ``sum_d d * prob[:, d]``.

    ``[B, D, H, W]`` probabilities -> ``[B, 1, H, W]`` disparity (pixels of this
    resolution).
    """
    values = torch.arange(max_disp, dtype=prob.dtype, device=prob.device).view(1, max_disp, 1, 1)
    return torch.sum(prob * values, dim=1, keepdim=True)


def context_upsample(disp_low: torch.Tensor, up_weights: torch.Tensor) -> torch.Tensor:
    """Upsample x4 as a weighted sum over each pixel's 3x3 low-resolution neighbourhood.

    Args:
        disp_low: ``[B, 1, h, w]`` (already scaled to full-resolution pixels).
        up_weights: ``[B, 9, 4h, 4w]`` weights (a softmax over the 9 neighbours).

    Returns:
        ``[B, 4h, 4w]`` (no channel dimension, as upstream).
    """
    b, c, h, w = disp_low.shape
    neighbours = F.unfold(disp_low, kernel_size=3, stride=1, padding=1).reshape(b, -1, h, w)
    neighbours = F.interpolate(neighbours, size=(4 * h, 4 * w), mode="nearest").reshape(b, 9, 4 * h, 4 * w)
    return (neighbours * up_weights).sum(dim=1)


def _sample_1d(volume: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Linear interpolation along the last axis of ``[N, C, 1, W]`` at ``x`` ``[N, 1, K, 1]``.

    Positions are in samples (0 .. W-1); outside that range, values fade to
    zero as with ``grid_sample(padding_mode="zeros", align_corners=True)``,
    which does the work.  Returns ``[N, C, 1, K]``.
    """
    width = volume.shape[-1]
    gx = 2 * x / (width - 1) - 1
    grid = torch.cat([gx, torch.zeros_like(gx)], dim=-1)  # y = 0: the single row
    return F.grid_sample(volume, grid, align_corners=True)


class CombinedGeoEncodingVolume:
    """Lookup of the geometry encoding volume and the all-pairs correlation.

    Built once per forward pass; :meth:`__call__` samples ``2r+1`` disparities
    around the current estimate at every pyramid level.

    Args:
        init_fmap1, init_fmap2: left / right matching descriptors
            ``[B, C, H, W]`` at 1/4 (float32).
        geo_volume: ``[B, G, D, H, W]`` geometry encoding volume (float32).
        num_levels: pyramid levels; level ``i`` averages pairs of disparities
            (and of right-image columns) ``i`` times.
        radius: r.
    """

    def __init__(self, init_fmap1: torch.Tensor, init_fmap2: torch.Tensor, geo_volume: torch.Tensor,
                 num_levels: int = 2, radius: int = 4) -> None:
        self.num_levels = num_levels
        self.radius = radius
        b, g, d, h, w = geo_volume.shape
        # One row per left pixel: [B*H*W, G, 1, D] and [B*H*W, 1, 1, W2].
        geo = geo_volume.permute(0, 3, 4, 1, 2).reshape(b * h * w, g, 1, d)
        corr = self.corr(init_fmap1, init_fmap2)
        corr = corr.reshape(b * h * w, 1, 1, corr.shape[-1])
        self.geo_volume_pyramid = [geo]
        self.init_corr_pyramid = [corr]
        for _ in range(num_levels - 1):
            geo = F.avg_pool2d(geo, kernel_size=(1, 2), stride=(1, 2))
            self.geo_volume_pyramid.append(geo)
        for _ in range(num_levels - 1):
            corr = F.avg_pool2d(corr, kernel_size=(1, 2), stride=(1, 2))
            self.init_corr_pyramid.append(corr)

    @staticmethod
    def corr(fmap1: torch.Tensor, fmap2: torch.Tensor) -> torch.Tensor:
        """All-pairs dot products along rows: ``[B, C, H, W1] x [B, C, H, W2] -> [B, H, W1, 1, W2]``.

        Not normalised by ``C`` (upstream IGEV-Stereo; RAFT-Stereo divides by sqrt(C)).
        """
        b, c, h, w1 = fmap1.shape
        corr = torch.einsum("bchx,bchy->bhxy", fmap1, fmap2)
        return corr.reshape(b, h, w1, 1, fmap2.shape[-1]).contiguous()

    def __call__(self, disp: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """Sample both pyramids around ``disp``.

        Args:
            disp: ``[B, 1, H, W]`` current disparity (1/4-resolution pixels).
            coords: ``[B, H, W, 1]`` x coordinate of every pixel (0 .. W-1).

        Returns:
            ``[B, corr_levels * (2r+1) * (G+1), H, W]`` float32; per level, the
            ``G * (2r+1)`` geometry samples (group-major) then the ``2r+1``
            correlation samples at right-image columns ``x - d + k``.
        """
        r = self.radius
        b, _, h, w = disp.shape
        offsets = torch.linspace(-r, r, 2 * r + 1, device=disp.device).view(1, 1, 2 * r + 1, 1)
        disp_rows = disp.reshape(b * h * w, 1, 1, 1)
        x_rows = coords.reshape(b * h * w, 1, 1, 1)
        samples = []
        for i in range(self.num_levels):
            scale = 2 ** i
            geo = _sample_1d(self.geo_volume_pyramid[i], offsets + disp_rows / scale)
            samples.append(geo.view(b, h, w, -1))
            corr_x = x_rows / scale - disp_rows / scale + offsets
            corr = _sample_1d(self.init_corr_pyramid[i], corr_x)
            samples.append(corr.view(b, h, w, -1))
        return torch.cat(samples, dim=-1).permute(0, 3, 1, 2).contiguous().float()


# ---------------------------------------------------------------------------
# Update block
# ---------------------------------------------------------------------------
def _interp_fp32(x: torch.Tensor, dest: torch.Tensor) -> torch.Tensor:
    """Bilinear resize of ``x`` to ``dest``'s size (``align_corners=True``), computed in float32.

    IGEV's variant of the shared ``interp``: under autocast the input is cast
    to float32, resized with autocast off, and cast back to its dtype.
    """
    dtype = x.dtype
    with torch.autocast(device_type=x.device.type, enabled=False):
        out = F.interpolate(x.float(), size=dest.shape[2:], mode="bilinear", align_corners=True)
    return out if dtype == torch.float32 else out.to(dtype)


class BasicMotionEncoder(nn.Module):
    """Encode the lookup features and the current disparity.

    ``convc1`` (1x1) / ``convc2`` on ``geo_feat``, ``convd1`` (7x7) / ``convd2``
    on the disparity, ``conv`` on both; the disparity is appended as the last
    channel.  ``forward(disp [B,1,H,W], corr [B,geo_dim,H,W]) -> [B, out_dim, H, W]``.
    """

    def __init__(self, geo_dim: int = 162, corr_dim: int = 64, disp_dim: int = 64, out_dim: int = 128) -> None:
        super().__init__()
        self.convc1 = nn.Conv2d(geo_dim, corr_dim, 1, padding=0)
        self.convc2 = nn.Conv2d(corr_dim, corr_dim, 3, padding=1)
        self.convd1 = nn.Conv2d(1, disp_dim, 7, padding=3)
        self.convd2 = nn.Conv2d(disp_dim, disp_dim, 3, padding=1)
        self.conv = nn.Conv2d(corr_dim + disp_dim, out_dim - 1, 3, padding=1)

    def forward(self, disp: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        dsp = F.relu(self.convd2(F.relu(self.convd1(disp))))
        out = F.relu(self.conv(torch.cat([cor, dsp], dim=1)))
        return torch.cat([out, disp], dim=1)


class BasicMultiUpdateBlock(nn.Module):
    """Three-level ConvGRU update, disparity residual and upsampling features.

    GRU levels: ``gru04`` (1/4, width ``hidden_dims[2]``), ``gru08`` (1/8,
    ``hidden_dims[1]``), ``gru16`` (1/16, ``hidden_dims[0]``), updated coarse to
    fine, each receiving its neighbours' states (average-pooled from the finer
    one, bilinearly resized from the coarser one).

    ``forward(net, inp, corr=None, disp=None, iter04=True, iter08=True,
    iter16=True, update=True)``:

    * ``net``: hidden states ``[h04, h08, h16]`` (finest first);
    * ``inp``: per level the context terms ``[cz, cr, cq]``;
    * ``corr``: ``geo_feat`` ``[B, geo_dim, H/4, W/4]``; ``disp``: ``[B, 1,
      H/4, W/4]`` current disparity in 1/4-resolution pixels (both needed when
      ``iter04``).

    Returns ``(net, mask_feat_4, delta_disp)``: the new state list (a new
    list; the argument is not modified), ``[B, mask_feat_dim, H/4, W/4]`` and
    the residual ``[B, 1, H/4, W/4]`` in 1/4-resolution pixels (positive =
    larger disparity).  With ``update=False`` only the state list.
    """

    def __init__(self, config: IGEVStereoConfig) -> None:
        super().__init__()
        self.n_gru_layers = config.n_gru_layers
        h04 = config.hidden_dims[2]
        corr_dim, disp_dim, motion_dim = config.motion_dims
        self.encoder = BasicMotionEncoder(config.geo_feature_dim, corr_dim, disp_dim, motion_dim)
        self.gru04, self.gru08, self.gru16 = cascade_grus(config.hidden_dims, motion_dim, config.n_gru_layers)
        self.disp_head = FlowHead(h04, hidden_dim=config.disp_head_dim, output_dim=1)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(h04, config.mask_feat_dim, 3, padding=1), nn.ReLU(inplace=True))

    def forward(
        self,
        net: Sequence[torch.Tensor],
        inp: Sequence[Sequence[torch.Tensor]],
        corr: torch.Tensor | None = None,
        disp: torch.Tensor | None = None,
        iter04: bool = True,
        iter08: bool = True,
        iter16: bool = True,
        update: bool = True,
    ):
        net = gru_cascade(net, inp, (self.gru04, self.gru08, self.gru16), self.n_gru_layers,
                          (iter04, iter08, iter16), lambda: self.encoder(disp, corr), resize=_interp_fp32)
        if not update:
            return net
        delta_disp = self.disp_head(net[0])
        mask_feat_4 = self.mask_feat_4(net[0])
        return net, mask_feat_4, delta_disp


# ---------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------
def _in_stem(in_ch: int, out_ch: int, stride: int) -> nn.Sequential:
    """``BasicConvIN`` (3x3, stride) -> 3x3 conv -> InstanceNorm -> ReLU."""
    return nn.Sequential(
        BasicConvIN(in_ch, out_ch, kernel_size=3, stride=stride, padding=1),
        nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False),
        nn.InstanceNorm2d(out_ch),
        nn.ReLU(),
    )


class IGEVStereo(nn.Module):
    """IGEV-Stereo; see the module docstring for the architecture.

    Args:
        config: architecture; :meth:`IGEVStereoConfig.default` for the
            published checkpoints (also the default), :meth:`IGEVStereoConfig.tiny`
            for CPU experiments.

    Weights are PyTorch's default initialisation; load a checkpoint with
    ``load_state_dict`` (upstream checkpoints are saved from ``DataParallel``:
    strip the ``module.`` prefix) or ImageNet MobileNetV2 weights with
    :func:`load_timm_mobilenetv2`.
    """

    def __init__(self, config: IGEVStereoConfig | None = None) -> None:
        super().__init__()
        config = IGEVStereoConfig() if config is None else config
        config.validate()
        self.config = config
        hidden = config.hidden_dims
        s2, s4 = config.stem_dims
        groups = config.volume_groups
        f4, f8, f16, f32 = config.feature_channels
        match_dim = f4 + s4  # trunk/decoder 1/4 features + stem_4

        self.cnet = IGEVContextEncoder(output_dim=[hidden, hidden], norm_fn="batch",
                                       downsample=config.n_downsample, dims=config.cnet_dims)
        self.update_block = BasicMultiUpdateBlock(config)
        # Level i (0 = 1/4) has GRU width hidden_dims[2 - i].
        self.context_zqr_convs = nn.ModuleList(
            [nn.Conv2d(hidden[2 - i], hidden[2 - i] * 3, 3, padding=1) for i in range(config.n_gru_layers)]
        )

        self.feature = Feature(config.backbone_width)
        self.stem_2 = _in_stem(3, s2, stride=2)
        self.stem_4 = _in_stem(s2, s4, stride=2)

        # Upsampling weights for the initial disparity (training only) ...
        self.spx = nn.Sequential(nn.ConvTranspose2d(2 * s2, 9, kernel_size=4, stride=2, padding=1))
        self.spx_2 = UpConcat(config.spx_dim, s2, instance_norm=True)
        self.spx_4 = _in_stem(match_dim, config.spx_dim, stride=1)
        # ... and for every GRU prediction.
        self.spx_2_gru = UpConcat(config.mask_feat_dim, s2, instance_norm=False)
        self.spx_gru = nn.Sequential(nn.ConvTranspose2d(2 * s2, 9, kernel_size=4, stride=2, padding=1))

        self.conv = BasicConvIN(match_dim, match_dim, kernel_size=3, padding=1, stride=1)
        self.desc = nn.Conv2d(match_dim, match_dim, kernel_size=1, padding=0, stride=1)

        self.corr_stem = BasicConv(groups, groups, is_3d=True, kernel_size=3, stride=1, padding=1)
        self.corr_feature_att = FeatureAtt(groups, match_dim)
        self.cost_agg = Hourglass(groups, (f8, f16, f32))
        self.classifier = nn.Conv3d(groups, 1, 3, 1, 1, bias=False)

    @property
    def args(self) -> IGEVStereoConfig:
        """Alias of :attr:`config` (upstream code reads ``model.args``)."""
        return self.config

    def freeze_bn(self) -> None:
        """Put every BatchNorm2d in eval mode (as upstream; 3D BatchNorms keep training)."""
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()

    def _autocast(self, device: torch.device):
        enabled = (self.config.mixed_precision and device.type == "cuda"
                   and self.config.precision_dtype != "float32")
        return torch.autocast(device_type="cuda", dtype=getattr(torch, self.config.precision_dtype),
                              enabled=enabled)

    def upsample_disp(self, disp: torch.Tensor, mask_feat_4: torch.Tensor, stem_2x: torch.Tensor) -> torch.Tensor:
        """1/4 disparity ``[B,1,h,w]`` -> full resolution ``[B,1,4h,4w]`` (values x4)."""
        with self._autocast(disp.device):
            xspx = self.spx_2_gru(mask_feat_4, stem_2x)
            spx_pred = F.softmax(self.spx_gru(xspx), dim=1)
            return context_upsample(disp * 4.0, spx_pred).unsqueeze(1)

    @staticmethod
    def _check_inputs(image1: torch.Tensor, image2: torch.Tensor, iters: int) -> None:
        if image1.dim() != 4 or image1.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got {tuple(image1.shape)}")
        if image1.shape != image2.shape:
            raise ValueError(f"image shapes differ: {tuple(image1.shape)} vs {tuple(image2.shape)}")
        h, w = image1.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(
                f"image height and width must be multiples of 32, got {tuple(image1.shape)} "
                "(pad, e.g. with replicate padding, and crop the output)"
            )
        if not (isinstance(iters, int) and iters >= 1):
            raise ValueError(f"iters must be a positive int, got {iters!r}")

    def forward(
        self,
        image1: torch.Tensor,
        image2: torch.Tensor,
        iters: int = 12,
        flow_init: torch.Tensor | None = None,
        test_mode: bool = False,
    ) -> tuple[torch.Tensor, list[torch.Tensor]] | torch.Tensor:
        """Estimate the disparity of ``image1`` (left) w.r.t. ``image2`` (right).

        Args:
            image1, image2: ``[B, 3, H, W]`` RGB in 0..255, H and W multiples of 32.
            iters: number of GRU updates (>= 1).
            flow_init: accepted for upstream's signature and ignored, as
                upstream ignores it (a warning is issued when it is not None).
            test_mode: return only the final prediction.

        Returns:
            Training: ``(init_disp, disp_preds)``: the full-resolution initial
            disparity ``[B, 1, H, W]`` (from the geometry encoding volume) and
            a list of ``iters`` full-resolution predictions ``[B, 1, H, W]``,
            one per update.  ``test_mode``: the final ``[B, 1, H, W]``
            prediction.  All positive disparities in full-resolution pixels.
        """
        self._check_inputs(image1, image2, iters)
        if flow_init is not None:
            warnings.warn("IGEVStereo ignores flow_init (as upstream IGEV-Stereo does)", stacklevel=2)
        cfg = self.config
        planes = cfg.max_disp // 4

        image1 = (2 * (image1 / 255.0) - 1.0).contiguous()
        image2 = (2 * (image2 / 255.0) - 1.0).contiguous()
        with self._autocast(image1.device):
            features_left = self.feature(image1)
            features_right = self.feature(image2)
            stem_2x = self.stem_2(image1)
            stem_4x = self.stem_4(stem_2x)
            stem_2y = self.stem_2(image2)
            stem_4y = self.stem_4(stem_2y)
            features_left[0] = torch.cat((features_left[0], stem_4x), dim=1)
            features_right[0] = torch.cat((features_right[0], stem_4y), dim=1)

            match_left = self.desc(self.conv(features_left[0]))
            match_right = self.desc(self.conv(features_right[0]))
            gwc_volume = build_gwc_volume(match_left, match_right, planes, cfg.volume_groups)
            gwc_volume = self.corr_stem(gwc_volume)
            gwc_volume = self.corr_feature_att(gwc_volume, features_left[0])
            geo_encoding_volume = self.cost_agg(gwc_volume, features_left)

            # Initial disparity (1/4-resolution pixels) from the geometry encoding volume.
            prob = F.softmax(self.classifier(geo_encoding_volume).squeeze(1), dim=1)
            init_disp = disparity_regression(prob, planes)
            del prob, gwc_volume

            if not test_mode:
                xspx = self.spx_2(self.spx_4(features_left[0]), stem_2x)
                spx_pred = F.softmax(self.spx(xspx), dim=1)

            cnet_list = self.cnet(image1, num_layers=cfg.n_gru_layers)
            net_list = [torch.tanh(x[0]) for x in cnet_list]
            inp_list = [torch.relu(x[1]) for x in cnet_list]
            inp_list = [list(conv(i).split(conv.out_channels // 3, dim=1))
                        for i, conv in zip(inp_list, self.context_zqr_convs)]

        geo_fn = CombinedGeoEncodingVolume(match_left.float(), match_right.float(), geo_encoding_volume.float(),
                                           radius=cfg.corr_radius, num_levels=cfg.corr_levels)
        b, _, h, w = match_left.shape
        coords = torch.arange(w, device=match_left.device, dtype=torch.float32).reshape(1, 1, w, 1).repeat(b, h, 1, 1)

        disp = init_disp
        disp_preds: list[torch.Tensor] = []
        for itr in range(iters):
            disp = disp.detach()
            geo_feat = geo_fn(disp, coords)
            with self._autocast(image1.device):
                # geo_feat and disp positional, as upstream: hooks read them from args.
                net_list, mask_feat_4, delta_disp = self.update_block(
                    net_list, inp_list, geo_feat, disp,
                    iter16=cfg.n_gru_layers == 3, iter08=cfg.n_gru_layers >= 2,
                )
            disp = disp + delta_disp
            if test_mode and itr < iters - 1:
                continue
            disp_up = self.upsample_disp(disp, mask_feat_4, stem_2x)
            disp_preds.append(disp_up)

        if test_mode:
            return disp_up

        init_disp = context_upsample(init_disp * 4.0, spx_pred.float()).unsqueeze(1)
        return init_disp, disp_preds


def attach_sru(model: nn.Module, m: float = 2.0, after: int = 0):
    """Attach SR-Stereo's Stepwise Regression Unit to an IGEV-Stereo model (ours or
    an upstream object): ``model.sru`` reads the combined geometry features (162
    channels for the published architecture; SR-Stereo's ``unnet``) and
    range-controls every update's delta disparity to ``|Δ| ≤ 1.5·m`` (m = 2 in
    the paper); the first ``after`` updates of each forward pass stay
    unconstrained. Returns a handle whose ``remove()`` restores the original
    model. See :func:`stepreg.adapters.attach_sru`."""
    from ..sru import attach_sru as _attach

    return _attach(model, m=m, after=after)
