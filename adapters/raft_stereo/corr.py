"""The 1-D correlation lookups of RAFT-Stereo: all-pairs pyramid and its memory-light twin.

Follows upstream's ``core/corr.py`` (``CorrBlock1D``, ``PytorchAlternateCorrBlock1D``);
the CUDA-extension variants are not provided.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["CorrBlock1D", "AltCorrBlock1D"]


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
