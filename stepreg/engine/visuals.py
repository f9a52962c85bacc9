"""Pictures and tables of results: colourised disparity, error and edge maps
(``uint8 [H, W, 3]`` arrays, PNGs through Pillow) and a text table of metrics."""
from __future__ import annotations

from pathlib import Path
from typing import List, Mapping, Optional, Union

import numpy as np
import torch

from stepreg.data import write_image
from stepreg.edges import edge_target

__all__ = ["colorize_disparity", "colorize_error", "colorize_edge", "save_visuals", "format_table", "TABLE_COLUMNS"]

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


def colorize_disparity(disp, valid=None, *, vmax: Optional[float] = None) -> np.ndarray:
    """``uint8 [H, W, 3]``: disparity through a dark-to-bright colour map (near = bright)
    over ``[0, vmax]`` (default: the 99th percentile of the finite, valid values);
    invalid / non-finite pixels black."""
    d = _np(disp)
    ok = np.isfinite(d)
    if valid is not None:
        ok &= _np(valid) > 0.5
    vals = d[ok]
    hi = (float(np.percentile(vals, 99)) if vals.size else 1.0) if vmax is None else float(vmax)
    if not hi > 0:
        hi = 1.0
    img = _apply_map(d / hi, _DISP_MAP)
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
    """Write ``<stem>_disp.png``, with ground truth ``<stem>_gt.png`` (same colour scale)
    and ``<stem>_error.png``, ``<stem>_edge.png`` (``edge``, else the prediction's soft
    Prewitt edges) and with ``left`` ``<stem>_left.png``. Returns the paths."""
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
    put("disp", colorize_disparity(p, vmax=vmax))
    if gt is not None:
        put("gt", colorize_disparity(g, valid, vmax=vmax))
        put("error", colorize_error(p, g, valid))
    if edge is None:
        t = torch.from_numpy(p.astype(np.float32))[None, None]
        edge = edge_target(torch.nan_to_num(t), sharpness=10.0)[0, 0]
    put("edge", colorize_edge(edge))
    if left is not None:
        img = left.detach().cpu().permute(1, 2, 0).numpy() if isinstance(left, torch.Tensor) else np.asarray(left)
        put("left", img)
    return written


#: The metric table's columns: (header, metric key).
TABLE_COLUMNS = (
    ("EPE", "px/epe"), ("EPE/const", "ratio"), (">1px%", "px/bad1"), (">2px%", "px/bad2"), (">3px%", "px/bad3"),
    ("D1%", "px/d1"), ("EPE edge", "px/edge/epe"), ("EPE flat", "px/flat/epe"), (">3px% edge", "px/edge/bad3"),
)


def format_table(results: Mapping[str, Mapping[str, float]], columns=TABLE_COLUMNS, *,
                 first: str = "dataset") -> str:
    """Rows = ``results`` keys, columns = ``(title, metric key)`` pairs; missing values ``-``."""
    head = [first] + [c[0] for c in columns]
    rows = [[str(name)] + [f"{m[key]:.3f}" if key in m else "-" for _, key in columns]
            for name, m in results.items()]
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths)))
    return "\n".join([line(head), "  ".join("-" * w for w in widths)] + [line(r) for r in rows])
