"""Architecture of IGEV-Stereo (:class:`IGEVStereoConfig`).

Follows the command-line arguments of upstream's ``train_stereo.py`` /
``evaluate_stereo.py`` (gangweiX/IGEV, folder ``IGEV-Stereo``), plus the
widths upstream hard-codes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from stepreg._checks import boolean, integer, integers, one_of, positive

from ..common.config import ModelConfig
from .mobilenetv2 import trunk_channels

__all__ = ["IGEVStereoConfig"]

_PRECISION_DTYPES = ("float16", "bfloat16", "float32")


@dataclass(frozen=True)
class IGEVStereoConfig(ModelConfig):
    """Architecture of :class:`~stepreg.adapters.igev_stereo.IGEVStereo`.

    A frozen :class:`~stepreg.adapters.common.config.ModelConfig` (fields
    checked when built, :meth:`replace`, :meth:`from_args`); both presets take
    field overrides: ``IGEVStereoConfig.tiny(n_gru_layers=1)``.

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
        for name, length in (("hidden_dims", 3), ("stem_dims", 2), ("cnet_dims", 3), ("motion_dims", 3)):
            object.__setattr__(self, name, integers(name, getattr(self, name), length, low=1))  # tuples
        integer("n_gru_layers", self.n_gru_layers, low=1, high=3)
        if integer("n_downsample", self.n_downsample) != 2:
            raise ValueError(
                f"n_downsample must be 2 (IGEV-Stereo works at 1/4 resolution), got {self.n_downsample!r}"
            )
        integer("corr_levels", self.corr_levels, low=1)
        integer("corr_radius", self.corr_radius, low=1)
        if integer("max_disp", self.max_disp, low=1) % 32:
            raise ValueError(
                f"max_disp must be a multiple of 32 (the 1/4 volume is halved 3 times), got {self.max_disp!r}"
            )
        boolean("mixed_precision", self.mixed_precision)
        one_of("precision_dtype", self.precision_dtype, _PRECISION_DTYPES)
        object.__setattr__(self, "backbone_width", positive("backbone_width", self.backbone_width))  # a float
        integer("volume_groups", self.volume_groups, low=1)
        if self.motion_dims[2] < 2:
            raise ValueError(
                f"motion_dims[2] must be >= 2 (it includes the disparity channel), got {self.motion_dims!r}"
            )
        for name in ("disp_head_dim", "mask_feat_dim", "spx_dim"):
            integer(name, getattr(self, name), low=1)
        # The matching descriptors must split evenly into volume_groups groups.
        match_dim = self.feature_channels[0] + self.stem_dims[1]
        if match_dim % self.volume_groups:
            raise ValueError(
                f"volume_groups must divide the 1/4 feature width {match_dim} "
                f"(2 * backbone 1/4 channels + stem_dims[1]), got {self.volume_groups!r}"
            )

    # -- presets -----------------------------------------------------------
    @classmethod
    def default(cls, **overrides: Any) -> "IGEVStereoConfig":
        """Architecture of the published checkpoints (SceneFlow etc.)."""
        return cls._preset({}, overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> "IGEVStereoConfig":
        """A narrow variant for CPU tests and demos (same algorithm, ~3% of the weights).

        MobileNetV2 at width 0.35, 8-wide GRUs and context encoder, a 2-group
        volume over 64 pixels of disparity; all three GRU levels and both
        lookup levels are kept so that every code path runs.  About 0.4 s of
        single-core CPU time per training step at B=2, 64x128, 8 updates: the
        step is bound by per-operator overhead, not by arithmetic (narrower
        widths barely help); ``n_gru_layers=1, corr_levels=1`` saves ~20%.
        """
        base = dict(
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
        return cls._preset(base, overrides)

    # -- derived widths --------------------------------------------------------
    @property
    def feature_channels(self) -> tuple[int, int, int, int]:
        """Channels of :class:`Feature`'s outputs at 1/4, 1/8, 1/16, 1/32 (``(48, 64, 192, 160)``)."""
        c = trunk_channels(self.backbone_width)
        return (2 * c[1], 2 * c[2], 2 * c[3], c[4])

    @property
    def geo_feature_dim(self) -> int:
        """Channels of the lookup ``geo_feat``: ``corr_levels * (2r+1) * (G+1)`` (162)."""
        return self.corr_levels * (2 * self.corr_radius + 1) * (self.volume_groups + 1)
