"""Evaluation helpers: predictions at any image size, dataset metrics and pictures.

* :func:`predict` pads a batch to the model's multiple (replicate padding,
  :class:`~stepreg.data.InputPadder`), runs the model in test mode and crops the
  positive disparity back to the input size.
* :func:`estimate_edges` runs a DAPE :class:`~stepreg.dape.EdgeEstimator` on
  what it was trained on (IGEV-Stereo's init disparity, RAFT-Stereo's final one).
* :func:`evaluate` accumulates :func:`stepreg.metrics.disparity_metrics` over a
  dataset with :class:`~stepreg.metrics.MetricAccumulator` (all / nocc / edge /
  flat regions) and can save colourised disparity, error and edge PNGs.
* :func:`colorize_disparity`, :func:`colorize_error`, :func:`colorize_edge`
  return ``uint8 [H, W, 3]`` arrays; :func:`save_visuals` writes them (Pillow).
* :func:`format_table` prints metrics of several datasets as a text table.

Only torch and numpy are needed, except for writing PNGs (Pillow, imported lazily).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from stepreg.metrics import MetricAccumulator

__all__ = [
    "LoadedModel",
    "load_model",
    "predict",
    "estimate_edges",
    "evaluate",
    "EvalResult",
    "colorize_disparity",
    "colorize_error",
    "colorize_edge",
    "save_visuals",
    "format_table",
    "TABLE_COLUMNS",
]

# Control points (position, r, g, b) of the colour maps; linear in between.
_DISP_MAP = np.array([
    [0.00, 0, 0, 4], [0.13, 40, 11, 84], [0.25, 101, 21, 110], [0.38, 159, 42, 99],
    [0.50, 212, 72, 66], [0.63, 245, 125, 21], [0.75, 250, 193, 39], [0.88, 245, 230, 120],
    [1.00, 252, 255, 164],
], dtype=np.float64)
_EDGE_MAP = np.array([
    [0.0, 0, 0, 0], [0.35, 170, 20, 10], [0.7, 255, 190, 30], [1.0, 255, 255, 255],
], dtype=np.float64)
# Error bins in px (upper bounds) and their colours, blue (good) to red (bad).
_ERROR_BINS = np.array([0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 16.0, np.inf])
_ERROR_COLOURS = np.array([
    [49, 54, 149], [69, 117, 180], [116, 173, 209], [171, 217, 233], [224, 243, 248],
    [254, 224, 144], [253, 174, 97], [244, 109, 67], [165, 0, 38],
], dtype=np.uint8)


@dataclass
class LoadedModel:
    """What :func:`load_model` built: the model (eval mode, on the device), the
    DAPE edge estimator if the checkpoint carries one, and how it was built."""

    model: nn.Module
    estimator: Optional[nn.Module]
    name: str
    preset: str
    sru: bool
    m: float
    checkpoint: Optional[str]
    saved_config: Dict[str, Any] = field(default_factory=dict)


def load_model(
    checkpoint: Optional[Union[str, Path]] = None,
    *,
    model: Optional[str] = None,
    preset: Optional[str] = None,
    objective: Optional[str] = None,
    m: Optional[float] = None,
    device: Union[str, torch.device] = "cpu",
) -> LoadedModel:
    """Rebuild a model for inference from a checkpoint (ours or published).

    Arguments left as None are taken from a stepreg checkpoint's saved run
    config (``model``, ``config`` preset, ``objective``, ``m``), else the
    defaults (RAFT-Stereo, the published preset, the model's m). The SRU is
    attached when ``objective`` says so (``sru``, ``reference``) or, without an
    objective, when the checkpoint holds SRU weights (``sru.*`` or SR-Stereo's
    ``unnet.*``). Weights load through :func:`stepreg.adapters.load_checkpoint`
    (strict; files needing pickled code are refused). A DAPE edge estimator is
    built when the checkpoint carries one (stepreg's ``edge_estimator`` entry or
    SR-Stereo's ``edge_estimator.*`` keys). Without a checkpoint the weights are
    random (for smoke tests).
    """
    from stepreg.adapters import attach_sru, load_checkpoint
    from stepreg.adapters.checkpoint import extract_state_dict, read_checkpoint, strip_module_prefix
    from stepreg.training import DEFAULT_M, build_model, build_objective, default_preset

    obj: Any = None
    saved: Dict[str, Any] = {}
    est_state = None
    state = None
    if checkpoint is not None:
        obj = read_checkpoint(checkpoint)
        if isinstance(obj, dict):
            if isinstance(obj.get("config"), dict):
                saved = obj["config"]
            if isinstance(obj.get("edge_estimator"), dict):
                est_state = obj["edge_estimator"]
        state = strip_module_prefix(extract_state_dict(obj))
    name = model or saved.get("model") or "raft_stereo"
    preset = preset or saved.get("config") or default_preset(name)
    objective = objective or saved.get("objective")
    m = float(m if m is not None else saved.get("m") or DEFAULT_M.get(name, 2.0))
    if objective is not None:
        sru = build_objective(objective, name, m).sru
    else:
        sru = state is not None and any(k.startswith(("sru.", "unnet.")) for k in state)
    net = build_model(name, preset)
    if sru:
        attach_sru(net, m=m)
    if state is not None:
        result = load_checkpoint(net, state, strict=True)
        if result.edge_estimator:
            est_state = result.edge_estimator
    estimator = None
    if est_state:
        from stepreg.dape import EdgeEstimator

        estimator = EdgeEstimator()
        estimator.load_state_dict(est_state)
        estimator.to(device).eval()
    net.to(device).eval()
    return LoadedModel(net, estimator, name, preset, sru, m, None if checkpoint is None else str(checkpoint), saved)


def _kind(model: nn.Module) -> str:
    from stepreg.adapters.wrapper import model_kind

    return model_kind(model)


def _multiple(model: nn.Module, multiple: Optional[int]) -> int:
    if multiple is not None:
        if isinstance(multiple, bool) or not isinstance(multiple, int) or multiple < 1:
            raise ValueError(f"multiple must be a positive int, got {multiple!r}")
        return multiple
    from stepreg.training import model_multiple

    return model_multiple(model)


def _check_pair(left: torch.Tensor, right: torch.Tensor) -> None:
    if not isinstance(left, torch.Tensor) or left.dim() != 4 or left.shape[1] != 3:
        raise ValueError(f"left must be a [B,3,H,W] tensor, got {getattr(left, 'shape', type(left).__name__)}")
    if not isinstance(right, torch.Tensor) or right.shape != left.shape:
        raise ValueError(f"right must have left's shape {tuple(left.shape)}, got {getattr(right, 'shape', None)}")


@torch.no_grad()
def predict(model: nn.Module, left: torch.Tensor, right: torch.Tensor, *, iters: int = 32, amp: str = "off",
            multiple: Optional[int] = None) -> torch.Tensor:
    """Final disparity of a RAFT-Stereo / IGEV-Stereo model for images of any size.

    Args:
        model: the bare model (put it in eval mode first); on the images' device.
        left, right: ``[B,3,H,W]`` in 0..255.
        iters: updates; amp: ``"off" | "fp16" | "bf16"`` autocast.
        multiple: pad H, W to a multiple of this (default
            :func:`stepreg.training.model_multiple`), cropped back afterwards.

    Returns ``[B,1,H,W]`` float32 positive disparity in pixels.
    """
    from stepreg.data import InputPadder
    from stepreg.training import autocast

    _check_pair(left, right)
    padder = InputPadder(left.shape, divis_by=_multiple(model, multiple))
    l, r = padder.pad(left.float(), right.float())
    with autocast(l.device, amp):
        out = model(l, r, iters=iters, test_mode=True)
    disp = -out[1] if _kind(model) == "raft_stereo" else out
    return padder.unpad(disp.float())


@torch.no_grad()
def estimate_edges(model: nn.Module, estimator: nn.Module, left: torch.Tensor, right: torch.Tensor, *,
                   iters: int = 32, amp: str = "off", multiple: Optional[int] = None) -> torch.Tensor:
    """DAPE edge map ``[B,1,H,W]`` in [0, 1] of a pair: the estimator reads what
    :class:`stepreg.training.TrainingModule` trains it on, IGEV-Stereo's
    full-resolution init disparity (one forward with ``iters=1``; the init does
    not depend on the updates) or RAFT-Stereo's final prediction, with the left
    image scaled to [-1, 1]: :func:`stepreg.dape.pseudo_labels.predict_edge`, padded
    to ``multiple`` (default: the model's). Both modules in eval mode."""
    from stepreg.dape.pseudo_labels import predict_edge

    _check_pair(left, right)
    return predict_edge(model, estimator, left, right, iters=iters, amp=amp, divis_by=_multiple(model, multiple))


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


def _stem(name: str, index: int) -> str:
    safe = "".join(c if (c.isalnum() or c in "-_.") else "_" for c in str(name)).strip("_")
    return f"{index:04d}_{safe}" if safe else f"{index:04d}"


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
    edge_threshold: Optional[float] = 5.0,
    multiple: Optional[int] = None,
    progress: Optional[Any] = None,
) -> EvalResult:
    """Metrics of ``model`` on ``dataset`` (one sample at a time, any size).

    Args:
        model: the bare model; it is put in eval mode, and every submodule's
            train/eval mode is restored afterwards (frozen BatchNorms stay frozen).
        dataset: items with ``left``, ``right`` [3,H,W], ``disp`` [1,H,W],
            optional ``valid``, ``nocc``, ``name`` (:mod:`stepreg.data`'s layout).
        iters, amp, multiple: see :func:`predict`.
        max_samples: evaluate only the first ones.
        vis_dir, num_vis: write colourised disparity / ground truth / error /
            edge PNGs of the first ``num_vis`` samples there (needs Pillow).
        estimator: a DAPE edge estimator: its edge map is the edge PNG (else the
            soft Prewitt edges of the prediction).
        edge_threshold: Prewitt threshold of the edge / flat split of the metrics.
        progress: a callable ``progress(done, total)`` called after each sample.
    """
    device = torch.device(device)
    n = len(dataset) if max_samples is None else min(len(dataset), int(max_samples))
    acc = MetricAccumulator(edge_threshold=edge_threshold)
    modes = [(m, m.training) for m in model.modules()]
    if estimator is not None:
        modes += [(m, m.training) for m in estimator.modules()]
        estimator.eval()
    model.eval()
    images: List[Path] = []
    spent = 0.0
    try:
        for i in range(n):
            s = dataset[i]
            left, right = _as_batch(s["left"], device), _as_batch(s["right"], device)
            gt = _as_batch(s["disp"], device)
            valid = _as_batch(s["valid"], device) if "valid" in s else None
            nocc = _as_batch(s["nocc"], device) if "nocc" in s else None
            t0 = time.perf_counter()
            pred = predict(model, left, right, iters=iters, amp=amp, multiple=multiple)
            if device.type == "cuda":
                torch.cuda.synchronize(device)  # time the model, not the kernel launches
            spent += time.perf_counter() - t0
            acc.update(pred, gt, valid, nocc=nocc)
            if vis_dir is not None and i < num_vis:
                edge = None
                if estimator is not None:
                    edge = estimate_edges(model, estimator, left, right, iters=iters, amp=amp, multiple=multiple)
                images += save_visuals(vis_dir, _stem(s.get("name", ""), i), pred[0, 0], gt[0, 0],
                                       None if valid is None else valid[0, 0],
                                       edge=None if edge is None else edge[0, 0], left=left[0])
            if progress is not None:
                progress(i + 1, n)
    finally:
        for m, training in modes:  # restore every module's mode (frozen BatchNorms stay frozen)
            m.training = training
    return EvalResult(acc.compute(), n, spent / max(n, 1), images)


# --------------------------------------------------------------------------- pictures
def _apply_map(t: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
    rgb = [np.interp(t, cmap[:, 0], cmap[:, c]) for c in (1, 2, 3)]
    return np.clip(np.round(np.stack(rgb, axis=-1)), 0, 255).astype(np.uint8)


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().float().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    while x.ndim > 2 and x.shape[0] == 1:
        x = x[0]
    if x.ndim != 2:
        raise ValueError(f"expected an [H, W] map, got shape {x.shape}")
    return x


def colorize_disparity(disp, valid=None, *, vmin: Optional[float] = None, vmax: Optional[float] = None) -> np.ndarray:
    """``uint8 [H, W, 3]``: disparity through a dark-to-bright colour map (near =
    bright), over ``[vmin, vmax]`` (default 0 and the 99th percentile of the
    finite, valid values); invalid / non-finite pixels black."""
    d = _np(disp)
    ok = np.isfinite(d)
    if valid is not None:
        ok &= _np(valid) > 0.5
    vals = d[ok]
    lo = 0.0 if vmin is None else float(vmin)
    hi = (float(np.percentile(vals, 99)) if vals.size else 1.0) if vmax is None else float(vmax)
    if not hi > lo:
        hi = lo + 1.0
    img = _apply_map((d - lo) / (hi - lo), _DISP_MAP)
    img[~ok] = 0
    return img


def colorize_error(pred, gt, valid=None) -> np.ndarray:
    """``uint8 [H, W, 3]``: absolute error binned at 0.25/0.5/1/2/3/5/8/16 px, blue
    (small) to red (large); pixels without ground truth black."""
    p, g = _np(pred), _np(gt)
    ok = np.isfinite(g) & (g > 0) & np.isfinite(p)
    if valid is not None:
        ok &= _np(valid) > 0.5
    err = np.abs(np.where(ok, p - g, 0.0))
    img = _ERROR_COLOURS[np.searchsorted(_ERROR_BINS, err, side="left").clip(0, len(_ERROR_BINS) - 1)]
    img[~ok] = 0
    return img


def colorize_edge(edge) -> np.ndarray:
    """``uint8 [H, W, 3]``: an edge map in [0, 1] (black = flat, white = edge)."""
    return _apply_map(_np(edge), _EDGE_MAP)


def save_visuals(out_dir: Union[str, Path], stem: str, pred, gt=None, valid=None, *, edge=None,
                 left=None) -> List[Path]:
    """Write ``<stem>_disp.png`` (prediction), and with ground truth
    ``<stem>_gt.png`` (same colour scale) and ``<stem>_error.png``, and
    ``<stem>_edge.png`` (``edge`` if given, else the soft Prewitt edges of the
    prediction, :func:`stepreg.dape.edge_target` with sharpness 10), and
    ``<stem>_left.png`` if ``left`` is given. Returns the paths."""
    from stepreg.dape import edge_target
    from stepreg.data import write_image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = _np(pred)
    written: List[Path] = []

    def put(suffix: str, img: np.ndarray) -> None:
        path = out / f"{stem}_{suffix}.png"
        write_image(path, img)
        written.append(path)

    vmax = None
    if gt is not None:
        g = _np(gt)
        ok = np.isfinite(g) & (g > 0) & (True if valid is None else _np(valid) > 0.5)
        if ok.any():
            vmax = float(np.percentile(g[ok], 99))
    put("disp", colorize_disparity(p, vmin=0.0, vmax=vmax))
    if gt is not None:
        put("gt", colorize_disparity(g, valid, vmin=0.0, vmax=vmax))
        put("error", colorize_error(p, g, valid))
    if edge is None:
        t = torch.from_numpy(p.astype(np.float32))[None, None]
        edge = edge_target(torch.nan_to_num(t), sharpness=10.0)[0, 0]
    put("edge", colorize_edge(edge))
    if left is not None:
        img = left.detach().cpu().permute(1, 2, 0).numpy() if isinstance(left, torch.Tensor) else np.asarray(left)
        put("left", img)
    return written


TABLE_COLUMNS = (
    ("EPE", "px/epe"), (">1px%", "px/bad1"), (">2px%", "px/bad2"), (">3px%", "px/bad3"), ("D1%", "px/d1"),
    ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe"), (">3px% edge", "px/edge/bad3"),
)


def format_table(results: Mapping[str, Mapping[str, float]], columns=TABLE_COLUMNS, *,
                 first: str = "dataset") -> str:
    """Rows = ``results`` keys, columns = ``(title, metric key)`` pairs; missing values ``-``."""
    head = [first] + [c[0] for c in columns]
    rows = [[str(name)] + [f"{m[key]:.3f}" if key in m else "-" for _, key in columns]
            for name, m in results.items()]
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths)))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(head), sep] + [line(r) for r in rows])
