"""Metrics of a model on a dataset, with optional PNGs of the first samples."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import torch
from torch import nn

from stepreg.adapters import ModelSpec, facts_of
from stepreg.dape import scale_image
from stepreg.metrics import MetricAccumulator

from .data import READ_ERRORS, UnreadableSample, describe_read_error
from .predict import predict, predict_edge
from .recipe import eval_mode
from .visuals import save_visuals

__all__ = ["EvalResult", "evaluate"]


@dataclass
class EvalResult:
    """``metrics``: :meth:`MetricAccumulator.compute` (``px/...`` pixel-weighted,
    ``img/...`` per-image means); ``num_samples``; ``seconds`` (model time per
    sample, mean); ``images``: the PNGs written."""

    metrics: Dict[str, float]
    num_samples: int
    seconds: float
    images: List[Path] = field(default_factory=list)


def _as_batch(x: torch.Tensor, device) -> torch.Tensor:
    return x.unsqueeze(0).to(device) if x.dim() == 3 else x.to(device)


def evaluate(
    model: nn.Module,
    dataset: Sequence[Mapping[str, Any]],
    *,
    iters: int = 32,
    device: Union[str, torch.device] = "cpu",
    amp: str = "off",
    max_samples: Optional[int] = None,
    vis_dir: Optional[Union[str, Path]] = None,
    num_vis: int = 0,
    estimator: Optional[nn.Module] = None,
    progress: Optional[Any] = None,
    kind: Union[str, ModelSpec, None] = None,
    width: Optional[int] = None,
) -> EvalResult:
    """Metrics of ``model`` on ``dataset`` (one sample at a time, any size).

    Args:
        model: the bare model; in eval mode during the run (modes restored afterwards).
        iters, amp, kind, width: see :func:`predict` (the metrics are at the dataset's own
            resolution).
        vis_dir, num_vis: :func:`~stepreg.engine.visuals.save_visuals` of the first
            ``num_vis`` samples there; ``estimator``'s edge map is the edge PNG.
        progress: a callable ``progress(done, total)`` called after each sample.

    The metrics include ``const/epe`` (:func:`stepreg.metrics.best_constant_epe`) and
    ``ratio`` = ``px/epe`` / ``const/epe``.

    Raises ``ValueError`` when no sample has a valid ground-truth pixel;
    :class:`~stepreg.engine.data.UnreadableSample` naming the file of an item that
    cannot be read.

    Example:
        >>> from stepreg import engine
        >>> model = engine.load_model(model="raft_stereo", preset="tiny").model  # random weights
        >>> scenes = engine.build_dataset("synthetic", split="val", size=(32, 64), num_samples=2)
        >>> result = engine.evaluate(model, scenes, iters=2)
        >>> result.num_samples, int(result.metrics["npix"])  # 2 scenes of 32 x 64 valid pixels
        (2, 4096)
        >>> result.metrics["ratio"] == result.metrics["px/epe"] / result.metrics["const/epe"]
        True
    """
    device = torch.device(device)
    n = len(dataset) if max_samples is None else min(len(dataset), int(max_samples))
    spec = facts_of(model, kind=kind).require_spec()
    acc = MetricAccumulator(edge_threshold=5.0, constant_guess=True)
    images: List[Path] = []
    spent = 0.0
    with eval_mode(model, estimator):
        for i in range(n):
            try:
                s = dataset[i]
            except READ_ERRORS as err:  # a damaged or missing file: named, not a traceback
                raise UnreadableSample(describe_read_error(err, f"item {i}")) from err
            left, right, gt = (_as_batch(s[k], device) for k in ("left", "right", "disp"))
            valid, nocc = (_as_batch(s[k], device) if k in s else None for k in ("valid", "nocc"))
            t0 = time.perf_counter()
            pred = predict(model, left, right, iters=iters, amp=amp, kind=spec, width=width)
            if device.type == "cuda":
                torch.cuda.synchronize(device)  # time the model, not the kernel launches
            spent += time.perf_counter() - t0
            acc.update(pred, gt, valid, nocc=nocc)
            if vis_dir is not None and i < num_vis:
                edge = None
                if estimator is not None and spec.edge_input == "final":  # it reads the prediction we have
                    with torch.no_grad():
                        edge = estimator(pred, scale_image(left))
                elif estimator is not None:
                    edge = predict_edge(model, estimator, left, right, iters=iters, amp=amp, kind=spec)
                safe = "".join(c if (c.isalnum() or c in "-_.") else "_" for c in str(s.get("name", ""))).strip("_")
                images += save_visuals(vis_dir, f"{i:04d}_{safe}" if safe else f"{i:04d}", pred[0, 0], gt[0, 0],
                                       valid, edge=edge, left=left[0])
            if progress is not None:
                progress(i + 1, n)
    metrics = acc.compute()
    if n and not metrics.get("npix", 0.0) > 0:
        raise ValueError(f"none of the {n} sample(s) has a valid ground-truth pixel (e.g. disparity maps that are "
                         "all 0, KITTI's code for no ground truth): nothing to evaluate")
    return EvalResult(metrics, n, spent / max(n, 1), images)
