"""Model layers shared by the vendored RAFT-Stereo and IGEV-Stereo.

Everything here is written so that the published checkpoints load under their
original parameter names (``convz``/``convr``/``convq`` for the GRUs,
``conv1``/``norm1``/``layer1``..``layer5``/``outputs08``/``outputs16``/
``outputs32`` for the encoders, ...).  Widths are configurable, but the
defaults always reproduce the upstream architecture exactly.

Conventions used throughout:

* feature maps are ``[B, C, H, W]``;
* "flow" is a two-channel ``[B, 2, h, w]`` field in pixels of the resolution it
  lives at; for stereo its x channel is ``-disparity`` and its y channel is 0.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from stepreg.blocks import NORM_FNS, ResidualBlock, make_norm

__all__ = [
    "ConvGRU",
    "FlowHead",
    "BasicEncoder",
    "MultiBasicEncoder",
    "pool2x",
    "pool4x",
    "interp",
    "gru_cascade",
    "coords_grid",
    "convex_upsample",
    "bilinear_upsample_flow",
    "DEFAULT_ENCODER_DIMS",
]

#: Stage widths of RAFT-Stereo's encoders (stem/layer1, layer2, layer3).
DEFAULT_ENCODER_DIMS: tuple[int, int, int] = (64, 96, 128)


# ---------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------
def pool2x(x: torch.Tensor) -> torch.Tensor:
    """Halve the resolution with a 3x3 average pool (stride 2, padding 1).

    ``[B, C, H, W] -> [B, C, ceil(H / 2), ceil(W / 2)]``; used to pass a finer
    GRU's hidden state to the next coarser GRU.
    """
    return F.avg_pool2d(x, kernel_size=3, stride=2, padding=1)


def pool4x(x: torch.Tensor) -> torch.Tensor:
    """Quarter the resolution with a 5x5 average pool (stride 4, padding 1)."""
    return F.avg_pool2d(x, kernel_size=5, stride=4, padding=1)


def interp(x: torch.Tensor, dest: torch.Tensor) -> torch.Tensor:
    """Bilinearly resize ``x`` to the spatial size of ``dest`` (``align_corners=True``).

    Used to pass a coarser GRU's hidden state to the next finer GRU.
    """
    return F.interpolate(x, size=dest.shape[2:], mode="bilinear", align_corners=True)


def cascade_grus(hidden_dims: "Sequence[int]", motion_dim: int, n_layers: int) -> "tuple[ConvGRU, ConvGRU, ConvGRU]":
    """The (finest, middle, coarsest) ConvGRUs that :func:`gru_cascade` drives,
    built in that order (as upstream, so seeded initialisation matches).

    ``hidden_dims``: state channels ordered *coarse to fine* (upstream's
    ``hidden_dims``); ``motion_dim``: channels of the motion features the finest
    GRU reads. Each GRU's input is what :func:`gru_cascade` concatenates for it
    with ``n_layers`` levels: the finest reads motion (+ the middle state), the
    middle the pooled finest (+ the coarsest) state, the coarsest the pooled middle one.
    """
    coarse, mid, fine = hidden_dims
    return (ConvGRU(fine, motion_dim + mid * (n_layers > 1)),
            ConvGRU(mid, coarse * (n_layers == 3) + fine),
            ConvGRU(coarse, mid))


def gru_cascade(
    net: "list[torch.Tensor]",
    inp,
    grus: "tuple[nn.Module, nn.Module, nn.Module]",
    n_layers: int,
    levels: "tuple[bool, bool, bool]",
    motion,
    resize=interp,
) -> "list[torch.Tensor]":
    """One refinement of the multi-resolution GRU states (RAFT-Stereo, IGEV-Stereo).

    ``net``: hidden states, finest first; ``inp``: per level the context
    ``(cz, cr, cq)``; ``grus``: the (finest, middle, coarsest) ConvGRUs;
    ``levels``: which of (finest, middle, coarsest) to update this call. Coarse
    to fine: the coarsest GRU reads the pooled middle state, the middle one the
    pooled finest state (and the resized coarsest with three levels), the finest
    one ``motion()`` (called only then) and the resized middle state. Returns a
    new list; ``net`` is not modified.
    """
    net = list(net)
    fine, mid, coarse = grus
    do_fine, do_mid, do_coarse = levels
    if do_coarse:
        net[2] = coarse(net[2], *inp[2], pool2x(net[1]))
    if do_mid:
        if n_layers > 2:
            net[1] = mid(net[1], *inp[1], pool2x(net[0]), resize(net[2], net[1]))
        else:
            net[1] = mid(net[1], *inp[1], pool2x(net[0]))
    if do_fine:
        features = motion()
        if n_layers > 1:
            net[0] = fine(net[0], *inp[0], features, resize(net[1], net[0]))
        else:
            net[0] = fine(net[0], *inp[0], features)
    return net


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


def _check_norm(norm_fn: str) -> None:
    if norm_fn not in NORM_FNS:
        raise ValueError(f"norm_fn must be one of {NORM_FNS}, got {norm_fn!r}")


def _stem_norm(norm_fn: str, channels: int) -> nn.Module:
    """Normalisation after an encoder's 7x7 stem (group norm has 8 groups there)."""
    if norm_fn == "group":
        return nn.GroupNorm(num_groups=8, num_channels=channels)
    return make_norm(norm_fn, channels)


def _init_encoder_weights(module: nn.Module) -> None:
    """Initialisation used by RAFT-Stereo's encoders (irrelevant when loading weights)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.InstanceNorm2d, nn.GroupNorm)):
            if m.weight is not None:
                nn.init.constant_(m.weight, 1)
            if m.bias is not None:
                nn.init.constant_(m.bias, 0)


def _stage(in_planes: int, planes: int, norm_fn: str, stride: int) -> nn.Sequential:
    """Two residual blocks; the first one may change width and stride."""
    return nn.Sequential(
        ResidualBlock(in_planes, planes, norm_fn, stride=stride),
        ResidualBlock(planes, planes, norm_fn, stride=1),
    )


def _check_dims(dims: Sequence[int]) -> tuple[int, int, int]:
    dims = tuple(dims)
    if len(dims) != 3 or not all(isinstance(d, int) and d > 0 for d in dims):
        raise ValueError(f"dims must be three positive ints, got {dims!r}")
    return dims  # type: ignore[return-value]


def _check_downsample(downsample: int) -> None:
    if not (isinstance(downsample, int) and 0 <= downsample <= 3):
        raise ValueError(f"downsample must be an int in 0..3, got {downsample!r}")


# ---------------------------------------------------------------------------
# Recurrent unit and heads
# ---------------------------------------------------------------------------
class ConvGRU(nn.Module):
    """Convolutional GRU with externally supplied context biases.

    Args:
        hidden_dim: channels of the hidden state ``h``.
        input_dim: total channels of the inputs ``*x_list`` (concatenated).
        kernel_size: size of the three square convolutions.

    ``forward(h, cz, cr, cq, *x_list)``: ``h`` is ``[B, hidden_dim, H, W]``;
    ``cz``, ``cr``, ``cq`` are ``[B, hidden_dim, H, W]`` context terms added to
    the update gate, reset gate and candidate pre-activations; ``x_list`` are
    ``[B, C_i, H, W]`` inputs with ``sum(C_i) == input_dim``.  Returns the new
    hidden state, same shape as ``h``.
    """

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 3) -> None:
        super().__init__()
        in_channels = hidden_dim + input_dim
        padding = kernel_size // 2
        self.convz = nn.Conv2d(in_channels, hidden_dim, kernel_size, padding=padding)
        self.convr = nn.Conv2d(in_channels, hidden_dim, kernel_size, padding=padding)
        self.convq = nn.Conv2d(in_channels, hidden_dim, kernel_size, padding=padding)

    def forward(
        self, h: torch.Tensor, cz: torch.Tensor, cr: torch.Tensor, cq: torch.Tensor, *x_list: torch.Tensor
    ) -> torch.Tensor:
        x = torch.cat(x_list, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)  # update gate
        r = torch.sigmoid(self.convr(hx) + cr)  # reset gate
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)  # candidate
        return (1 - z) * h + z * q


class FlowHead(nn.Module):
    """Two 3x3 convolutions that regress a flow update from a hidden state.

    ``[B, input_dim, H, W] -> [B, output_dim, H, W]`` (``conv1 -> ReLU -> conv2``).
    """

    def __init__(self, input_dim: int = 128, hidden_dim: int = 256, output_dim: int = 2) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, output_dim, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.relu(self.conv1(x)))


# ---------------------------------------------------------------------------
# Encoders
# ---------------------------------------------------------------------------
class _EncoderTrunk(nn.Module):
    """The stem and ``layer1``-``layer3`` that :class:`BasicEncoder` and
    :class:`MultiBasicEncoder` share, under upstream's parameter names
    (built in upstream's order, so seeded initialisation is unchanged).
    ``trunk(x)``: ``[N, 3, H, W]`` -> ``[N, dims[2], H / 2**downsample, W / 2**downsample]``."""

    def __init__(self, norm_fn: str, downsample: int, dims: Sequence[int]) -> None:
        super().__init__()
        _check_norm(norm_fn)
        _check_downsample(downsample)
        d1, d2, d3 = _check_dims(dims)
        self.dims = (d1, d2, d3)
        self.norm_fn = norm_fn
        self.downsample = downsample

        self.norm1 = _stem_norm(norm_fn, d1)
        self.conv1 = nn.Conv2d(3, d1, kernel_size=7, stride=1 + (downsample > 2), padding=3)
        self.relu1 = nn.ReLU(inplace=True)

        self.layer1 = _stage(d1, d1, norm_fn, stride=1)
        self.layer2 = _stage(d1, d2, norm_fn, stride=1 + (downsample > 1))
        self.layer3 = _stage(d2, d3, norm_fn, stride=1 + (downsample > 0))

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.layer3(self.layer2(self.layer1(x)))


class BasicEncoder(_EncoderTrunk):
    """RAFT-Stereo's feature encoder (``fnet``).

    ``conv1`` (7x7) -> ``norm1`` -> ReLU -> ``layer1``/``layer2``/``layer3``
    (two residual blocks each) -> ``conv2`` (1x1).  The total stride is
    ``2 ** downsample``; the stem, ``layer2`` and ``layer3`` each halve the
    resolution when ``downsample`` is greater than 2, 1 and 0 respectively.

    Args:
        output_dim: channels of the output features.
        norm_fn: ``"group" | "batch" | "instance" | "none"``.
        dropout: ``Dropout2d`` probability applied in training (0 disables it).
        downsample: 0..3, log2 of the output stride.
        dims: widths of the stem/``layer1``, ``layer2`` and ``layer3``
            (upstream: ``(64, 96, 128)``).

    ``forward(x)``: ``x`` is ``[B, 3, H, W]`` or a list/tuple of such tensors
    (run as one batch, split again afterwards).  Returns
    ``[B, output_dim, H / 2**downsample, W / 2**downsample]`` (rounded up), or a
    tuple of those for list input.
    """

    def __init__(
        self,
        output_dim: int = 128,
        norm_fn: str = "batch",
        dropout: float = 0.0,
        downsample: int = 3,
        dims: Sequence[int] = DEFAULT_ENCODER_DIMS,
    ) -> None:
        super().__init__(norm_fn, downsample, dims)
        d3 = self.dims[2]

        self.conv2 = nn.Conv2d(d3, output_dim, kernel_size=1)
        self.dropout = nn.Dropout2d(p=dropout) if dropout > 0 else None
        _init_encoder_weights(self)

    def forward(self, x: torch.Tensor | Sequence[torch.Tensor]) -> torch.Tensor | tuple[torch.Tensor, ...]:
        is_list = isinstance(x, (list, tuple))
        if is_list:
            batch = x[0].shape[0]
            x = torch.cat(list(x), dim=0)

        x = self.trunk(x)
        x = self.conv2(x)
        if self.training and self.dropout is not None:
            x = self.dropout(x)

        if is_list:
            return x.split(split_size=batch, dim=0)
        return x


class MultiBasicEncoder(_EncoderTrunk):
    """RAFT-Stereo's context encoder (``cnet``), with outputs at three resolutions.

    The trunk is the :class:`BasicEncoder` trunk (stride ``2 ** downsample``)
    followed by ``layer4`` and ``layer5`` (stride 2 each).  For every entry
    ``dim`` of ``output_dim`` (a triple ordered *coarse to fine*, as upstream's
    ``hidden_dims``) there is one head per resolution:

    * ``outputs08[k]``: residual block + 3x3 conv to ``dim[2]`` channels at
      stride ``2 ** downsample`` (called "1/8" upstream whatever the stride);
    * ``outputs16[k]``: same, to ``dim[1]`` channels, at twice that stride;
    * ``outputs32[k]``: a 3x3 conv to ``dim[0]`` channels, at four times it.

    RAFT-Stereo uses ``output_dim=[hidden_dims, context_dims]``: head 0 makes
    the initial GRU hidden state, head 1 the context features.

    Args:
        output_dim: list of ``[c32, c16, c08]`` channel triples, one per head.
        norm_fn: ``"group" | "batch" | "instance" | "none"``.
        dropout: stored for compatibility; upstream never applies it here.
        downsample: 0..3, log2 of the stride of the finest outputs.
        dims: widths of the stem/``layer1``, ``layer2`` and ``layer3``
            (upstream ``(64, 96, 128)``); ``layer4``, ``layer5`` and the heads
            keep ``dims[2]`` channels.

    ``forward(x, dual_inp=False, num_layers=3)``: ``x`` is ``[N, 3, H, W]``.
    Returns a tuple with one list per resolution, finest first (``num_layers``
    of them, 1..3), each list holding one ``[B, dim_k, h, w]`` tensor per head.
    With ``dual_inp=True``, ``x`` stacks two image batches (``N = 2B``): the
    heads only see the first half, and the full-batch trunk features
    ``[2B, dims[2], H / 2**downsample, W / 2**downsample]`` are appended as the
    last tuple element (RAFT-Stereo's shared-backbone mode).
    """

    def __init__(
        self,
        output_dim: Sequence[Sequence[int]] = ((128, 128, 128),),
        norm_fn: str = "batch",
        dropout: float = 0.0,
        downsample: int = 3,
        dims: Sequence[int] = DEFAULT_ENCODER_DIMS,
    ) -> None:
        super().__init__(norm_fn, downsample, dims)
        d3 = self.dims[2]
        self.layer4 = _stage(d3, d3, norm_fn, stride=2)
        self.layer5 = _stage(d3, d3, norm_fn, stride=2)

        def head(out_channels: int) -> nn.Sequential:
            return nn.Sequential(
                ResidualBlock(d3, d3, norm_fn, stride=1),
                nn.Conv2d(d3, out_channels, 3, padding=1),
            )

        self.outputs08 = nn.ModuleList([head(dim[2]) for dim in output_dim])
        self.outputs16 = nn.ModuleList([head(dim[1]) for dim in output_dim])
        self.outputs32 = nn.ModuleList([nn.Conv2d(d3, dim[0], 3, padding=1) for dim in output_dim])

        self.dropout = nn.Dropout2d(p=dropout) if dropout > 0 else None
        _init_encoder_weights(self)

    def forward(self, x: torch.Tensor, dual_inp: bool = False, num_layers: int = 3) -> tuple:
        if num_layers not in (1, 2, 3):
            raise ValueError(f"num_layers must be 1, 2 or 3, got {num_layers!r}")
        x = self.trunk(x)

        trunk = x
        if dual_inp:
            x = x[: x.shape[0] // 2]  # the heads only see the first image batch

        outputs: list[list[torch.Tensor]] = [[f(x) for f in self.outputs08]]
        if num_layers >= 2:
            y = self.layer4(x)
            outputs.append([f(y) for f in self.outputs16])
        if num_layers == 3:
            z = self.layer5(y)
            outputs.append([f(z) for f in self.outputs32])

        if dual_inp:
            return (*outputs, trunk)
        return tuple(outputs)
