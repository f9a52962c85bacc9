"""Architecture and runtime options of RAFT-Stereo (:class:`RAFTStereoConfig`).

Follows the command-line arguments of upstream's ``train_stereo.py`` /
``demo.py`` (princeton-vl/RAFT-Stereo), plus the widths upstream hard-codes.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from stepreg.blocks import NORM_FNS

__all__ = ["RAFTStereoConfig", "CORR_IMPLEMENTATIONS"]

CORR_IMPLEMENTATIONS = ("reg", "alt")
_CUDA_CORR_IMPLEMENTATIONS = ("reg_cuda", "alt_cuda")


def _positive_int(name: str, value: Any, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def _int_triple(name: str, value: Any) -> None:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 3
        or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in value)
    ):
        raise ValueError(f"{name} must be a list of 3 positive ints, got {value!r}")


@dataclass
class RAFTStereoConfig:
    """Architecture and runtime options of :class:`RAFTStereo`.

    The first ten fields carry upstream's argument names and defaults (the
    default configuration is the architecture of the published SceneFlow,
    Middlebury and ETH3D checkpoints).  The remaining width fields do not exist
    upstream; their defaults reproduce it exactly and :meth:`tiny` shrinks them.

    Attributes:
        hidden_dims: GRU hidden-state (and context) channels, ordered coarse to
            fine as upstream: ``[1/32-level, 1/16-level, 1/8-level]`` where the
            "1/8" level is the disparity resolution ``1 / 2**n_downsample``.
        n_gru_layers: number of GRU levels (1..3).
        n_downsample: log2 of the stride of the disparity field (0..3).
        corr_levels: levels of the correlation pyramid.
        corr_radius: lookup radius per level (``2 * radius + 1`` samples).
        corr_implementation: ``"reg"`` (precomputed all-pairs pyramid) or
            ``"alt"`` (memory-light, computed on the fly); both pure PyTorch and
            numerically equivalent.  The CUDA-extension variants are not provided.
        context_norm: normalisation of the context encoder
            (``"batch" | "instance" | "group" | "none"``).
        shared_backbone: one trunk for context and features (realtime model).
        slow_fast_gru: update the coarse GRUs more often than the fine one.
        mixed_precision: autocast the networks to float16 on CUDA (ignored on
            CPU, which runs in float32).
        fnet_dims: stage widths of the feature encoder (upstream ``(64, 96, 128)``).
        fnet_output_dim: channels of the matching features (upstream 256).
        cnet_dims: stage widths of the context encoder (upstream ``(64, 96, 128)``);
            with ``shared_backbone`` they are also the trunk of the features.
        corr_encoder_dim: width of the motion encoder's correlation branch (64).
        flow_encoder_dim: width of the motion encoder's flow branch (64).
        motion_dim: channels of the motion features, including the 2 flow
            channels appended to them (128).
        flow_head_dim: hidden width of the flow head (256).
        mask_dim: hidden width of the upsampling-mask head (256).
    """

    hidden_dims: list[int] = field(default_factory=lambda: [128, 128, 128])
    n_gru_layers: int = 3
    n_downsample: int = 2
    corr_levels: int = 4
    corr_radius: int = 4
    corr_implementation: str = "reg"
    context_norm: str = "batch"
    shared_backbone: bool = False
    slow_fast_gru: bool = False
    mixed_precision: bool = False
    fnet_dims: tuple[int, int, int] = (64, 96, 128)
    fnet_output_dim: int = 256
    cnet_dims: tuple[int, int, int] = (64, 96, 128)
    corr_encoder_dim: int = 64
    flow_encoder_dim: int = 64
    motion_dim: int = 128
    flow_head_dim: int = 256
    mask_dim: int = 256

    def __post_init__(self) -> None:
        self.hidden_dims = list(self.hidden_dims)
        self.fnet_dims = tuple(self.fnet_dims)  # type: ignore[assignment]
        self.cnet_dims = tuple(self.cnet_dims)  # type: ignore[assignment]
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` (naming the field and the value) on a bad option."""
        _int_triple("hidden_dims", self.hidden_dims)
        if self.n_gru_layers not in (1, 2, 3) or isinstance(self.n_gru_layers, bool):
            raise ValueError(f"n_gru_layers must be 1, 2 or 3, got {self.n_gru_layers!r}")
        if self.n_downsample not in (0, 1, 2, 3) or isinstance(self.n_downsample, bool):
            raise ValueError(f"n_downsample must be 0, 1, 2 or 3, got {self.n_downsample!r}")
        _positive_int("corr_levels", self.corr_levels)
        _positive_int("corr_radius", self.corr_radius, minimum=0)
        if self.corr_implementation in _CUDA_CORR_IMPLEMENTATIONS:
            raise ValueError(
                f"corr_implementation {self.corr_implementation!r} needs upstream's CUDA extension, "
                f"which stepreg does not ship; use 'reg' or 'alt' (pure PyTorch, same results)"
            )
        if self.corr_implementation not in CORR_IMPLEMENTATIONS:
            raise ValueError(
                f"corr_implementation must be one of {CORR_IMPLEMENTATIONS}, got {self.corr_implementation!r}"
            )
        if self.context_norm not in NORM_FNS:
            raise ValueError(f"context_norm must be one of {NORM_FNS}, got {self.context_norm!r}")
        for name in ("shared_backbone", "slow_fast_gru", "mixed_precision"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        _int_triple("fnet_dims", self.fnet_dims)
        _int_triple("cnet_dims", self.cnet_dims)
        if self.context_norm == "group" and any(d % 8 for d in self.cnet_dims):
            raise ValueError(f"cnet_dims must be multiples of 8 with context_norm 'group', got {self.cnet_dims!r}")
        for name in ("fnet_output_dim", "corr_encoder_dim", "flow_encoder_dim", "flow_head_dim", "mask_dim"):
            _positive_int(name, getattr(self, name))
        _positive_int("motion_dim", self.motion_dim, minimum=3)

    @property
    def downsample_factor(self) -> int:
        """Stride of the disparity field, ``2 ** n_downsample``."""
        return 2**self.n_downsample

    # -- presets -------------------------------------------------------------
    @classmethod
    def sceneflow(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-sceneflow.pth``: the default architecture."""
        return cls(**overrides)

    @classmethod
    def middlebury(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-middlebury.pth``: the default architecture.

        Upstream's demo runs it with ``corr_implementation="alt"`` and
        ``mixed_precision=True`` on large images; pass those as overrides.
        """
        return cls(**overrides)

    @classmethod
    def eth3d(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-eth3d.pth``: the default architecture."""
        return cls(**overrides)

    @classmethod
    def realtime(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-realtime.pth``: shared backbone, 1/8 resolution, two
        slow-fast GRU levels (upstream evaluates it with 7 iterations)."""
        options: dict[str, Any] = dict(shared_backbone=True, n_downsample=3, n_gru_layers=2, slow_fast_gru=True)
        options.update(overrides)
        return cls(**options)

    @classmethod
    def instance_norm(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``iraftstereo_rvc.pth`` (iRAFT-Stereo, RVC 2022): instance-normalised context."""
        options: dict[str, Any] = dict(context_norm="instance")
        options.update(overrides)
        return cls(**options)

    @classmethod
    def tiny(cls, **overrides: Any) -> "RAFTStereoConfig":
        """A small model for CPU tests and demos (not checkpoint compatible).

        Same algorithm and 1/4 disparity resolution as the default model, with
        narrow encoders (8/16/24 channels), 16-channel hidden states, two GRU
        levels and a 4-level, radius-3 correlation pyramid (about 0.26 M
        parameters; a training step at batch 2, 64x128, 8 updates costs about
        5 GFLOP, versus about 217 GFLOP for the default model). Four levels as
        upstream: the lookup then reaches ±3·2³ = ±24 low-resolution pixels
        (±96 px at full resolution) from the current estimate; with two levels
        (±24 px) a model starting from zero could not see the disparities of the
        synthetic training set (6-80 px) and barely learnt.
        """
        options: dict[str, Any] = dict(
            hidden_dims=[16, 16, 16],
            n_gru_layers=2,
            corr_levels=4,
            corr_radius=3,
            fnet_dims=(8, 16, 24),
            fnet_output_dim=32,
            cnet_dims=(8, 16, 24),
            corr_encoder_dim=16,
            flow_encoder_dim=8,
            motion_dim=32,
            flow_head_dim=32,
            mask_dim=32,
        )
        options.update(overrides)
        return cls(**options)

    def replace(self, **changes: Any) -> "RAFTStereoConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)
