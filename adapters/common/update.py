"""The recurrent update shared by RAFT-Stereo and IGEV-Stereo.

Follows upstream's ``core/update.py`` (RAFT-Stereo; IGEV-Stereo's is a copy):
:class:`ConvGRU` and :class:`FlowHead` under upstream's parameter names
(``convz``/``convr``/``convq``, ``conv1``/``conv2``), the resolution changes
that pass hidden states between GRU levels (:func:`pool2x`, :func:`interp`),
and the coarse-to-fine multi-level step both update blocks run
(:func:`cascade_grus` builds the GRUs, :func:`gru_cascade` runs them).

Feature maps are ``[B, C, H, W]``; hidden states are listed finest first,
while ``hidden_dims`` triples are ordered coarse to fine (as upstream).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ConvGRU", "FlowHead", "pool2x", "pool4x", "interp", "cascade_grus", "gru_cascade"]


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


def cascade_grus(hidden_dims: Sequence[int], motion_dim: int, n_layers: int) -> tuple[ConvGRU, ConvGRU, ConvGRU]:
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
    net: Sequence[torch.Tensor],
    inp: Sequence[Sequence[torch.Tensor]],
    grus: tuple[nn.Module, nn.Module, nn.Module],
    n_layers: int,
    levels: tuple[bool, bool, bool],
    motion: Callable[[], torch.Tensor],
    resize: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = interp,
) -> list[torch.Tensor]:
    """One refinement of the multi-resolution GRU states (RAFT-Stereo, IGEV-Stereo).

    ``net``: hidden states, finest first (level ``i``: ``[B, C_i, h / 2**i, w / 2**i]``);
    ``inp``: per level the context ``(cz, cr, cq)``, each shaped like that
    level's state; ``grus``: the (finest, middle, coarsest) ConvGRUs;
    ``levels``: which of (finest, middle, coarsest) to update this call;
    ``resize(x, dest)``: brings a coarser state to ``dest``'s size
    (:func:`interp` by default). Coarse to fine: the coarsest GRU reads the
    pooled middle state, the middle one the pooled finest state (and the resized
    coarsest with three levels), the finest one ``motion()`` (called only then)
    and the resized middle state. Returns a new list; ``net`` is not modified.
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
