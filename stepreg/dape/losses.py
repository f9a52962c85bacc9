"""DAPE's losses: the edge estimator's training loss against the ground truth's
edges, and the edge-aware fine-tuning term on the pseudo-label background."""
from __future__ import annotations

from typing import Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

from stepreg import _checks
from stepreg.distributed import CountReduce, inverse_count
from stepreg.edges import edge_target, prewitt

__all__ = ["edge_estimator_loss", "edge_estimator_bce_loss", "background_mask", "edge_aware_loss", "EdgeEstimatorLoss",
           "EdgeEstimatorBCELoss", "EdgeAwareLoss"]


def _masked_smooth_l1_sum(diff: torch.Tensor, mask: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
    """Sum of SmoothL1 (beta 1) of ``diff`` over ``mask``; masked-out pixels give 0 and zero gradient."""
    diff = torch.where(mask, diff, torch.zeros_like(diff))  # SmoothL1(0) = 0, gradient 0
    return F.smooth_l1_loss(diff, torch.zeros_like(diff), reduction="none", beta=1.0).sum(dim=tuple(dims))


def _estimator_target(edge_pred: torch.Tensor, gt_disp: torch.Tensor, valid: Optional[torch.Tensor],
                      sharpness: Optional[float], threshold: float, max_disp: float):
    """Checked inputs of the edge-estimator losses: ``(target, mask)``, the detached edge map
    of the ground truth (non-finite values zeroed first) and the valid pixels (finite,
    ``|gt| < max_disp``, ``valid >= 0.5``)."""
    _checks.image_map("edge_pred", edge_pred)
    _checks.image_map("gt_disp", gt_disp)
    if edge_pred.shape != gt_disp.shape:
        raise ValueError(f"edge_pred {tuple(edge_pred.shape)} and gt_disp {tuple(gt_disp.shape)} must match")
    max_disp = _checks.positive("max_disp", max_disp, allow_inf=True)
    threshold = _checks.number("threshold", threshold)
    if sharpness is not None:
        sharpness = _checks.positive("sharpness", sharpness)
    gt = gt_disp.float()
    finite = torch.isfinite(gt)
    gt = torch.where(finite, gt, torch.zeros_like(gt))
    mask = finite & (torch.abs(gt) < max_disp)
    if valid is not None:
        mask = mask & _checks.as_bool_mask(_checks.valid_mask(valid, gt), gt)
    return edge_target(gt, threshold=threshold, sharpness=sharpness).detach(), mask


@_checks.float32_inside
def edge_estimator_loss(
    edge_pred: torch.Tensor,
    gt_disp: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    sharpness: Optional[float] = 10.0,
    threshold: float = 5.0,
    max_disp: float = 192.0,
    count_reduce: CountReduce = None,
) -> torch.Tensor:
    r"""Loss that trains the edge estimator against the ground truth's edges.

    .. math::

        L = \frac{1}{|V|} \sum_{p \in V} \mathrm{SmoothL1}\big(e(p) - E(d^{gt})(p)\big), \qquad
        E(d) = \sigma\big(s \, (|G_x d + G_y d| - \tau)\big)

    with the target :math:`E` detached (Prewitt :math:`G_x, G_y`, sharpness :math:`s`, threshold
    :math:`\tau`; the hard :math:`\mathbb{1}[\cdot > \tau]` for ``sharpness=None``) and
    SmoothL1's ``beta = 1``, as upstream.

    Shape:
        - edge_pred, gt_disp: :math:`(B, 1, H, W)`; valid: :math:`(B, 1, H, W)` or :math:`(B, H, W)`.
        - output: a scalar.

    Args:
        edge_pred: estimator output in ``[0, 1]``.
        gt_disp: ground-truth disparity (pixels, full resolution); non-finite values are
            replaced by 0 before the Prewitt filter and the pixel is invalid.
        valid: bool or float; a pixel is valid when ``valid >= 0.5``, gt is finite and
            ``|gt| < max_disp`` (``inf`` allowed).
        count_reduce: applied to the valid-pixel count before dividing
            (:func:`stepreg.distributed.mean_count` under DDP).

    Returns:
        float32 scalar; 0 (with zero gradients) when no pixel is valid, an
        empty batch or image (B, H or W = 0) included.

    Example:
        >>> import torch
        >>> gt = torch.zeros(1, 1, 6, 6)
        >>> gt[..., 3:] = 10.0
        >>> perfect = edge_target(gt, sharpness=10.0)           # what the estimator should say
        >>> float(edge_estimator_loss(perfect, gt))
        0.0
        >>> loss = edge_estimator_loss(torch.full((1, 1, 6, 6), 0.5, requires_grad=True), gt)
        >>> loss.shape, bool(loss > 0), loss.requires_grad
        (torch.Size([]), True, True)
    """
    target, mask = _estimator_target(edge_pred, gt_disp, valid, sharpness, threshold, max_disp)
    total = _masked_smooth_l1_sum(edge_pred.float() - target, mask, dims=(0, 1, 2, 3))
    return total * inverse_count(mask.sum(), count_reduce)


@_checks.float32_inside
def edge_estimator_bce_loss(
    edge_pred: torch.Tensor,
    gt_disp: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    positive_share: float = 0.2,
    sharpness: Optional[float] = 10.0,
    threshold: float = 5.0,
    max_disp: float = 192.0,
    eps: float = 1e-6,
    count_reduce: CountReduce = None,
) -> torch.Tensor:
    r"""A class-weighted alternative to :func:`edge_estimator_loss` (not the authors' loss).

    .. math::

        L = \pi \, \mathrm{mean}_{V_+} \mathrm{BCE}(e, y) + (1 - \pi) \, \mathrm{mean}_{V_-} \mathrm{BCE}(e, y),
        \qquad y = E(d^{gt}), \ V_\pm = V \cap \{y \gtrless 0.5\}

    with :math:`\pi` = ``positive_share``. Shape: as :func:`edge_estimator_loss`. Edges are ~10 % of
    the pixels, so the authors' SmoothL1 pulls ambiguous outputs towards that prior; here every edge
    pixel weighs ``positive_share / n_edge``: 0.5 is fully balanced (best decision threshold ~0.6,
    ``benchmarks/edge_probe.py`` at tag ``studies-v2``), 0.2 puts it near the authors' 0.25.

    Args: as :func:`edge_estimator_loss`, plus ``positive_share`` in (0, 1) and
    ``eps`` (``edge_pred`` is clamped to ``[eps, 1 - eps]`` before the log).

    Returns:
        float32 scalar; a class with no valid pixel contributes 0.

    Example:
        >>> import torch
        >>> gt = torch.zeros(1, 1, 6, 6)
        >>> gt[..., 3:] = 10.0
        >>> good = edge_estimator_bce_loss(edge_target(gt).clamp(0.01, 0.99), gt)
        >>> bad = edge_estimator_bce_loss(torch.full((1, 1, 6, 6), 0.5), gt)
        >>> bool(good < bad)
        True
    """
    share = _checks.number("positive_share", positive_share, low=0.0, high=1.0, low_open=True, high_open=True)
    eps = _checks.positive("eps", eps)
    target, mask = _estimator_target(edge_pred, gt_disp, valid, sharpness, threshold, max_disp)
    p = edge_pred.float().clamp(eps, 1.0 - eps)
    bce = -(target * torch.log(p) + (1.0 - target) * torch.log1p(-p))
    return sum(w * torch.where(m, bce, torch.zeros_like(bce)).sum() * inverse_count(m.sum(), count_reduce)
               for w, m in ((share, mask & (target >= 0.5)), (1.0 - share, mask & (target < 0.5))))


def background_mask(edge_map: torch.Tensor, t: float = 0.25, inclusive: bool = True) -> torch.Tensor:
    """Pseudo-label background of an edge map: ``edge <= t`` (code) or ``edge < t`` (paper).

    Args:
        edge_map: edge probabilities, any shape and float dtype.
        t: threshold (the authors' ``--edge_supervised_thr``, 0.25).
        inclusive: True: ``<= t`` as the authors' code; False: ``< t`` as
            the paper writes it.

    Returns:
        bool tensor of ``edge_map``'s shape; NaN is never background.

    Example:
        >>> import torch
        >>> background_mask(torch.tensor([0.1, 0.25, 0.9]))
        tensor([ True,  True, False])
        >>> background_mask(torch.tensor([0.1, 0.25, 0.9]), inclusive=False)
        tensor([ True, False, False])
    """
    _checks.real("edge_map", edge_map)
    t = _checks.number("t", t)
    edge = edge_map.float()
    return edge <= t if inclusive else edge < t


@_checks.float32_inside
def edge_aware_loss(
    preds: Union[Sequence[torch.Tensor], torch.Tensor],
    pseudo_edge: torch.Tensor,
    *,
    init: Optional[torch.Tensor] = None,
    t: float = 0.25,
    inclusive: bool = True,
    all_predictions: bool = True,
    gamma: float = 0.9,
    sharpness: float = 10.0,
    threshold: float = 5.0,
    count_reduce: CountReduce = None,
) -> torch.Tensor:
    r"""DAPE's edge-aware fine-tuning term.

    .. math::

        L = \sum_{j} \big(\gamma^{15/N}\big)^{N-j} \, \frac{1}{|B|} \sum_{p \in B}
            \mathrm{SmoothL1}\big(\hat E(p) - \sigma(s \, (P(d_j)(p) - \tau))\big),
        \qquad B = \{p : \hat E(p) \le t\}

    over each supervised disparity :math:`d_j` (:math:`P` the Prewitt magnitude, mode "sum", zero
    border; :math:`\hat E` the pseudo edge map).

    Shape:
        - preds: :math:`N` tensors :math:`(B, 1, H, W)` or one :math:`(N, B, 1, H, W)`; init: :math:`(B, 1, H, W)`.
        - pseudo_edge: :math:`(B, 1, H, W)` or :math:`(B, H, W)`.
        - output: a scalar.

    with ``N = len(preds)``, ``init`` (when given) at ``j = 0`` and
    ``preds[k]`` at ``j = k + 1`` (also without ``init``), so the last
    prediction has weight 1 and ``init`` weight ``gamma ** 15``.  The pseudo
    edge is detached. The defaults are the authors' code, ``all_predictions=False,
    inclusive=False`` the paper's formula (weight 1, ``init`` ignored): docs/dape.md.

    Args:
        preds: ``N >= 1`` full-resolution disparities (pixels).
        pseudo_edge: pseudo-label edge map in ``[0, 1]`` (the estimator's output on the target image).
        init: optional initial disparity (IGEV-Stereo's upsampled ``init_disp``).
        t, inclusive: background threshold, see :func:`background_mask`.
        all_predictions: True: every prediction (and ``init``) as above;
            False: the final prediction only.
        count_reduce: applied to the background-pixel count before dividing
            (:func:`stepreg.distributed.mean_count` under DDP).

    Returns:
        float32 scalar; 0 with zero gradients when the background is empty (an
        empty batch or image included). The background is not intersected with the
        ground truth's ``valid``, as in the authors' code.

    Example:
        >>> import torch
        >>> pseudo_edge = torch.zeros(1, 1, 8, 8)                # no edges anywhere: all background
        >>> flat = [torch.full((1, 1, 8, 8), 5.0, requires_grad=True) for _ in range(3)]
        >>> round(float(edge_aware_loss(flat, pseudo_edge).detach()), 6)  # flat: no edges
        0.0
        >>> step = torch.zeros(1, 1, 8, 8)
        >>> step[..., 4:] = 20.0                                  # a predicted edge where none is
        >>> loss = edge_aware_loss([step.requires_grad_()], pseudo_edge)
        >>> bool(loss > 0), loss.requires_grad
        (True, True)
    """
    if isinstance(preds, torch.Tensor):
        if preds.dim() != 5 or preds.shape[0] < 1 or preds.shape[2] != 1:
            raise ValueError(f"preds as a tensor must be [N, B, 1, H, W] with N >= 1, got shape {tuple(preds.shape)}")
        stack = preds.float()
    else:
        preds = list(preds)
        if len(preds) < 1:
            raise ValueError("preds must hold at least one prediction, got an empty sequence")
        for k, p in enumerate(preds):
            _checks.image_map(f"preds[{k}]", p)
            if p.shape != preds[0].shape:
                raise ValueError(f"preds[{k}] has shape {tuple(p.shape)}, preds[0] has {tuple(preds[0].shape)}")
        stack = torch.stack([p.float() for p in preds])
    n = stack.shape[0]
    like = stack[0]
    gamma = _checks.positive("gamma", gamma)
    sharpness = _checks.positive("sharpness", sharpness)
    threshold = _checks.number("threshold", threshold)
    if pseudo_edge is None:
        raise TypeError("pseudo_edge must be a tensor, got NoneType")
    pseudo = _checks.valid_mask(pseudo_edge, like, "pseudo_edge").float().detach()
    if not all_predictions:
        stack = stack[-1:]
    elif init is not None:
        _checks.image_map("init", init)
        if init.shape != like.shape:
            raise ValueError(f"init has shape {tuple(init.shape)}, the predictions {tuple(like.shape)}")
        stack = torch.cat([init.float().unsqueeze(0), stack], dim=0)
    j, b, c, h, w = stack.shape
    weights = [(gamma ** (15.0 / n)) ** (n - k) for k in range(n + 1 - j, n + 1)] if all_predictions else [1.0]
    edges = torch.sigmoid(sharpness * (prewitt(stack.reshape(j * b, c, h, w)) - threshold)).reshape(j, b, c, h, w)
    bg = background_mask(pseudo, t=t, inclusive=inclusive)
    # Zero the pseudo label off the background too, so a NaN there cannot leak.
    pseudo = torch.where(bg, pseudo, torch.zeros_like(pseudo))
    sums = _masked_smooth_l1_sum(pseudo.unsqueeze(0) - edges, bg.unsqueeze(0).expand_as(edges), dims=(1, 2, 3, 4))
    weight = torch.tensor(weights, dtype=torch.float32, device=sums.device)
    return (weight * sums).sum() * inverse_count(bg.sum(), count_reduce)


class EdgeEstimatorLoss(nn.Module):
    r"""Module form of :func:`edge_estimator_loss`: the options at construction,
    ``forward(edge_pred, gt_disp, valid=None)`` → float32 scalar Tensor.

    .. math:: L = \mathrm{mean}_V \, \mathrm{SmoothL1}(e - E(d^{gt}))

    Shape: as :func:`edge_estimator_loss`.
    """

    def __init__(self, *, sharpness: Optional[float] = 10.0, threshold: float = 5.0, max_disp: float = 192.0,
                 count_reduce: CountReduce = None) -> None:
        super().__init__()
        self.options = dict(sharpness=sharpness, threshold=threshold, max_disp=max_disp, count_reduce=count_reduce)

    def forward(self, edge_pred: torch.Tensor, gt_disp: torch.Tensor,
                valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        return edge_estimator_loss(edge_pred, gt_disp, valid, **self.options)


class EdgeEstimatorBCELoss(nn.Module):
    r"""Module form of :func:`edge_estimator_bce_loss`: the options at construction,
    ``forward(edge_pred, gt_disp, valid=None)`` → float32 scalar Tensor.

    .. math:: L = \pi \, \mathrm{mean}_{V_+} \mathrm{BCE} + (1 - \pi) \, \mathrm{mean}_{V_-} \mathrm{BCE}

    Shape: as :func:`edge_estimator_bce_loss`.
    """

    def __init__(self, *, positive_share: float = 0.2, sharpness: Optional[float] = 10.0, threshold: float = 5.0,
                 max_disp: float = 192.0, eps: float = 1e-6, count_reduce: CountReduce = None) -> None:
        super().__init__()
        self.options = dict(positive_share=positive_share, sharpness=sharpness, threshold=threshold,
                            max_disp=max_disp, eps=eps, count_reduce=count_reduce)

    def forward(self, edge_pred: torch.Tensor, gt_disp: torch.Tensor,
                valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        return edge_estimator_bce_loss(edge_pred, gt_disp, valid, **self.options)


class EdgeAwareLoss(nn.Module):
    r"""Module form of :func:`edge_aware_loss`: the options at construction,
    ``forward(preds, pseudo_edge, *, init=None)`` → float32 scalar Tensor.

    .. math::

        L = \sum_j (\gamma^{15/N})^{N-j} \, \mathrm{mean}_B \, \mathrm{SmoothL1}(\hat E - \sigma(s (P(d_j) - \tau)))

    Shape: as :func:`edge_aware_loss`.
    """

    def __init__(self, *, t: float = 0.25, inclusive: bool = True, all_predictions: bool = True, gamma: float = 0.9,
                 sharpness: float = 10.0, threshold: float = 5.0, count_reduce: CountReduce = None) -> None:
        super().__init__()
        self.options = dict(t=t, inclusive=inclusive, all_predictions=all_predictions, gamma=gamma,
                            sharpness=sharpness, threshold=threshold, count_reduce=count_reduce)

    def forward(self, preds: Union[Sequence[torch.Tensor], torch.Tensor], pseudo_edge: torch.Tensor, *,
                init: Optional[torch.Tensor] = None) -> torch.Tensor:
        return edge_aware_loss(preds, pseudo_edge, init=init, **self.options)
