"""Architecture and runtime options of RAFT-Stereo (:class:`RAFTStereoConfig`).

Follows the command-line arguments of upstream's ``train_stereo.py`` /
``demo.py`` (princeton-vl/RAFT-Stereo), plus the widths upstream hard-codes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Tuple

from stepreg._checks import boolean, integer, integers, one_of
from stepreg.blocks import NORM_FNS

from ..common.config import ModelConfig

__all__ = ["RAFTStereoConfig", "CORR_IMPLEMENTATIONS", "input_sizes"]

#: The ``corr_implementation`` values this port runs: the precomputed all-pairs pyramid ("reg") or on demand ("alt").
CORR_IMPLEMENTATIONS = ("reg", "alt")
_CUDA_CORR_IMPLEMENTATIONS = ("reg_cuda", "alt_cuda")


@dataclass(frozen=True)
class RAFTStereoConfig(ModelConfig):
    """Architecture and runtime options of :class:`~stepreg.adapters.raft_stereo.RAFTStereo`.

    A frozen :class:`~stepreg.adapters.common.config.ModelConfig` (fields
    checked when built, :meth:`replace`, :meth:`from_args`); every preset takes
    field overrides: ``RAFTStereoConfig.tiny(n_gru_layers=3)``.

    The first ten fields carry upstream's argument names and defaults (the
    default configuration is the architecture of the published SceneFlow,
    Middlebury and ETH3D checkpoints).  The remaining width fields do not exist
    upstream; their defaults reproduce it exactly and :meth:`tiny` shrinks them.

    Attributes:
        hidden_dims: GRU hidden-state (and context) channels, ordered coarse to
            fine as upstream: ``(1/32-level, 1/16-level, 1/8-level)`` where the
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

    hidden_dims: tuple[int, int, int] = (128, 128, 128)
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
        for name in ("hidden_dims", "fnet_dims", "cnet_dims"):  # stored as tuples
            object.__setattr__(self, name, integers(name, getattr(self, name), 3, low=1))
        integer("n_gru_layers", self.n_gru_layers, low=1, high=3)
        integer("n_downsample", self.n_downsample, low=0, high=3)
        integer("corr_levels", self.corr_levels, low=1)
        integer("corr_radius", self.corr_radius, low=0)
        if self.corr_implementation in _CUDA_CORR_IMPLEMENTATIONS:
            raise ValueError(
                f"corr_implementation {self.corr_implementation!r} needs upstream's CUDA extension, "
                f"which stepreg does not ship; use 'reg' or 'alt' (pure PyTorch, same results)"
            )
        one_of("corr_implementation", self.corr_implementation, CORR_IMPLEMENTATIONS)
        one_of("context_norm", self.context_norm, NORM_FNS)
        for name in ("shared_backbone", "slow_fast_gru", "mixed_precision"):
            boolean(name, getattr(self, name))
        if self.context_norm == "group" and any(d % 8 for d in self.cnet_dims):
            raise ValueError(f"cnet_dims must be multiples of 8 with context_norm 'group', got {self.cnet_dims!r}")
        for name in ("fnet_output_dim", "corr_encoder_dim", "flow_encoder_dim", "flow_head_dim", "mask_dim"):
            integer(name, getattr(self, name), low=1)
        integer("motion_dim", self.motion_dim, low=3)  # 2 of its channels are the flow

    @property
    def downsample_factor(self) -> int:
        """Stride of the disparity field, ``2 ** n_downsample``."""
        return 2**self.n_downsample

    # -- presets -------------------------------------------------------------
    @classmethod
    def sceneflow(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-sceneflow.pth``: the default architecture."""
        return cls._preset({}, overrides)

    @classmethod
    def middlebury(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-middlebury.pth``: the default architecture.

        Upstream's demo runs it with ``corr_implementation="alt"`` and
        ``mixed_precision=True`` on large images; pass those as overrides.
        """
        return cls._preset({}, overrides)

    @classmethod
    def eth3d(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-eth3d.pth``: the default architecture."""
        return cls._preset({}, overrides)

    @classmethod
    def realtime(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``raftstereo-realtime.pth``: shared backbone, 1/8 resolution, two
        slow-fast GRU levels (upstream evaluates it with 7 iterations)."""
        base = dict(shared_backbone=True, n_downsample=3, n_gru_layers=2, slow_fast_gru=True)
        return cls._preset(base, overrides)

    @classmethod
    def instance_norm(cls, **overrides: Any) -> "RAFTStereoConfig":
        """``iraftstereo_rvc.pth`` (iRAFT-Stereo, RVC 2022): instance-normalised context."""
        return cls._preset(dict(context_norm="instance"), overrides)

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
        base = dict(
            hidden_dims=(16, 16, 16),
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
        return cls._preset(base, overrides)


def input_sizes(config: Any) -> Tuple[int, Tuple[int, int]]:
    """``(multiple, (min_h, min_w))`` of the inputs a RAFT-Stereo with ``config`` takes (any object
    with its fields: ours, upstream's argparse namespace; a field missing or None takes the
    default). The multiple is the stride of the coarsest GRU, ``2 ** (n_downsample + n_gru_layers -
    1)``; the smallest input is one multiple high and wide enough that the correlation pyramid's
    coarsest level keeps a pixel, ``W / 2 ** n_downsample / 2 ** (corr_levels - 1) >= 1`` (the
    tiny model: 8 high, 32 wide)."""
    down = _int(getattr(config, "n_downsample", None), 2)
    multiple = 2 ** (down + _int(getattr(config, "n_gru_layers", None), 3) - 1)
    width = 2 ** (down + _int(getattr(config, "corr_levels", None), 4) - 1)
    return multiple, (multiple, max(multiple, -(-width // multiple) * multiple))


def _int(value: Any, default: int) -> int:
    """A config field as an int; ``default`` where a toolkit's config answers None (or no int)."""
    return value if isinstance(value, int) and not isinstance(value, bool) else default
