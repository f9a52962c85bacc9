"""DAPE: domain adaptation based on pre-trained edges (Xiao & Zhao, SR-Stereo & DAPE).

DAPE fine-tunes a stereo model on a target domain whose ground truth is sparse
(KITTI, ETH3D, Middlebury) without blurring object boundaries:

1. **Edge estimator** (:class:`EdgeEstimator`, trained with
   :func:`edge_estimator_loss`).  A small network reads a full-resolution
   disparity map and the left image and predicts a soft edge map.  It is
   trained on the synthetic set, jointly with the stereo model, against the
   edges of the ground truth (:func:`edge_target` = thresholded
   :func:`prewitt`).
2. **Pseudo labels.**  The pre-trained stereo model and the estimator are run
   on the target-domain images; the resulting edge map's *background*
   (:func:`background_mask`: edge value <= t) is the pseudo label.
3. **Fine-tuning** with the sparse ground truth, where the ground truth is
   thinned by :func:`sparsify` (edge pixels dropped, half the rest kept), plus
   the edge-aware term :func:`edge_aware_loss`, which asks the predictions'
   soft edges to vanish on the pseudo-label background.

Every function here works in float32 (half and bfloat16 inputs are cast up),
uses ``torch.where`` for masks (so NaN or inf at masked-out pixels never reaches
the loss or its gradient), returns 0 rather than NaN when a mask is empty, and
traces under ``torch.compile(..., fullgraph=True)`` (except :func:`sparsify`,
which draws random numbers from a generator).

Notation: disparities are in pixels at full resolution, positive
(RAFT-Stereo's flow x-component is the *negative* disparity: negate it).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

from stepreg.blocks import ResidualBlock
from stepreg.distributed import CountReduce, inverse_count

__all__ = [
    "PREWITT_MODES",
    "prewitt",
    "edge_target",
    "EdgeEstimator",
    "edge_estimator_loss",
    "edge_estimator_bce_loss",
    "background_mask",
    "edge_aware_loss",
    "sparsify",
]

PREWITT_MODES = ("sum", "l1", "l2")


# --------------------------------------------------------------------------- checks
def _check_number(name: str, value: object, *, positive: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a real number, got {value!r} of type {type(value).__name__}")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not value > 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


def _check_map(name: str, x: torch.Tensor, channels: int = 1) -> None:
    if not isinstance(x, torch.Tensor) or x.dim() != 4 or x.shape[1] != channels:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a [B, {channels}, H, W] tensor, got {shape}")


def _as_b1hw(name: str, x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``x`` as ``like``'s ``[B, 1, H, W]`` shape; accepts ``[B, 1, H, W]`` or ``[B, H, W]``."""
    if x.dim() == 3 and x.shape == (like.shape[0],) + tuple(like.shape[2:]):
        return x.unsqueeze(1)
    if x.shape == like.shape:
        return x
    raise ValueError(
        f"{name} must be [B, 1, H, W] or [B, H, W] matching {tuple(like.shape)}, got shape {tuple(x.shape)}"
    )


# --------------------------------------------------------------------------- Prewitt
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
        kernels are unnormalised, so a unit step between neighbours gives 3).
    """
    _check_map("disp", disp)
    if mode not in PREWITT_MODES:
        raise ValueError(f"mode must be one of {PREWITT_MODES}, got {mode!r}")
    x = disp.float()
    kernels = torch.tensor(
        [
            [[-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]],
            [[-1.0, -1.0, -1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]],
        ],
        dtype=torch.float32,
        device=x.device,
    ).unsqueeze(1)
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
        h, w = x.shape[-2], x.shape[-1]
        rows = torch.arange(h, device=x.device)
        cols = torch.arange(w, device=x.device)
        border = ((rows == 0) | (rows == h - 1))[:, None] | ((cols == 0) | (cols == w - 1))[None, :]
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
    """
    threshold = _check_number("threshold", threshold)
    if sharpness is not None:
        sharpness = _check_number("sharpness", sharpness, positive=True)
    mag = prewitt(disp, mode=mode, zero_border=zero_border)
    if sharpness is None:
        return (mag > threshold).float()
    return torch.sigmoid(sharpness * (mag - threshold))


# --------------------------------------------------------------------------- estimator
class EdgeEstimator(nn.Module):
    """DAPE's edge estimator (the authors' ``EENet1``, registered as ``edge_estimator``).

    ``layer1 = ResidualBlock(1, 29, "batch")`` on the disparity, then
    ``cat([layer1(disp), image], dim=1)`` (29 + 3 = 32 channels, disparity
    features first), ``layer2 = ResidualBlock(32, 16, "batch")``,
    ``conv3 = Conv2d(16, 1, 1)``, sigmoid.  15,705 parameters, state-dict
    names as upstream.

    Inputs (as in the authors' model, where the estimator reads IGEV-Stereo's
    upsampled ``init_disp`` and the already normalised left image):

    * ``disp``: ``[B, 1, H, W]`` full-resolution positive disparity in
      pixels, *not* normalised;
    * ``image``: ``[B, 3, H, W]`` left image scaled to ``[-1, 1]``
      (``2 * rgb / 255 - 1``), not the raw 0..255 values.

    Returns ``[B, 1, H, W]`` float32 edge probabilities in ``[0, 1]``.
    Differences from upstream: ``forward`` returns only the edge map
    (upstream returns ``(edge, image)``); inputs are cast to float32 and the
    module runs with autocast disabled (upstream calls it outside autocast).
    """

    def __init__(self) -> None:
        super().__init__()
        self.layer1 = ResidualBlock(1, 29, "batch")
        self.layer2 = ResidualBlock(32, 16, "batch")
        self.conv3 = nn.Conv2d(16, 1, kernel_size=1)

    def forward(self, disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        _check_map("disp", disp)
        _check_map("image", image, channels=3)
        if image.shape[0] != disp.shape[0] or image.shape[2:] != disp.shape[2:]:
            raise ValueError(
                f"image {tuple(image.shape)} and disp {tuple(disp.shape)} must share batch and (H, W)"
            )
        disp = disp.float()
        image = image.float()
        with torch.autocast(device_type=disp.device.type, enabled=False):
            feats = self.layer1(disp)
            edge = torch.sigmoid(self.conv3(self.layer2(torch.cat([feats, image], dim=1))))
        return edge


def _masked_smooth_l1_sum(diff: torch.Tensor, mask: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
    """Sum of SmoothL1 (beta 1) of ``diff`` over ``mask``; masked-out pixels give 0 and zero gradient."""
    diff = torch.where(mask, diff, torch.zeros_like(diff))  # SmoothL1(0) = 0, gradient 0
    return F.smooth_l1_loss(diff, torch.zeros_like(diff), reduction="none", beta=1.0).sum(dim=tuple(dims))


def _estimator_target(edge_pred: torch.Tensor, gt_disp: torch.Tensor, valid: Optional[torch.Tensor],
                      sharpness: Optional[float], threshold: float, max_disp: float):
    """Checked inputs of the edge-estimator losses: ``(target, mask)``, the detached edge map
    of the ground truth (non-finite values zeroed first) and the valid pixels (finite,
    ``|gt| < max_disp``, ``valid >= 0.5``)."""
    _check_map("edge_pred", edge_pred)
    _check_map("gt_disp", gt_disp)
    if edge_pred.shape != gt_disp.shape:
        raise ValueError(f"edge_pred {tuple(edge_pred.shape)} and gt_disp {tuple(gt_disp.shape)} must match")
    max_disp = _check_number("max_disp", max_disp, positive=True, allow_inf=True)
    threshold = _check_number("threshold", threshold)
    if sharpness is not None:
        sharpness = _check_number("sharpness", sharpness, positive=True)
    gt = gt_disp.float()
    finite = torch.isfinite(gt)
    gt = torch.where(finite, gt, torch.zeros_like(gt))
    mask = finite & (torch.abs(gt) < max_disp)
    if valid is not None:
        mask = mask & (_as_b1hw("valid", valid, gt).float() >= 0.5)
    return edge_target(gt, threshold=threshold, sharpness=sharpness).detach(), mask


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
    """Loss that trains the edge estimator against the ground truth's edges.

    ``mean_{valid pixels} SmoothL1(edge_pred - edge_target(gt))`` with the
    target detached and SmoothL1's ``beta = 1`` (``F.smooth_l1_loss``'s
    default, as upstream).

    Args:
        edge_pred: ``[B, 1, H, W]`` estimator output in ``[0, 1]``.
        gt_disp: ``[B, 1, H, W]`` ground-truth disparity (pixels, full
            resolution).  Non-finite values are replaced by 0 before the
            Prewitt filter and the pixel is invalid.
        valid: ``[B, 1, H, W]`` or ``[B, H, W]``, bool or float; a pixel is
            valid when ``valid >= 0.5`` and ``|gt| < max_disp`` (and gt is
            finite).  ``None``: every pixel with finite ``|gt| < max_disp``.
        sharpness: target sharpness, see :func:`edge_target` (code: 10,
            soft; ``None``: the paper's hard target).
        threshold: Prewitt threshold of the target (5).
        max_disp: disparities at or above it are invalid (192; ``inf`` allowed).
        count_reduce: applied to the valid-pixel count before dividing
            (:func:`stepreg.distributed.mean_count` under DDP).

    Returns:
        float32 scalar; 0 (with zero gradients) when no pixel is valid.

    How it is fed upstream: in the authors' pipeline the estimator reads
    IGEV-Stereo's full-resolution ``init_disp`` (the cost-volume regression,
    context-upsampled) and the normalised left image, and the output is *not*
    detached from ``init_disp``, so this loss also trains the stereo model's
    initial-disparity path.  It is trained jointly with the stereo model on
    the synthetic set (SceneFlow) with every BatchNorm frozen (``freeze_bn``:
    BatchNorms in eval mode, running statistics fixed), and added to the
    disparity loss with weight 1.

    Feeding it from RAFT-Stereo (recommendation): RAFT-Stereo has no
    cost-volume initial disparity (its iterations start from zero), so feed
    the *final* full-resolution prediction ``-flow_predictions[-1][:, :1]``
    (negated: RAFT-Stereo's flow x is minus the disparity), **detached**, and
    make the pseudo labels later from the same output of the pre-trained
    model (``test_mode`` prediction), so that the estimator is trained on
    the kind of disparity it will label.  Detach it because, unlike IGEV's
    auxiliary ``init_disp`` path, RAFT-Stereo's final prediction *is* the
    output: an edge-classification loss flowing into it would pull the
    disparity towards whatever makes edges easy to classify, competing with
    the disparity loss.  Detaching also lets you train the estimator alone
    against a frozen pre-trained RAFT-Stereo.

    Differences from the authors' code: upstream indexes with boolean masks
    and averages (same value); a non-finite gt there would propagate into its
    neighbours' Prewitt response (it asserts no inf at valid pixels), here it
    is zeroed first.  Neighbours of an invalid pixel still see the step to
    its (zeroed or sentinel) value, as upstream.
    """
    target, mask = _estimator_target(edge_pred, gt_disp, valid, sharpness, threshold, max_disp)
    total = _masked_smooth_l1_sum(edge_pred.float() - target, mask, dims=(0, 1, 2, 3))
    return total * inverse_count(mask.sum(), count_reduce)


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
    """A class-weighted alternative to :func:`edge_estimator_loss` (not the authors' loss).

    Binary cross-entropy of ``edge_pred`` against the ground truth's soft edges
    ``y = edge_target(gt)``, averaged separately over edge pixels (``y >= 0.5``)
    and the rest, mixed as ``positive_share * mean_edge + (1 - positive_share)
    * mean_rest``.  Edges are ~10 % of the pixels, so the authors' SmoothL1 on
    [0, 1] targets (a mean squared error) pulls ambiguous outputs towards
    that prior and they rarely reach the pseudo-label threshold 0.25; here
    every edge pixel weighs ``positive_share / n_edge``.  ``positive_share``
    sets the calibration: 0.5 is fully balanced (its best decision threshold is
    then ~0.6, measured in ``benchmarks/edge_probe.py``); the default 0.2 puts
    it near the authors' 0.25.

    Args: as :func:`edge_estimator_loss`, plus ``positive_share`` in (0, 1) and
    ``eps`` (``edge_pred`` is clamped to ``[eps, 1 - eps]`` before the log).

    Returns:
        float32 scalar; a class with no valid pixel contributes 0.
    """
    share = _check_number("positive_share", positive_share)
    if not 0.0 < share < 1.0:
        raise ValueError(f"positive_share must be in (0, 1), got {positive_share!r}")
    eps = _check_number("eps", eps, positive=True)
    target, mask = _estimator_target(edge_pred, gt_disp, valid, sharpness, threshold, max_disp)
    p = edge_pred.float().clamp(eps, 1.0 - eps)
    bce = -(target * torch.log(p) + (1.0 - target) * torch.log1p(-p))
    pos = mask & (target >= 0.5)
    neg = mask & (target < 0.5)
    zero = torch.zeros_like(bce)
    pos_sum = torch.where(pos, bce, zero).sum()
    neg_sum = torch.where(neg, bce, zero).sum()
    return (share * pos_sum * inverse_count(pos.sum(), count_reduce)
            + (1.0 - share) * neg_sum * inverse_count(neg.sum(), count_reduce))


# --------------------------------------------------------------------------- fine-tuning
def background_mask(edge_map: torch.Tensor, t: float = 0.25, inclusive: bool = True) -> torch.Tensor:
    """Pseudo-label background of an edge map: ``edge <= t`` (code) or ``edge < t`` (paper).

    Args:
        edge_map: edge probabilities, any shape and float dtype.
        t: threshold (the authors' ``--edge_supervised_thr``, 0.25).
        inclusive: True: ``<= t`` as the authors' code; False: ``< t`` as
            the paper writes it.

    Returns:
        bool tensor of ``edge_map``'s shape; NaN is never background.
    """
    t = _check_number("t", t)
    edge = edge_map.float()
    return edge <= t if inclusive else edge < t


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
    """DAPE's edge-aware fine-tuning term.

    For each supervised disparity ``d_j``::

        e_j    = sigmoid(sharpness * (prewitt(d_j) - threshold))    # mode "sum", zero border
        term_j = mean_{p in B} SmoothL1(pseudo_edge - e_j)          # B = background_mask(pseudo_edge, t)
        loss   = sum_j (gamma ** (15 / N)) ** (N - j) * term_j

    with ``N = len(preds)``, ``init`` (when given) at ``j = 0`` and
    ``preds[k]`` at ``j = k + 1`` (also without ``init``), so the last
    prediction has weight 1 and ``init`` weight ``gamma ** 15``.  The pseudo
    edge is detached; gradients flow into every ``d_j`` through ``e_j``.
    This is what the authors' code computes (default arguments).

    The paper's formula is the single term of the final prediction with the
    background ``p < t``: ``all_predictions=False, inclusive=False``
    (weight 1, ``init`` ignored).  The two differ in scale, not only in
    shape: the code's weights sum to about ``N / 2 + 0.7`` (11.7 for the
    authors' 22 training iterations with ``init``), so at equal learning rate
    the code's edge term is roughly ten times the paper's.

    Args:
        preds: ``N >= 1`` full-resolution disparities, a list of
            ``[B, 1, H, W]`` or one ``[N, B, 1, H, W]`` tensor (pixels).
        pseudo_edge: ``[B, 1, H, W]`` or ``[B, H, W]`` pseudo-label edge map
            in ``[0, 1]`` (the estimator's output on the target image).
        init: optional ``[B, 1, H, W]`` initial disparity (IGEV-Stereo's
            upsampled ``init_disp``).
        t, inclusive: background threshold, see :func:`background_mask`.
        all_predictions: True: every prediction (and ``init``) as above;
            False: the final prediction only.
        gamma: sequence-loss decay (0.9), > 0.
        sharpness: > 0; the soft edge is what makes the term differentiable
            (a hard threshold would have zero gradient).
        threshold: Prewitt threshold of the soft edge (5).
        count_reduce: applied to the background-pixel count before dividing
            (:func:`stepreg.distributed.mean_count` under DDP).

    Returns:
        float32 scalar; 0 with zero gradients when the background is empty.

    Differences from the authors' code: upstream indexes with boolean masks
    and averages per term (same value); the background is not intersected
    with the ground truth's ``valid`` there or here (pixels without ground
    truth are supervised by the pseudo label, which is the point).  In the
    authors' fine-tuning run the stepwise (delta) loss is switched off while
    this term is on, and the disparity-loss weights use ``gamma ** (15 / (N -
    1))`` while this term uses ``gamma ** (15 / N)`` -- kept as is.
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
            _check_map(f"preds[{k}]", p)
            if p.shape != preds[0].shape:
                raise ValueError(f"preds[{k}] has shape {tuple(p.shape)}, preds[0] has {tuple(preds[0].shape)}")
        stack = torch.stack([p.float() for p in preds])
    n = stack.shape[0]
    like = stack[0]
    gamma = _check_number("gamma", gamma, positive=True)
    sharpness = _check_number("sharpness", sharpness, positive=True)
    threshold = _check_number("threshold", threshold)
    pseudo = _as_b1hw("pseudo_edge", pseudo_edge, like).float().detach()
    decay = gamma ** (15.0 / n)
    if all_predictions:
        first = 1
        if init is not None:
            _check_map("init", init)
            if init.shape != like.shape:
                raise ValueError(f"init has shape {tuple(init.shape)}, the predictions {tuple(like.shape)}")
            stack = torch.cat([init.float().unsqueeze(0), stack], dim=0)
            first = 0
        weights = [decay ** (n - j) for j in range(first, n + 1)]
    else:
        stack = stack[-1:]
        weights = [1.0]
    j, b, c, h, w = stack.shape
    edges = torch.sigmoid(sharpness * (prewitt(stack.reshape(j * b, c, h, w)) - threshold)).reshape(j, b, c, h, w)
    bg = background_mask(pseudo, t=t, inclusive=inclusive)
    # Zero the pseudo label off the background too, so a NaN there cannot leak.
    pseudo = torch.where(bg, pseudo, torch.zeros_like(pseudo))
    sums = _masked_smooth_l1_sum(pseudo.unsqueeze(0) - edges, bg.unsqueeze(0).expand_as(edges), dims=(1, 2, 3, 4))
    weight = torch.tensor(weights, dtype=torch.float32, device=sums.device)
    return (weight * sums).sum() * inverse_count(bg.sum(), count_reduce)


def _one_singleton_apart(longer: torch.Size, shorter: torch.Size) -> bool:
    """Whether dropping one size-1 dimension of ``longer`` gives ``shorter``."""
    if len(longer) != len(shorter) + 1:
        return False
    return any(
        longer[i] == 1 and tuple(longer[:i]) + tuple(longer[i + 1 :]) == tuple(shorter) for i in range(len(longer))
    )


def sparsify(
    valid: torch.Tensor,
    edge_map: torch.Tensor,
    *,
    t: float = 0.25,
    keep: float = 0.5,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Thin the target-domain ground truth for DAPE fine-tuning.

    A pixel stays valid when it is valid (``>= 0.5`` if float), its edge
    value is ``< t`` (edge pixels, ``edge >= t``, are dropped: there the
    sparse ground truth is least reliable) and a uniform draw
    ``torch.rand(valid.shape, generator=generator) < keep`` accepts it.

    Args:
        valid: validity mask, bool or float, any shape (``[H, W]``,
            ``[B, H, W]``, ``[B, 1, H, W]``).
        edge_map: edge map of ``valid``'s shape, or of that shape with one
            size-1 dimension added or removed (``[1, H, W]`` vs ``[H, W]``,
            ``[B, 1, H, W]`` vs ``[B, H, W]``).
        t: edge threshold (0.25).
        keep: probability of keeping each remaining pixel, in ``[0, 1]``
            (0.5 upstream).
        generator: draws the random numbers (must live on ``valid``'s
            device); the result is deterministic for a given generator state.

    Returns:
        bool mask of ``valid``'s shape.

    The authors draw the mask afresh every time a sample is loaded (in the
    dataset's ``__getitem__``, after augmentation), with ``rand <= 0.5``
    (``<`` here, so ``keep = 0`` keeps nothing; the difference has
    probability 0).  When comparing fine-tuning with and without the
    edge-aware term, apply the same sparsification to both arms: only the
    loss should change, not which ground-truth pixels are seen.
    """
    t = _check_number("t", t)
    keep = _check_number("keep", keep)
    if not 0.0 <= keep <= 1.0:
        raise ValueError(f"keep must be in [0, 1], got {keep!r}")
    if edge_map.shape != valid.shape:
        if not (_one_singleton_apart(edge_map.shape, valid.shape) or _one_singleton_apart(valid.shape, edge_map.shape)):
            raise ValueError(f"edge_map must have valid's shape {tuple(valid.shape)}, got {tuple(edge_map.shape)}")
        edge_map = edge_map.reshape(valid.shape)
    base = valid if valid.dtype == torch.bool else valid.float() >= 0.5
    draw = torch.rand(valid.shape, generator=generator, device=valid.device)
    return base & (edge_map.float() < t) & (draw < keep)


def __getattr__(name: str):
    # Step 2 of DAPE lives in stepreg.dape.pseudo_labels (it needs the models);
    # imported on first use so that the math above stays light.
    if name in ("generate_pseudo_labels", "PseudoLabelSummary", "predict_edge", "load_estimator"):
        from . import pseudo_labels

        return getattr(pseudo_labels, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
