"""Feature and context encoders shared by RAFT-Stereo and IGEV-Stereo.

Follows upstream's ``core/extractor.py`` (RAFT-Stereo; IGEV-Stereo's copy of
it): :class:`BasicEncoder` (RAFT-Stereo's ``fnet``) and
:class:`MultiBasicEncoder` (the context encoder ``cnet`` of both models), built
on one trunk, :class:`_EncoderTrunk`.  The parameter names are upstream's
(``conv1``/``norm1``/``layer1``..``layer5``/``outputs08``/``outputs16``/
``outputs32``), so the published checkpoints load; the stage widths are
configurable and their defaults, :data:`DEFAULT_ENCODER_DIMS`, are upstream's.

Feature maps are ``[B, C, H, W]``.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from stepreg._checks import integer, integers, one_of
from stepreg.blocks import NORM_FNS, ResidualBlock, make_norm

__all__ = ["BasicEncoder", "MultiBasicEncoder", "DEFAULT_ENCODER_DIMS"]

#: Stage widths of RAFT-Stereo's encoders (stem/layer1, layer2, layer3).
DEFAULT_ENCODER_DIMS: tuple[int, int, int] = (64, 96, 128)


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


class _EncoderTrunk(nn.Module):
    """The stem and ``layer1``-``layer3`` that :class:`BasicEncoder` and
    :class:`MultiBasicEncoder` share, under upstream's parameter names
    (built in upstream's order, so seeded initialisation is unchanged).
    ``trunk(x)``: ``[N, 3, H, W]`` -> ``[N, dims[2], H / 2**downsample, W / 2**downsample]``."""

    def __init__(self, norm_fn: str, downsample: int, dims: Sequence[int]) -> None:
        super().__init__()
        one_of("norm_fn", norm_fn, NORM_FNS)
        integer("downsample", downsample, low=0, high=3)
        d1, d2, d3 = integers("dims", dims, 3, low=1)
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

    A subclass may rename the three head lists (IGEV-Stereo's context
    encoder): ``forward`` reads them through :attr:`head_names`, finest first.
    """

    #: Attribute names of the head lists, finest resolution first.
    head_names: tuple[str, str, str] = ("outputs08", "outputs16", "outputs32")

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

        fine, mid, coarse = (getattr(self, name) for name in self.head_names)
        outputs: list[list[torch.Tensor]] = [[f(x) for f in fine]]
        if num_layers >= 2:
            y = self.layer4(x)
            outputs.append([f(y) for f in mid])
        if num_layers == 3:
            z = self.layer5(y)
            outputs.append([f(z) for f in coarse])

        if dual_inp:
            return (*outputs, trunk)
        return tuple(outputs)
