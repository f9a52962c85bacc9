"""DAPE step 2: write edge pseudo labels for a target-domain image set.

The pre-trained stereo model (RAFT-Stereo or IGEV-Stereo) and the trained
:class:`stepreg.dape.EdgeEstimator` are run on every stereo pair; the
estimator's edge map of the left image is written as an 8-bit grayscale PNG
(``value = round(255 * edge)``; :func:`stepreg.data.read_edge_png` reads it
back as ``value / 255``, within ``1/510`` of the edge probability).

Which disparity the estimator reads:

what the family's :class:`~stepreg.adapters.ModelSpec` says (``edge_input``),
through :func:`stepreg.engine.predict_edge`:

* IGEV-Stereo: the full-resolution initial disparity ``init_disp`` (the
  geometry-encoding-volume regression, context-upsampled), as in the authors'
  pipeline.  It does not depend on the number of GRU updates, so one update is
  run and ``iters`` is ignored.
* RAFT-Stereo: the final full-resolution prediction after ``iters`` updates
  (``-flow``), which is what the estimator should be trained on (see
  :func:`stepreg.dape.edge_estimator_loss`).

Both are padded to multiples of :data:`DIVIS_BY` (32).

Layout: the label of ``ROOT/<rel>/<name>.<ext>`` is ``OUT/<rel>/<name>.png``
(``ROOT/training/image_2/000000_10.png`` ->
``OUT/training/image_2/000000_10.png``).

Robustness: every PNG is encoded into a hidden temporary file in its
destination folder (``.<name>.png.<random>.tmp``, never ending in ``.png``),
flushed to disk and renamed into place with :func:`os.replace`, so a run
killed at any moment leaves only complete labels (plus, after a hard kill, at
most one stale ``.tmp`` file per folder, safe to delete).  Existing labels are
skipped unless ``overwrite``, so re-running the same command resumes.  A pair
that cannot be processed (unreadable or corrupt image, left/right size
mismatch, left image outside ROOT, non-finite output, ...) is reported on
stderr by its path and skipped; the run goes on, and the command's exit code
is 1 when anything failed.

Command line: ``stepreg-pseudo-labels`` (:mod:`stepreg.cli.pseudo_labels`).

Pillow is imported lazily (the ``dape`` extra); tqdm is used for the
progress bar when it is installed, otherwise a line is printed every 10 %.
"""
from __future__ import annotations

import contextlib
import glob
import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from stepreg.adapters import ModelSpec, facts_of
from stepreg.data import read_edge_png, read_image, write_image
from stepreg.data.io import file_identity
from stepreg.edges import edge_target

from .recipe import autocast, eval_mode
from .predict import _check_iters, _check_width, predict_edge
from .progress import Reporter

__all__ = [
    "PseudoLabelSummary",
    "generate_pseudo_labels",
    "label_path",
    "pairs_from_globs",
    "read_pairs_file",
    "label_dataset",
    "label_quality",
    "DIVIS_BY",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Inputs are padded to a multiple of this many pixels.
DIVIS_BY = 32
_PROG = "stepreg-pseudo-labels"


@dataclass
class PseudoLabelSummary:
    """What :func:`generate_pseudo_labels` did.

    Attributes:
        done: labels written in this run.
        skipped: pairs whose label already existed (``overwrite=False``).
        failed: pairs that could not be processed.
        seconds: wall-clock time of the run.
        written: paths of the labels written, in input order.
        failures: ``(left image path, message)`` of every failed pair.
    """

    done: int = 0
    skipped: int = 0
    failed: int = 0
    seconds: float = 0.0
    written: List[Path] = field(default_factory=list)
    failures: List[Tuple[Path, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when no pair failed."""
        return self.failed == 0

    def line(self) -> str:
        """The one-line summary printed at the end of a run."""
        return (
            f"pseudo labels: {self.done} done, {self.skipped} skipped, {self.failed} failed, "
            f"{self.seconds:.1f} s"
        )


def _pil_image():
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "writing pseudo labels needs Pillow: pip install 'stepreg[dape]' (or pip install Pillow)"
        ) from exc
    return Image


def _abspath(path: PathLike) -> Path:
    """Absolute, normalised (``..`` folded) path; symlinks are *not* resolved,
    so a link inside ROOT counts as inside ROOT."""
    return Path(os.path.abspath(os.fspath(path)))


def label_path(left: PathLike, root: PathLike, out_dir: PathLike) -> Path:
    """Where the label of ``left`` goes: ``out_dir / relpath(left, root)`` with suffix ``.png``.

    Raises:
        ValueError: ``left`` is not inside ``root`` (paths are compared after
            :func:`os.path.abspath`, without resolving symlinks).
    """
    left_abs, root_abs = _abspath(left), _abspath(root)
    try:
        rel = left_abs.relative_to(root_abs)
    except ValueError:
        raise ValueError(f"left image {left} is outside root {root}") from None
    if not rel.parts:
        raise ValueError(f"left image {left} is the root folder itself")
    return _abspath(out_dir) / rel.with_suffix(".png")


def _check_device(device: Union[str, torch.device]) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device must be 'cpu', 'cuda' or a torch.device, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device is {device!r} but CUDA is not available")
    return dev


def _check_pairs(pairs: Iterable[Sequence[PathLike]]) -> List[Tuple[Path, Path]]:
    if isinstance(pairs, (str, bytes, os.PathLike)) or not isinstance(pairs, Iterable):
        raise TypeError(f"pairs must be an iterable of (left, right) paths, got {type(pairs).__name__}")
    out: List[Tuple[Path, Path]] = []
    for i, pair in enumerate(pairs):
        ok = isinstance(pair, (tuple, list)) and len(pair) == 2
        ok = ok and all(isinstance(p, (str, os.PathLike)) for p in pair)
        if not ok:
            raise ValueError(f"pairs[{i}] must be a (left, right) pair of paths, got {pair!r}")
        out.append((Path(pair[0]), Path(pair[1])))
    return out


def _image_tensor(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 ``[H, W, 3]`` -> float32 ``[1, 3, H, W]`` in 0..255 on ``device``."""
    return torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1).unsqueeze(0).to(device).float()


def _write_png_atomic(path: Path, array: np.ndarray) -> None:
    """Write ``uint8 [H, W]`` as a grayscale PNG at ``path`` with
    :func:`stepreg.data.io.atomic_write` (a hidden temporary file in the same folder,
    fsynced and renamed into place; removed if anything stops it before the rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, array)  # uint8 [H, W] -> mode "L", atomically


def generate_pseudo_labels(
    model: nn.Module,
    estimator: nn.Module,
    pairs: Iterable[Sequence[PathLike]],
    out_dir: PathLike,
    root: PathLike,
    *,
    iters: int = 32,
    device: Union[str, torch.device] = "cpu",
    overwrite: bool = False,
    kind: Union[str, ModelSpec, None] = None,
    progress: bool = True,
    amp: str = "off",
    width: Optional[int] = None,
) -> PseudoLabelSummary:
    """Write one edge pseudo-label PNG per left image.

    For each ``(left, right)`` pair the images are read
    (:func:`stepreg.data.read_image`: uint8 RGB, grayscale replicated), the
    edge map is computed by :func:`predict_edge` and written as an 8-bit
    grayscale PNG, ``round(255 * edge)``, of the left image's size at
    :func:`label_path` ``(left, root, out_dir)``.  See the module docstring
    for the atomic writes, resuming and error handling.

    Args:
        model: pre-trained RAFT-Stereo or IGEV-Stereo (checkpoint loaded).
        estimator: trained :class:`stepreg.dape.EdgeEstimator`.
        pairs: ``(left, right)`` image paths (str or PathLike).
        out_dir: output folder (created when missing).
        root: existing folder that every left image lies in; the label keeps
            the left image's path relative to it.
        iters: RAFT-Stereo updates (>= 1, upstream's validation default 32);
            ignored by IGEV-Stereo, whose ``init_disp`` is used.
        device: where to run; ``model`` and ``estimator`` are moved there
            (``.to(device)``, in place) and put in eval mode during the run;
            every submodule's train/eval flag is restored afterwards.
        overwrite: recompute labels that already exist (default: skip them).
        kind: the model's family (a registered name or spec) when
            :func:`stepreg.adapters.spec.spec_for` cannot recognise it.
        progress: show a progress bar (tqdm if installed, else a stderr line
            per 10 %) and print :meth:`PseudoLabelSummary.line` to stdout at
            the end.  Failures are reported on stderr either way.
        amp: the stereo model's autocast mode, one of
            ``stepreg.engine.AMP_MODES`` (``"fp16"`` needs CUDA).
        width: label each pair resized to this width (e.g. the width of the
            synthetic scenes the model was trained on), the edge map resized
            back to the image's size (:func:`predict_edge`); None: as it is.

    Returns:
        :class:`PseudoLabelSummary`; ``summary.ok`` is False when any pair failed.

    Raises:
        ValueError: a bad argument (named in the message).  Per-pair problems
        never raise; they are counted in ``failed``.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    if not isinstance(estimator, nn.Module):
        raise TypeError(f"estimator must be a torch.nn.Module, got {type(estimator).__name__}")
    spec = facts_of(model, kind=kind).require_spec()
    iters = _check_iters(iters)
    width = _check_width(width)
    dev = _check_device(device)
    autocast(dev, amp)  # checks amp for this device (ValueError) before any pair
    pair_list = _check_pairs(pairs)
    if not isinstance(root, (str, os.PathLike)) or not os.path.isdir(root):
        raise ValueError(f"root must be an existing folder, got {root!r}")
    if not isinstance(out_dir, (str, os.PathLike)):
        raise ValueError(f"out_dir must be a path, got {out_dir!r}")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"out_dir {out_dir!r} exists and is not a folder")
    _pil_image()  # fail early, before any model work, when Pillow is missing
    start = time.monotonic()
    summary = PseudoLabelSummary()
    if file_identity(out_dir) == file_identity(root) or file_identity(out_dir) in {
            file_identity(p.parent) for pair in pair_list for p in pair}:
        raise ValueError(f"out_dir {out_dir} is the folder of the input images (by another name): the labels would "
                         f"land among, or over, the images: choose another out_dir")
    inputs = {file_identity(p) for pair in pair_list for p in pair}  # compared by device and inode, not by name
    claimed: Dict[tuple, Path] = {}
    model.to(dev)
    estimator.to(dev)
    bar = Reporter(len(pair_list), label="pseudo labels", unit="img", show="bar" if progress else "plain",
                   stream=sys.stderr, percent=10 if progress else None)  # failures are reported either way
    with eval_mode(model, estimator), contextlib.closing(bar):
        for left_path, right_path in pair_list:
            try:
                out = label_path(left_path, root, out_dir)
                key = file_identity(out)
                if key in claimed:
                    raise ValueError(f"its label {out} is also the label of {claimed[key]}")
                claimed[key] = left_path
                if key in inputs:
                    raise ValueError(f"its label {out} would overwrite an input image")
                if not overwrite and os.path.lexists(out):
                    summary.skipped += 1
                    continue
                left_img = read_image(left_path)
                right_img = read_image(right_path)
                if left_img.shape != right_img.shape:
                    raise ValueError(
                        f"left is {left_img.shape[1]}x{left_img.shape[0]} but right {right_path} is "
                        f"{right_img.shape[1]}x{right_img.shape[0]}"
                    )
                edge = predict_edge(
                    model, estimator, _image_tensor(left_img, dev), _image_tensor(right_img, dev),
                    kind=spec, iters=iters, amp=amp, multiple=DIVIS_BY, width=width,
                )[0, 0]
                if not bool(torch.isfinite(edge).all()):
                    raise ValueError("the edge map has non-finite values")
                values = torch.round(edge.clamp(0.0, 1.0) * 255.0).to(torch.uint8).cpu().numpy()
                _write_png_atomic(out, values)
                summary.done += 1
                summary.written.append(out)
            except Exception as exc:  # one bad pair must not stop the run
                message = f"{type(exc).__name__}: {exc}"
                summary.failed += 1
                summary.failures.append((left_path, message))
                bar.line(f"{_PROG}: failed {left_path}: {message}")
            finally:
                bar.advance()
    summary.seconds = time.monotonic() - start
    if progress:
        print(summary.line(), flush=True)
    return summary


def pairs_from_globs(left: Sequence[str], right: Sequence[str]) -> List[Tuple[Path, Path]]:
    """Pairs from glob patterns: each side's matches sorted (by path string) and zipped.

    ``left`` / ``right`` are one or more patterns each (``**`` recursive;
    relative patterns against the current folder; a literal existing path
    matches itself, so shell-expanded lists work too).

    Raises:
        ValueError: a side matches nothing, or the two sides match different counts.
    """
    def expand(side: str, patterns: Sequence[str]) -> List[str]:
        if isinstance(patterns, str):
            patterns = [patterns]
        found = set()
        for pattern in patterns:
            found.update(p for p in glob.glob(os.fspath(pattern), recursive=True) if os.path.isfile(p))
        if not found:
            raise ValueError(f"--{side} {' '.join(map(str, patterns))!s} matches no file")
        return sorted(found)

    lefts, rights = expand("left", left), expand("right", right)
    if len(lefts) != len(rights):
        raise ValueError(f"--left matches {len(lefts)} files but --right matches {len(rights)}; they must be equal")
    return [(Path(a), Path(b)) for a, b in zip(lefts, rights)]


def read_pairs_file(path: PathLike, root: PathLike) -> List[Tuple[Path, Path]]:
    """Pairs from a text file with one ``left right`` per line.

    Fields are split like a shell (:func:`shlex.split`: quote paths with
    spaces); blank lines and ``#`` comments are ignored.  Relative paths are
    resolved against ``root`` (the dataset root, so a list is portable with
    its dataset); absolute paths are used as they are.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a line without exactly two fields (file and line number named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
    root = Path(root)
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            fields = shlex.split(line, comments=True)
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: {exc}") from None
        if not fields:
            continue
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected 'left right', got {len(fields)} field(s): {line.strip()!r}")
        pairs.append(tuple(root / f for f in fields))  # an absolute f replaces root
    return pairs


def label_dataset(model: nn.Module, estimator: nn.Module, dataset: Sequence[Mapping[str, Any]],
                  out_dir: PathLike, *, iters: int = 32, device: Union[str, torch.device] = "cpu",
                  amp: str = "off") -> Path:
    """Pseudo labels for an in-memory dataset (e.g. the synthetic target domain):
    its images are written as PNGs under ``out_dir/target_images/{left,right}/<name>.png``
    and labelled with :func:`generate_pseudo_labels` (the tool users run), so the
    label of item ``name`` is ``out_dir/pseudo_labels/<name>.png``, where
    :class:`~stepreg.engine.data.TrainingSet` (``edge_root``) looks it up. Returns the
    label folder; ``RuntimeError`` if any item failed."""
    out_dir = Path(out_dir)
    labels, images = out_dir / "pseudo_labels", out_dir / "target_images"
    pairs = []
    for i in range(len(dataset)):
        sample = dataset[i]
        pair = (images / "left" / f"{sample['name']}.png", images / "right" / f"{sample['name']}.png")
        for path, key in zip(pair, ("left", "right")):
            path.parent.mkdir(parents=True, exist_ok=True)
            write_image(path, sample[key].permute(1, 2, 0).numpy())
        pairs.append(pair)
    summary = generate_pseudo_labels(model, estimator, pairs, labels, images / "left", iters=iters, device=device,
                                     overwrite=True, progress=False, amp=amp)
    if not summary.ok:
        raise RuntimeError(f"pseudo labels failed for {summary.failed} item(s): {summary.failures[:3]}")
    return labels


def label_quality(labels: PathLike, dataset: Sequence[Mapping[str, Any]], *, t: float = 0.25,
                  threshold: float = 5.0) -> Dict[str, float]:
    """How well pseudo labels (edge >= ``t``) find the ground truth's edges
    (:func:`stepreg.edges.edge_target`, Prewitt > ``threshold``), over every pixel of
    every item: ``{"precision", "recall"}`` (each 0 when its denominator is 0)."""
    tp = fp = fn = 0.0
    for i in range(len(dataset)):
        sample = dataset[i]
        pred = torch.from_numpy(read_edge_png(Path(labels) / f"{sample['name']}.png")) >= t
        gt = edge_target(sample["disp"][None], threshold=threshold)[0, 0] > 0.5
        tp += float((pred & gt).sum())
        fp += float((pred & ~gt).sum())
        fn += float((~pred & gt).sum())
    return {"precision": tp / max(tp + fp, 1.0), "recall": tp / max(tp + fn, 1.0)}
