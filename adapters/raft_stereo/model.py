"""RAFT-Stereo (Lipson, Teed & Deng, 3DV 2021), re-implemented for stepreg.

The module tree, parameter names and forward algorithm follow the reference
implementation (princeton-vl/RAFT-Stereo), so its published checkpoints load
with ``strict=True`` (after stripping DataParallel's ``module.`` prefix, see
:func:`strip_module_prefix`) and give the same outputs to float tolerance.

Sign convention: the model predicts a horizontal *flow* from the left image to
the right image, ``flow = -disparity``; all flow values are in pixels of the
resolution they are given at (full resolution for the upsampled predictions,
``1 / 2**n_downsample`` for the low-resolution field).

Hook point for stepwise regression: every refinement step calls
``self.update_block(net_list, inp_list, corr, flow, iter32=..., iter16=...)``
with ``corr`` and ``flow`` as the 3rd and 4th *positional* arguments and
returns ``(net_list, up_mask, delta_flow)``; the model then uses the returned
``delta_flow`` (so a forward hook on ``update_block`` may replace it).  With
``slow_fast_gru`` the extra coarse-GRU calls are
``self.update_block(net_list, inp_list, iter32=..., iter16=..., update=False)``
(two positional arguments) and return only the hidden states.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from stepreg.blocks import NORM_FNS, ResidualBlock

from ..checkpoint import strip_module_prefix
from ..common.extractor import BasicEncoder, MultiBasicEncoder
from ..common.update import FlowHead, cascade_grus, gru_cascade

__all__ = [
    "RAFTStereoConfig",
    "RAFTStereo",
    "BasicMotionEncoder",
    "BasicMultiUpdateBlock",
    "CorrBlock1D",
    "AltCorrBlock1D",
    "strip_module_prefix",
    "attach_sru",
]

CORR_IMPLEMENTATIONS = ("reg", "alt")
_CUDA_CORR_IMPLEMENTATIONS = ("reg_cuda", "alt_cuda")


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------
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


def coords_grid(
    batch: int,
    height: int,
    width: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Pixel coordinate grid ``[batch, 2, height, width]`` (``dtype``, float32 by default).

    Channel 0 holds the column index x, channel 1 the row index y.
    """
    ys = torch.arange(height, dtype=dtype, device=device)
    xs = torch.arange(width, dtype=dtype, device=device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack((grid_x, grid_y), dim=0)
    return grid.unsqueeze(0).repeat(batch, 1, 1, 1)


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """Upsample a low-resolution field by a learned convex combination.

    Every full-resolution pixel is a softmax-weighted average of the 3x3
    low-resolution neighbourhood of its parent pixel, the field being scaled by
    ``factor`` first (so pixel units follow the resolution).

    Args:
        flow: ``[B, D, h, w]`` field in pixels at the low resolution.
        mask: ``[B, 9 * factor**2, h, w]`` logits (channel layout
            ``(neighbour, sub-row, sub-column)``, as produced by RAFT's mask head).
        factor: upsampling factor (``2 ** n_downsample``).

    Returns:
        ``[B, D, factor * h, factor * w]`` field in pixels at the full resolution.
    """
    batch, dim, height, width = flow.shape
    weights = mask.view(batch, 1, 9, factor, factor, height, width)
    weights = torch.softmax(weights, dim=2)

    # The 3x3 neighbourhood of every low-resolution pixel, as 9 channels.
    neighbours = F.unfold(factor * flow, kernel_size=(3, 3), padding=1)
    neighbours = neighbours.view(batch, dim, 9, 1, 1, height, width)

    up = torch.sum(weights * neighbours, dim=2)  # [B, D, f, f, h, w]
    # Interleave sub-pixels: [B, D, h, f, w, f] -> [B, D, h*f, w*f].
    up = up.permute(0, 1, 4, 2, 5, 3)
    return up.reshape(batch, dim, factor * height, factor * width)


def bilinear_upsample_flow(flow: torch.Tensor, factor: int) -> torch.Tensor:
    """Bilinear (``align_corners=True``) upsampling of a flow field by ``factor``.

    ``[B, D, h, w] -> [B, D, factor*h, factor*w]``; values are multiplied by
    ``factor`` so that they stay in pixels of the output resolution.
    """
    size = (factor * flow.shape[2], factor * flow.shape[3])
    return factor * F.interpolate(flow, size=size, mode="bilinear", align_corners=True)


# ---------------------------------------------------------------------------
# Correlation
# ---------------------------------------------------------------------------
def _all_pairs_correlation(fmap1: torch.Tensor, fmap2: torch.Tensor) -> torch.Tensor:
    """Row-wise correlation ``[B, H, W1, 1, W2]`` of two ``[B, D, H, W]`` maps, over ``sqrt(D)``."""
    batch, dim, height, width1 = fmap1.shape
    width2 = fmap2.shape[3]
    corr = torch.einsum("bdhw,bdhv->bhwv", fmap1, fmap2)
    corr = corr.reshape(batch, height, width1, 1, width2).contiguous()
    return corr / torch.sqrt(torch.tensor(dim).float())


class CorrBlock1D:
    """All-pairs 1-D correlation pyramid (``corr_implementation="reg"``).

    The volume ``C[b, h, x1, x2] = <f1[b, :, h, x1], f2[b, :, h, x2]> / sqrt(D)``
    is computed once; level ``i`` averages it over pairs of ``x2`` ``i`` times.

    Args:
        fmap1, fmap2: ``[B, D, H, W]`` left and right features (float32).
        num_levels: pyramid levels.
        radius: lookup radius.

    ``__call__(coords)``: ``coords`` ``[B, 2, H, W]`` are the current matching
    positions in the right image (channel 0: x, in feature pixels).  Returns
    ``[B, num_levels * (2 * radius + 1), H, W]``: at level ``i`` the volume
    sampled (linearly, zero outside) at ``x / 2**i + k`` for
    ``k = -radius..radius``.
    """

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, num_levels: int = 4, radius: int = 4) -> None:
        self.num_levels = num_levels
        self.radius = radius
        corr = _all_pairs_correlation(fmap1, fmap2)
        batch, height, width1, _, width2 = corr.shape
        # One "image" of size 1 x W2 per left pixel, so grid_sample does 1-D lookups.
        corr = corr.reshape(batch * height * width1, 1, 1, width2)
        self.corr_pyramid = [corr]
        for _ in range(num_levels - 1):
            corr = F.avg_pool2d(corr, kernel_size=(1, 2), stride=(1, 2))
            self.corr_pyramid.append(corr)

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        r = self.radius
        x = coords[:, :1].permute(0, 2, 3, 1)  # [B, H, W, 1]
        batch, height, width, _ = x.shape
        x = x.reshape(batch * height * width, 1, 1, 1)
        offsets = torch.linspace(-r, r, 2 * r + 1, device=coords.device).view(1, 1, 2 * r + 1, 1)

        levels = []
        for i, corr in enumerate(self.corr_pyramid):
            x_level = offsets + x / 2**i  # [BHW, 1, 2r+1, 1], pixels of this level
            # grid_sample coordinates in [-1, 1] (align_corners=True, as upstream); y = 0
            # is the only row. A level one column wide (small inputs, deep pyramids)
            # has no align_corners=True scale (upstream divides by W - 1 = 0 and gets
            # NaN): there the same pixel-centre mapping is written with align_corners=False.
            width2 = corr.shape[-1]
            if width2 > 1:
                x_norm, corners = 2 * x_level / (width2 - 1) - 1, True
            else:
                x_norm, corners = (2 * x_level + 1) / width2 - 1, False
            grid = torch.cat([x_norm, torch.zeros_like(x_norm)], dim=-1)
            sampled = F.grid_sample(corr, grid, align_corners=corners)  # [BHW, 1, 1, 2r+1]
            levels.append(sampled.view(batch, height, width, -1))

        out = torch.cat(levels, dim=-1)
        return out.permute(0, 3, 1, 2).contiguous()


class AltCorrBlock1D:
    """Memory-light correlation lookup (``corr_implementation="alt"``).

    Gives the same values as :class:`CorrBlock1D` without storing the
    ``H * W * W`` volume: for every lookup it gathers the right-image features
    at the two integer columns around the sample position, takes their dot
    products with the left features and interpolates linearly (level ``i``
    uses the right features averaged over pairs of columns ``i`` times, which
    by linearity equals pooling the volume).  Peak memory is
    ``O((2 * radius + 2) * B * D * H * W)`` per call instead of the volume's
    ``O(B * H * W * W)``.

    Same arguments, call signature and output as :class:`CorrBlock1D`.
    """

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, num_levels: int = 4, radius: int = 4) -> None:
        self.num_levels = num_levels
        self.radius = radius
        self.fmap1 = fmap1
        self.scale = 1.0 / math.sqrt(fmap1.shape[1])
        self.fmap2_pyramid = [fmap2]
        for _ in range(num_levels - 1):
            fmap2 = F.avg_pool2d(fmap2, kernel_size=(1, 2), stride=(1, 2))
            self.fmap2_pyramid.append(fmap2)

    def _dot_at_columns(self, fmap2: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
        """``<f1[b,:,h,w], f2[b,:,h,columns[b,h,w]]> / sqrt(D)``, 0 where the column is outside."""
        batch, dim, height, width2 = fmap2.shape
        inside = (columns >= 0) & (columns < width2)
        index = columns.clamp(0, width2 - 1).unsqueeze(1).expand(batch, dim, height, columns.shape[-1])
        picked = torch.gather(fmap2, 3, index)  # [B, D, H, W1]
        dots = torch.sum(picked * self.fmap1, dim=1) * self.scale
        return dots * inside.to(dots.dtype)

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        r = self.radius
        x = coords[:, 0]  # [B, H, W]
        levels = []
        for i, fmap2 in enumerate(self.fmap2_pyramid):
            x_level = x / 2**i
            left = torch.floor(x_level)
            frac = x_level - left
            left = left.long()
            # Dot products at the 2r+2 integer columns left-r .. left+r+1.
            dots = [self._dot_at_columns(fmap2, left + k) for k in range(-r, r + 2)]
            for k in range(2 * r + 1):
                levels.append((1 - frac) * dots[k] + frac * dots[k + 1])
        return torch.stack(levels, dim=1)


# ---------------------------------------------------------------------------
# Update block
# ---------------------------------------------------------------------------
class BasicMotionEncoder(nn.Module):
    """Encodes the correlation lookup and the current flow into motion features.

    ``forward(flow, corr)``: ``flow`` ``[B, 2, H, W]``, ``corr``
    ``[B, corr_levels * (2 * corr_radius + 1), H, W]`` -> ``[B, motion_dim, H, W]``
    (the last two channels are ``flow`` itself).
    """

    def __init__(self, config: RAFTStereoConfig) -> None:
        super().__init__()
        corr_planes = config.corr_levels * (2 * config.corr_radius + 1)
        c, f = config.corr_encoder_dim, config.flow_encoder_dim
        self.convc1 = nn.Conv2d(corr_planes, c, 1, padding=0)
        self.convc2 = nn.Conv2d(c, c, 3, padding=1)
        self.convf1 = nn.Conv2d(2, f, 7, padding=3)
        self.convf2 = nn.Conv2d(f, f, 3, padding=1)
        self.conv = nn.Conv2d(c + f, config.motion_dim - 2, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flo = F.relu(self.convf2(F.relu(self.convf1(flow))))
        out = F.relu(self.conv(torch.cat([cor, flo], dim=1)))
        return torch.cat([out, flow], dim=1)


class BasicMultiUpdateBlock(nn.Module):
    """The multi-level GRU refinement step of RAFT-Stereo.

    Three ConvGRUs at the disparity resolution (``gru08``), half of it
    (``gru16``) and a quarter of it (``gru32``); each level receives its
    neighbours' hidden states (pooled from finer / interpolated from coarser).
    All three GRUs exist whatever ``n_gru_layers`` is (as in the checkpoints),
    only the first ``n_gru_layers`` are run.

    ``forward(net, inp, corr=None, flow=None, iter08=True, iter16=True,
    iter32=True, update=True)``:

    * ``net``: hidden states, finest first (``[B, hidden_dims[2 - i], h_i, w_i]``);
    * ``inp``: per level, the context terms ``[cz, cr, cq]`` (same shapes);
    * ``corr``: ``[B, corr_levels * (2r + 1), h, w]``, ``flow``: ``[B, 2, h, w]``
      (needed when ``iter08``);
    * returns the new ``net`` list if ``update=False``, else
      ``(net, mask, delta_flow)`` with the upsampling logits
      ``[B, 9 * 4**n_downsample, h, w]`` (scaled by 0.25) and the flow update
      ``[B, 2, h, w]`` in pixels at the disparity resolution.

    The input list is not modified; a new list is returned.
    """

    def __init__(self, config: RAFTStereoConfig, hidden_dims: list[int] | None = None) -> None:
        super().__init__()
        hidden_dims = list(config.hidden_dims if hidden_dims is None else hidden_dims)
        self.n_gru_layers = config.n_gru_layers
        self.encoder = BasicMotionEncoder(config)
        self.gru08, self.gru16, self.gru32 = cascade_grus(hidden_dims, config.motion_dim, config.n_gru_layers)
        self.flow_head = FlowHead(hidden_dims[2], hidden_dim=config.flow_head_dim, output_dim=2)
        factor = config.downsample_factor
        self.mask = nn.Sequential(
            nn.Conv2d(hidden_dims[2], config.mask_dim, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(config.mask_dim, factor**2 * 9, 1, padding=0),
        )

    def forward(
        self,
        net: list[torch.Tensor],
        inp: list[list[torch.Tensor]],
        corr: torch.Tensor | None = None,
        flow: torch.Tensor | None = None,
        iter08: bool = True,
        iter16: bool = True,
        iter32: bool = True,
        update: bool = True,
    ):
        def motion() -> torch.Tensor:
            if corr is None or flow is None:
                raise ValueError("update_block needs corr and flow to update the finest GRU (iter08=True)")
            return self.encoder(flow, corr)

        net = gru_cascade(net, inp, (self.gru08, self.gru16, self.gru32), self.n_gru_layers,
                          (iter08, iter16, iter32), motion)

        if not update:
            return net

        delta_flow = self.flow_head(net[0])
        mask = 0.25 * self.mask(net[0])  # scaled to balance gradients (upstream)
        return net, mask, delta_flow


# ---------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------
class RAFTStereo(nn.Module):
    """RAFT-Stereo with upstream's module names (``cnet``, ``fnet`` or
    ``conv2``, ``context_zqr_convs``, ``update_block``).

    Args:
        config: a :class:`RAFTStereoConfig` (default: the published architecture).
    """

    def __init__(self, config: RAFTStereoConfig | None = None) -> None:
        super().__init__()
        config = RAFTStereoConfig() if config is None else config
        config.validate()
        self.config = config
        hidden_dims = config.hidden_dims
        context_dims = hidden_dims

        self.cnet = MultiBasicEncoder(
            output_dim=[hidden_dims, context_dims],
            norm_fn=config.context_norm,
            downsample=config.n_downsample,
            dims=config.cnet_dims,
        )
        self.update_block = BasicMultiUpdateBlock(config, hidden_dims=hidden_dims)
        # One conv per GRU level (finest first) turning the context into the
        # GRU's z/r/q biases.  hidden_dims is ordered coarse to fine, so level i
        # uses entry 2 - i (upstream indexes entry i, the same thing for the
        # symmetric dims every checkpoint uses).
        self.context_zqr_convs = nn.ModuleList(
            [
                nn.Conv2d(context_dims[2 - i], hidden_dims[2 - i] * 3, 3, padding=1)
                for i in range(config.n_gru_layers)
            ]
        )
        if config.shared_backbone:
            width = config.cnet_dims[2]
            self.conv2 = nn.Sequential(
                ResidualBlock(width, width, "instance", stride=1),
                nn.Conv2d(width, config.fnet_output_dim, 3, padding=1),
            )
        else:
            self.fnet = BasicEncoder(
                output_dim=config.fnet_output_dim,
                norm_fn="instance",
                downsample=config.n_downsample,
                dims=config.fnet_dims,
            )

    # -- helpers -------------------------------------------------------------
    def freeze_bn(self) -> None:
        """Put every BatchNorm in eval mode (use running statistics), as upstream's trainer does."""
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()

    def initialize_flow(self, fmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Two identical coordinate grids ``[B, 2, h, w]`` at ``fmap``'s resolution;
        the flow is ``coords1 - coords0``."""
        batch, _, height, width = fmap.shape
        dtype = torch.promote_types(fmap.dtype, torch.float32)  # float32 under autocast
        coords0 = coords_grid(batch, height, width, device=fmap.device, dtype=dtype)
        coords1 = coords_grid(batch, height, width, device=fmap.device, dtype=dtype)
        return coords0, coords1

    def upsample_flow(self, flow: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Convex upsampling ``[B, D, h, w] -> [B, D, h * 2**n, w * 2**n]`` (pixels of each resolution)."""
        return convex_upsample(flow, mask, self.config.downsample_factor)

    def _autocast(self, device: torch.device):
        if self.config.mixed_precision and device.type == "cuda":
            return torch.amp.autocast("cuda", enabled=True)
        return contextlib.nullcontext()

    # -- forward -------------------------------------------------------------
    def forward(
        self,
        image1: torch.Tensor,
        image2: torch.Tensor,
        iters: int = 12,
        flow_init: torch.Tensor | None = None,
        test_mode: bool = False,
    ) -> list[torch.Tensor] | tuple[torch.Tensor, torch.Tensor]:
        """Estimate the left-to-right flow (``-disparity``) of a rectified pair.

        Args:
            image1: left images ``[B, 3, H, W]``, values in 0..255.  ``H`` and
                ``W`` must be multiples of ``2 ** n_downsample`` for the outputs
                to be ``H x W`` (upstream pads inputs to multiples of 32).
            image2: right images, same shape.
            iters: number of GRU refinement steps.
            flow_init: optional initial low-resolution flow ``[B, 2, h, w]``
                (``h = H / 2**n_downsample``), in pixels at that resolution.
            test_mode: return only the final estimate (see below).

        Returns:
            Training (``test_mode=False``): a list of ``iters`` tensors
            ``[B, 1, H, W]``, the full-resolution flow after each step (pixels
            at full resolution; disparity is its negative).
            ``test_mode=True``: ``(flow_low, flow_up)`` with the final
            low-resolution flow ``[B, 2, h, w]`` (vertical channel zero, pixels
            at the low resolution) and its upsampled ``[B, 1, H, W]``.
        """
        cfg = self.config
        if isinstance(iters, bool) or not isinstance(iters, int) or iters < 1:
            raise ValueError(f"iters must be an int >= 1, got {iters!r}")
        if image1.shape != image2.shape or image1.dim() != 4 or image1.shape[1] != 3:
            raise ValueError(
                f"image1 and image2 must both be [B, 3, H, W], got {tuple(image1.shape)} and {tuple(image2.shape)}"
            )
        image1 = (2 * (image1 / 255.0) - 1.0).contiguous()
        image2 = (2 * (image2 / 255.0) - 1.0).contiguous()

        with self._autocast(image1.device):
            if cfg.shared_backbone:
                *cnet_list, trunk = self.cnet(
                    torch.cat((image1, image2), dim=0), dual_inp=True, num_layers=cfg.n_gru_layers
                )
                fmap1, fmap2 = self.conv2(trunk).split(dim=0, split_size=trunk.shape[0] // 2)
            else:
                cnet_list = self.cnet(image1, num_layers=cfg.n_gru_layers)
                fmap1, fmap2 = self.fnet([image1, image2])
            net_list = [torch.tanh(heads[0]) for heads in cnet_list]
            inp_list = [torch.relu(heads[1]) for heads in cnet_list]
            # The context's contribution to the GRU gates is constant over the
            # iterations: compute it once and split it into (cz, cr, cq).
            inp_list = [
                list(conv(x).split(split_size=conv.out_channels // 3, dim=1))
                for x, conv in zip(inp_list, self.context_zqr_convs)
            ]

        # The correlation is always computed in (at least) float32.
        corr_dtype = torch.promote_types(fmap1.dtype, torch.float32)
        fmap1, fmap2 = fmap1.to(corr_dtype), fmap2.to(corr_dtype)
        corr_block = CorrBlock1D if cfg.corr_implementation == "reg" else AltCorrBlock1D
        corr_fn = corr_block(fmap1, fmap2, num_levels=cfg.corr_levels, radius=cfg.corr_radius)

        coords0, coords1 = self.initialize_flow(net_list[0])
        if flow_init is not None:
            coords1 = coords1 + flow_init

        n = cfg.n_gru_layers
        flow_predictions: list[torch.Tensor] = []
        flow_up = None
        for itr in range(iters):
            coords1 = coords1.detach()
            corr = corr_fn(coords1)
            flow = coords1 - coords0
            with self._autocast(image1.device):
                if n == 3 and cfg.slow_fast_gru:  # extra step of the coarsest GRU
                    net_list = self.update_block(net_list, inp_list, iter32=True, iter16=False, iter08=False, update=False)
                if n >= 2 and cfg.slow_fast_gru:  # extra step of the two coarse GRUs
                    net_list = self.update_block(net_list, inp_list, iter32=n == 3, iter16=True, iter08=False, update=False)
                net_list, up_mask, delta_flow = self.update_block(
                    net_list, inp_list, corr, flow, iter32=n == 3, iter16=n >= 2
                )

            # Stereo: the match lies on the same row, so the vertical update is zero.
            delta_flow[:, 1] = 0.0
            coords1 = coords1 + delta_flow

            if test_mode and itr < iters - 1:
                continue  # only the last step is upsampled at test time

            if up_mask is None:
                flow_up = bilinear_upsample_flow(coords1 - coords0, cfg.downsample_factor)
            else:
                flow_up = self.upsample_flow(coords1 - coords0, up_mask)
            flow_up = flow_up[:, :1]
            flow_predictions.append(flow_up)

        if test_mode:
            return coords1 - coords0, flow_up
        return flow_predictions


def attach_sru(model: nn.Module, m: float = 5.0, after: int = 0):
    """Attach SR-Stereo's Stepwise Regression Unit to a RAFT-Stereo model (ours or
    an upstream object): ``model.sru`` reads the correlation lookup
    (corr_levels·(2·corr_radius+1) channels) and range-controls every update's
    delta flow to ``|Δ| ≤ 1.5·m`` (m = 5 for RAFT-Stereo in the paper); the first
    ``after`` updates of each forward pass stay unconstrained. Returns a handle
    whose ``remove()`` restores the original model. See
    :func:`stepreg.adapters.attach_sru`."""
    from ..sru import attach_sru as _attach

    return _attach(model, m=m, after=after)
