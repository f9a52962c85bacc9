"""Disparity metrics: :func:`disparity_metrics` for a batch, :class:`MetricAccumulator` over a
dataset (which benchmark reports which: docs/programs.md, "Metrics") and :func:`training_metrics`,
what upstream's ``sequence_loss`` logs. Edges are classified only where the whole 3x3
neighbourhood is valid; everything sums in float32 on the input's device, with no host sync.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Union

import torch
import torch.nn.functional as F

from .edges import edge_target
from . import _checks
from .losses.output import StepwiseOutput

__all__ = ["disparity_metrics", "MetricAccumulator", "training_metrics", "best_constant_epe", "counted_pixels"]


def _mask(name: str, m: Optional[torch.Tensor], like: torch.Tensor) -> Optional[torch.Tensor]:
    m = _checks.valid_mask(m, like, name)
    return None if m is None else _checks.as_bool_mask(m, like)


COUNTS = ("npix", "nonfinite")  # pixel counts, reported as they are (not as rates)


def counted_pixels(gt: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The pixels every metric of this module counts: ``valid`` (if given; a bool mask or
    a float one, counted where ``>= 0.5``), finite and positive ground truth.

    Args:
        gt: ground-truth disparity [B,1,H,W] or [B,H,W] (px, positive).
        valid: [B,1,H,W] or [B,H,W], or None.

    Returns:
        a bool mask [B,1,H,W]: ``pred[counted_pixels(gt, valid)]`` are the predictions
        the EPE and the bad-pixel rates are computed over.

    Example:
        >>> import torch
        >>> gt = torch.tensor([[[[0.0, 2.0], [float("nan"), 5.0]]]])
        >>> counted_pixels(gt, torch.tensor([[[[1.0, 1.0], [1.0, 0.0]]]]))  # 0, NaN, invalid: not counted
        tensor([[[[False,  True],
                  [False, False]]]])
    """
    gt = _checks.target_map("gt", gt)
    v = torch.isfinite(gt) & (gt > 0)
    vm = _mask("valid", valid, gt)
    return v if vm is None else v & vm


def best_constant_epe(gt: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The EPE of the best constant guess: ``mean |gt - median(gt)|`` over the counted
    pixels (valid, finite, > 0) of the whole batch pooled — the error of a "model"
    that answers one number everywhere. ``EPE / best_constant_epe`` below 1 means a
    model knows more than the disparity distribution; 0-dim float32 (NaN without pixels).

    Example:
        >>> import torch
        >>> gt = torch.tensor([1.0, 2.0, 3.0, 10.0]).reshape(1, 1, 2, 2)
        >>> float(best_constant_epe(gt))            # median 2: (1 + 0 + 1 + 8) / 4
        2.5
    """
    gt = _checks.target_map("gt", gt).float()
    values = gt[counted_pixels(gt, valid)]
    return (values - values.median()).abs().mean() if values.numel() else torch.tensor(float("nan"))


def _per_image_sums(pred, gt, valid=None, nocc=None, thresholds=(0.5, 1, 2, 3), edge_threshold=5.0, edge_mask=None):
    """Per-image sums ``{region: {"npix", "epe", "bad<τ>", "d1", "nonfinite"}}``, each ``[B]`` float32."""
    pred = _checks.target_map("pred", pred).float()
    gt = _checks.target_map("gt", gt).float()
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    v = counted_pixels(gt, valid)
    nm = _mask("nocc", nocc, gt)
    em = _mask("edge_mask", edge_mask, gt)
    gt0 = torch.where(v, gt, torch.zeros_like(gt))
    pred_ok = torch.isfinite(pred)
    err = torch.where(v, torch.where(pred_ok, (pred - gt0).abs(), torch.full_like(gt, math.inf)),
                      torch.zeros_like(gt))
    flags = {f"bad{float(t):g}": err > float(t) for t in thresholds}
    flags.update(d1=(err > 3.0) & (err > 0.05 * gt0), nonfinite=v & ~pred_ok)
    regions = {"": v}
    if nm is not None:
        regions["nocc/"] = v & nm
    if edge_threshold is not None or em is not None:
        if em is None:
            em = edge_target(gt0, threshold=edge_threshold) > 0.5
        # classify only pixels whose 3x3 neighbourhood is valid (zero padding -> border excluded; avg_pool2d
        # refuses an empty batch or image)
        core = (v & (F.avg_pool2d(v.float(), 3, stride=1, padding=1, count_include_pad=True) > 1.0 - 1e-4)
                if v.numel() else v)
        regions["edge/"] = core & em
        regions["flat/"] = core & ~em
    out = {}
    for prefix, m in regions.items():
        epe = torch.where(m, err, torch.zeros_like(err)).sum(dim=(1, 2, 3))
        out[prefix] = {"npix": m.float().sum(dim=(1, 2, 3)), "epe": epe,
                       **{k: (b & m).float().sum(dim=(1, 2, 3)) for k, b in flags.items()}}
    return out


def _finalise(sums: Dict[str, torch.Tensor], count: torch.Tensor) -> Dict[str, torch.Tensor]:
    denom = count.clamp(min=1.0)
    return {k: torch.where(count > 0, (1.0 if k == "epe" else 100.0) * s / denom, torch.zeros_like(s))
            for k, s in sums.items() if k not in COUNTS}


def disparity_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: Optional[torch.Tensor] = None,
    *,
    nocc: Optional[torch.Tensor] = None,
    thresholds: Sequence[float] = (0.5, 1, 2, 3),
    edge_threshold: Optional[float] = 5.0,
    edge_mask: Optional[torch.Tensor] = None,
    per_image: bool = False,
) -> Dict[str, torch.Tensor]:
    """EPE, bad-τ and D1 over all valid pixels and the nocc/edge/flat regions.

    Args:
        pred: ``[B,1,H,W]`` or ``[B,H,W]`` predicted disparity (px, full
            resolution, positive).
        gt: ground-truth disparity, same shape.
        valid: optional mask (bool, or float ``>= 0.5``).  A pixel counts when
            it is valid *and* ``gt`` is finite and ``> 0``.
        nocc: optional non-occlusion mask; adds the ``"nocc/"`` keys.
        thresholds: bad-pixel thresholds in px; keys ``f"bad{τ:g}"``.
        edge_threshold: Prewitt threshold of the ``"edge/"`` / ``"flat/"``
            split (``None`` and no ``edge_mask``: no split).
        edge_mask: optional explicit edge mask overriding the one computed
            from ``gt`` (e.g. a thresholded DAPE pseudo-label).
        per_image: return ``[B]`` tensors (one value per image) instead of
            pixel-weighted batch scalars.

    Returns:
        dict of float32 tensors.  Keys: ``epe``, ``bad<τ>``..., ``d1``, ``npix``,
        ``nonfinite``, and the same with prefixes ``nocc/``, ``edge/``,
        ``flat/``.  Percentages are in percent; empty regions give 0; a
        non-finite prediction at a counted pixel is bad for every τ and D1
        and makes ``epe`` inf (``nonfinite`` counts them).

    Example:
        >>> import torch
        >>> gt = torch.full((1, 1, 4, 4), 10.0)
        >>> pred = gt + torch.tensor([0.0, 0.5, 2.0, 4.0]).repeat(4).reshape(1, 1, 4, 4)
        >>> m = disparity_metrics(pred, gt, edge_threshold=None)
        >>> float(m["epe"]), float(m["bad1"]), float(m["bad3"]), int(m["npix"])
        (1.625, 50.0, 25.0, 16)
    """
    sums = _per_image_sums(pred, gt, valid, nocc, thresholds, edge_threshold, edge_mask)
    out = {}
    for prefix, s in sums.items():
        if not per_image:
            s = {k: x.sum() for k, x in s.items()}
        out.update({prefix + k: x for k, x in _finalise(s, s["npix"]).items()})
        out.update({prefix + k: s[k] for k in COUNTS})
    return out


class MetricAccumulator:
    """Aggregate :func:`disparity_metrics` over a dataset.

    ``update(pred, gt, valid=None, *, nocc=None, edge_mask=None)`` per batch (running sums stay on the
    input's device until :meth:`compute`), whose flat dict of Python floats holds ``"px/<key>"``
    (pixel-weighted over the dataset), ``"img/<key>"`` (mean over the images with a pixel in the region;
    which benchmark reports which: docs/programs.md) and the totals ``"<region>npix"``,
    ``"<region>nonfinite"`` and ``"<region>num_images"``.

    With ``constant_guess=True`` it also keeps the counted ground-truth values
    (boolean indexing: one sync per update) and reports ``"const/epe"``, the EPE
    of the best constant guess over the whole dataset (:func:`best_constant_epe`:
    one median for all of it), and ``"ratio"`` = ``px/epe`` / ``const/epe``.

    Example:
        >>> import torch
        >>> acc = MetricAccumulator(edge_threshold=None)
        >>> gt = torch.full((2, 1, 4, 4), 10.0)
        >>> acc.update(gt + 1.0, gt)                # two images, error 1 px everywhere
        >>> acc.update(gt[:1] + 3.0, gt[:1])        # one image, error 3 px
        >>> out = acc.compute()
        >>> out["px/epe"], out["img/epe"]           # pixel-weighted and per-image means agree here
        (1.6666666..., 1.6666666...)
    """

    def __init__(self, thresholds: Sequence[float] = (0.5, 1, 2, 3), edge_threshold: Optional[float] = 5.0,
                 *, constant_guess: bool = False):
        self.thresholds = tuple(thresholds)
        self.edge_threshold = edge_threshold
        self.constant_guess = bool(constant_guess)
        self.reset()

    def reset(self) -> None:
        self._px: Dict[str, Dict[str, torch.Tensor]] = {}
        self._img: Dict[str, Dict[str, torch.Tensor]] = {}
        self._nimg: Dict[str, torch.Tensor] = {}
        self._gt_values: list = []

    @torch.no_grad()
    def update(self, pred, gt, valid=None, *, nocc=None, edge_mask=None) -> None:
        sums = _per_image_sums(pred, gt, valid, nocc, self.thresholds, self.edge_threshold, edge_mask)
        if self.constant_guess:
            g = _checks.target_map("gt", gt).float()
            self._gt_values.append(g[counted_pixels(g, valid)])
        for prefix, s in sums.items():
            has = (s["npix"] > 0).float()
            px = self._px.setdefault(prefix, {})
            img = self._img.setdefault(prefix, {})
            for k, x in s.items():
                px[k] = px.get(k, 0) + x.sum()
            for k, x in _finalise(s, s["npix"]).items():
                img[k] = img.get(k, 0) + (x * has).sum()
            self._nimg[prefix] = self._nimg.get(prefix, 0) + has.sum()

    def compute(self) -> Dict[str, float]:
        out: Dict[str, float] = {}
        for prefix, px in self._px.items():
            for k, v in _finalise(px, px["npix"]).items():
                out[f"px/{prefix}{k}"] = float(v)
            n = self._nimg[prefix]
            for k, v in self._img[prefix].items():
                out[f"img/{prefix}{k}"] = float(v / n) if float(n) > 0 else 0.0
            for k in COUNTS:
                out[f"{prefix}{k}"] = float(px[k])
            out[f"{prefix}num_images"] = float(n)
        if self.constant_guess and self._gt_values:
            const = float(best_constant_epe(torch.cat(self._gt_values).reshape(1, 1, 1, -1)))
            out["const/epe"] = const
            out["ratio"] = out.get("px/epe", float("nan")) / const if const > 0 else float("nan")
        return out


def training_metrics(preds: Union[torch.Tensor, Sequence[torch.Tensor], "StepwiseOutput"], gt: torch.Tensor,
                     valid: Optional[torch.Tensor] = None, *, max_disp: float = 700.0) -> Dict[str, torch.Tensor]:
    """What upstream RAFT-Stereo's and IGEV-Stereo's ``sequence_loss`` log, so their
    training loggers keep working: ``{"epe", "1px", "3px", "5px"}`` of the final
    prediction over the valid pixels (``valid >= 0.5`` and ``|gt| < max_disp``):
    the mean end-point error and the *fractions* (0..1) of pixels within 1, 3 and
    5 px, as detached 0-dim float32 tensors on the predictions' device.

    Args:
        preds: the final prediction [B,1,H,W], the sequence of predictions, or the
            :class:`~stepreg.StepwiseOutput` of :func:`stepreg.adapters.wrap`
            (its last prediction); positive disparity, like ``gt``.
        gt: ground truth [B,1,H,W]; valid: [B,1,H,W] or [B,H,W] or None.
        max_disp: RAFT-Stereo's ``max_flow`` 700, IGEV-Stereo's ``max_disp`` 192.

    No host synchronisation (an upstream ``Logger`` syncs only when it prints). An empty
    selection gives NaN EPE and NaN fractions, as upstream's mean of nothing.

    Example:
        >>> import torch
        >>> gt = torch.full((1, 1, 2, 2), 10.0)
        >>> preds = [gt + 8.0, gt + torch.tensor([0.5, 0.5, 2.0, 6.0]).reshape(1, 1, 2, 2)]
        >>> {k: round(float(v), 3) for k, v in training_metrics(preds, gt).items()}   # the last prediction
        {'epe': 2.25, '1px': 0.5, '3px': 0.75, '5px': 0.75}
    """
    if isinstance(preds, StepwiseOutput):
        preds = preds.preds
    if isinstance(preds, torch.Tensor) and preds.dim() == 4:
        pred = preds
    else:
        seq = list(preds.unbind(0) if isinstance(preds, torch.Tensor) else preds)
        if not seq:
            raise ValueError("preds must hold at least one prediction, got none")
        pred = seq[-1]
    pred = _checks.target_map("pred", pred).float()
    gt = _checks.target_map("gt", gt).float()
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    mask = torch.isfinite(gt) & (gt.abs() < max_disp)
    vm = _mask("valid", valid, gt)
    mask = mask if vm is None else mask & vm
    epe = torch.where(mask, (pred - torch.where(mask, gt, torch.zeros_like(gt))).abs(), torch.zeros_like(gt))
    n = mask.sum().float()
    within = [((epe < t) & mask).sum().float() for t in (1.0, 3.0, 5.0)]
    values = (torch.stack([epe.sum(), *within]) / n).detach()
    return dict(zip(("epe", "1px", "3px", "5px"), values.unbind()))
