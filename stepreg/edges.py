"""Edges of a disparity map (positive, in pixels at full resolution): the Prewitt operator and
the edge maps DAPE and the metrics' edge/flat split are built on."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from . import _checks

__all__ = ["PREWITT_MODES", "prewitt", "edge_target"]

#: How :func:`prewitt` combines its two gradients: ``|Gx + Gy|`` ("sum", the authors' code), ``|Gx| + |Gy|`` ("l1") or ``sqrt(Gx^2 + Gy^2)`` ("l2").
PREWITT_MODES = ("sum", "l1", "l2")


@_checks.float32_inside
def prewitt(disp: torch.Tensor, mode: str = "sum", zero_border: bool = True) -> torch.Tensor:
    """Prewitt edge magnitude of a disparity map.

    ``Gx`` and ``Gy`` are ``F.conv2d`` (cross-correlation) with zero padding 1
    and the kernels::

        Kx = [[-1, 0, 1],        Ky = [[-1, -1, -1],
              [-1, 0, 1],              [ 0,  0,  0],
              [-1, 0, 1]]              [ 1,  1,  1]]

    so ``Gx`` grows with disparity to the right and ``Gy`` downwards.

    Args:
        disp: ``[B, 1, H, W]`` disparity (pixels), any float dtype.
        mode: ``"sum"``: ``|Gx + Gy|``, what the authors' code computes (a
            diagonal step along the anti-diagonal direction cancels);
            ``"l1"``: ``|Gx| + |Gy|``; ``"l2"``: ``sqrt(Gx^2 + Gy^2)``, whose
            gradient at ``Gx = Gy = 0`` is defined as 0 (finite).
        zero_border: zero the first and last row and column, as the authors'
            code does (there the zero padding would otherwise fake a step of
            the full disparity value).

    Returns:
        ``[B, 1, H, W]`` float32, >= 0, in pixels per pixel (x 3: the Prewitt
        kernels are unnormalised, so a unit step between neighbours gives 3);
        empty (and still differentiable) for an empty image (H or W = 0).

    Example:
        >>> import torch
        >>> disp = torch.zeros(1, 1, 5, 6)
        >>> disp[..., 3:] = 1.0                     # a unit step between columns 2 and 3
        >>> mag = prewitt(disp)
        >>> mag.shape, mag.dtype
        (torch.Size([1, 1, 5, 6]), torch.float32)
        >>> mag[0, 0, 2]                            # 3 on both sides of the step, 0 on the border
        tensor([0., 0., 3., 3., 0., 0.])
    """
    _checks.image_map("disp", disp)
    _checks.one_of("mode", mode, PREWITT_MODES)
    x = disp.float()
    if x.shape[-2] == 0 or x.shape[-1] == 0:  # an empty image (conv2d refuses it): no edges
        return x * 0.0
    kx = torch.tensor([-1.0, 0.0, 1.0], device=x.device).expand(3, 3)
    kernels = torch.stack([kx, kx.t()]).unsqueeze(1)
    g = F.conv2d(x, kernels, padding=1)
    gx, gy = g[:, 0:1], g[:, 1:2]
    if mode == "sum":
        mag = torch.abs(gx + gy)
    elif mode == "l1":
        mag = torch.abs(gx) + torch.abs(gy)
    else:
        sq = gx * gx + gy * gy
        flat = sq == 0
        # sqrt has an infinite derivative at 0: take it of 1 there and discard.
        mag = torch.where(flat, torch.zeros_like(sq), torch.sqrt(torch.where(flat, torch.ones_like(sq), sq)))
    if zero_border:
        border = torch.ones(x.shape[-2:], dtype=torch.bool, device=x.device)
        border[1:-1, 1:-1] = False
        mag = torch.where(border, torch.zeros_like(mag), mag)
    return mag


def edge_target(
    disp: torch.Tensor,
    threshold: float = 5.0,
    sharpness: Optional[float] = None,
    mode: str = "sum",
    *,
    zero_border: bool = True,
) -> torch.Tensor:
    """Edge map of a disparity map: thresholded :func:`prewitt`.

    Args:
        disp: ``[B, 1, H, W]`` disparity in pixels.
        threshold: Prewitt magnitude above which a pixel is an edge (5).
        sharpness: ``None``: hard ``1[prewitt > threshold]`` (the paper),
            float32 0/1 with zero gradient; a number ``k > 0``: soft
            ``sigmoid(k * (prewitt - threshold))`` (the authors' code uses
            ``k = 10``), differentiable in ``disp``.
        mode: Prewitt magnitude, see :func:`prewitt` (code: ``"sum"``).
        zero_border: see :func:`prewitt` (code: True).

    Returns:
        ``[B, 1, H, W]`` float32 in ``[0, 1]``.

    Example:
        >>> import torch
        >>> disp = torch.zeros(1, 1, 5, 6)
        >>> disp[..., 3:] = 10.0                    # a 10 px step: Prewitt 30 > 5
        >>> edge_target(disp)[0, 0, 2]
        tensor([0., 0., 1., 1., 0., 0.])
        >>> soft = edge_target(disp, sharpness=10.0)  # the authors' soft edges, differentiable
        >>> round(float(soft[0, 0, 2, 2]), 3), round(float(soft[0, 0, 2, 0]), 3)
        (1.0, 0.0)
    """
    threshold = _checks.number("threshold", threshold)
    if sharpness is not None:
        sharpness = _checks.positive("sharpness", sharpness)
    mag = prewitt(disp, mode=mode, zero_border=zero_border)
    if sharpness is None:
        return (mag > threshold).float()
    return torch.sigmoid(sharpness * (mag - threshold))
