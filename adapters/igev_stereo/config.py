"""Architecture of IGEV-Stereo (:class:`IGEVStereoConfig`).

Follows the command-line arguments of upstream's ``train_stereo.py`` /
``evaluate_stereo.py`` (gangweiX/IGEV, folder ``IGEV-Stereo``), plus the
widths upstream hard-codes.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .mobilenetv2 import trunk_channels

__all__ = ["IGEVStereoConfig"]

_PRECISION_DTYPES = ("float16", "bfloat16", "float32")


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
