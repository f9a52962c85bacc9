"""IGEV-Stereo's per-update lookup of the geometry encoding volume and the all-pairs correlation.

Follows upstream's ``Combined_Geo_Encoding_Volume`` (``core/geometry.py``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["CombinedGeoEncodingVolume"]


def _sample_1d(volume: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Linear interpolation along the last axis of ``[N, C, 1, W]`` at ``x`` ``[N, 1, K, 1]``.

    Positions are in samples (0 .. W-1); outside that range, values fade to
    zero as with ``grid_sample(padding_mode="zeros", align_corners=True)``,
    which does the work.  Returns ``[N, C, 1, K]``.
    """
    width = volume.shape[-1]
    gx = 2 * x / (width - 1) - 1
    grid = torch.cat([gx, torch.zeros_like(gx)], dim=-1)  # y = 0: the single row
    return F.grid_sample(volume, grid, align_corners=True)


class CombinedGeoEncodingVolume:
    """Lookup of the geometry encoding volume and the all-pairs correlation.

    Built once per forward pass; :meth:`__call__` samples ``2r+1`` disparities
    around the current estimate at every pyramid level.

    Args:
        init_fmap1, init_fmap2: left / right matching descriptors
            ``[B, C, H, W]`` at 1/4 (float32).
        geo_volume: ``[B, G, D, H, W]`` geometry encoding volume (float32).
        num_levels: pyramid levels; level ``i`` averages pairs of disparities
            (and of right-image columns) ``i`` times.
        radius: r.
    """

    def __init__(self, init_fmap1: torch.Tensor, init_fmap2: torch.Tensor, geo_volume: torch.Tensor,
                 num_levels: int = 2, radius: int = 4) -> None:
        self.num_levels = num_levels
        self.radius = radius
        b, g, d, h, w = geo_volume.shape
        # One row per left pixel: [B*H*W, G, 1, D] and [B*H*W, 1, 1, W2].
        geo = geo_volume.permute(0, 3, 4, 1, 2).reshape(b * h * w, g, 1, d)
        corr = self.corr(init_fmap1, init_fmap2)
        corr = corr.reshape(b * h * w, 1, 1, corr.shape[-1])
        self.geo_volume_pyramid = [geo]
        self.init_corr_pyramid = [corr]
        for _ in range(num_levels - 1):
            geo = F.avg_pool2d(geo, kernel_size=(1, 2), stride=(1, 2))
            self.geo_volume_pyramid.append(geo)
        for _ in range(num_levels - 1):
            corr = F.avg_pool2d(corr, kernel_size=(1, 2), stride=(1, 2))
            self.init_corr_pyramid.append(corr)

    @staticmethod
    def corr(fmap1: torch.Tensor, fmap2: torch.Tensor) -> torch.Tensor:
        """All-pairs dot products along rows: ``[B, C, H, W1] x [B, C, H, W2] -> [B, H, W1, 1, W2]``.

        Not normalised by ``C`` (upstream IGEV-Stereo; RAFT-Stereo divides by sqrt(C)).
        """
        b, c, h, w1 = fmap1.shape
        corr = torch.einsum("bchx,bchy->bhxy", fmap1, fmap2)
        return corr.reshape(b, h, w1, 1, fmap2.shape[-1]).contiguous()

    def __call__(self, disp: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """Sample both pyramids around ``disp``.

        Args:
            disp: ``[B, 1, H, W]`` current disparity (1/4-resolution pixels).
            coords: ``[B, H, W, 1]`` x coordinate of every pixel (0 .. W-1).

        Returns:
            ``[B, corr_levels * (2r+1) * (G+1), H, W]`` float32; per level, the
            ``G * (2r+1)`` geometry samples (group-major) then the ``2r+1``
            correlation samples at right-image columns ``x - d + k``.
        """
        r = self.radius
        b, _, h, w = disp.shape
        offsets = torch.linspace(-r, r, 2 * r + 1, device=disp.device).view(1, 1, 2 * r + 1, 1)
        disp_rows = disp.reshape(b * h * w, 1, 1, 1)
        x_rows = coords.reshape(b * h * w, 1, 1, 1)
        samples = []
        for i in range(self.num_levels):
            scale = 2 ** i
            geo = _sample_1d(self.geo_volume_pyramid[i], offsets + disp_rows / scale)
            samples.append(geo.view(b, h, w, -1))
            corr_x = x_rows / scale - disp_rows / scale + offsets
            corr = _sample_1d(self.init_corr_pyramid[i], corr_x)
            samples.append(corr.view(b, h, w, -1))
        return torch.cat(samples, dim=-1).permute(0, 3, 1, 2).contiguous().float()
