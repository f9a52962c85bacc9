"""The refinement step of IGEV-Stereo: motion encoder and multi-level update block.

Follows upstream's ``core/update.py`` (``BasicMotionEncoder``,
``BasicMultiUpdateBlock``); the GRUs, the disparity head and the
coarse-to-fine cascade are the shared ones of :mod:`stepreg.adapters.common.update`.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..common.update import FlowHead, cascade_grus, gru_cascade
from .config import IGEVStereoConfig

__all__ = ["BasicMotionEncoder", "BasicMultiUpdateBlock"]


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
