"""The refinement step of RAFT-Stereo: motion encoder and multi-level update block.

Follows upstream's ``core/update.py`` (``BasicMotionEncoder``,
``BasicMultiUpdateBlock``); the GRUs, the flow head and the coarse-to-fine
cascade are the shared ones of :mod:`stepreg.adapters.common.update`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..common.update import FlowHead, cascade_grus, gru_cascade
from .config import RAFTStereoConfig

__all__ = ["BasicMotionEncoder", "BasicMultiUpdateBlock"]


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
