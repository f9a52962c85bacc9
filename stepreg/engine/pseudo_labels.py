"""DAPE step 2 (docs/dape.md): edge pseudo labels for a target-domain image set, one 8-bit PNG
per left image; the inputs' readers and checks. The command line: :mod:`stepreg.cli.pseudo_labels`."""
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

from stepreg import _checks
from stepreg.adapters import ModelSpec, facts_of
from stepreg.data import read_edge_png, read_image, write_image
from stepreg.data.io import _pil, file_identity
from stepreg.edges import edge_target

from .recipe import autocast, available, eval_mode
from .predict import _check_width, predict_edge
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
    """What :func:`generate_pseudo_labels` did: labels ``done`` (their paths ``written``, in input
    order), pairs ``skipped`` (their label existed) and ``failed`` (``failures``: ``(left image path,
    message)``), in ``seconds`` of wall-clock time."""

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
        return f"pseudo labels: {self.done} done, {self.skipped} skipped, {self.failed} failed, {self.seconds:.1f} s"


def label_path(left: PathLike, root: PathLike, out_dir: PathLike) -> Path:
    """Where the label of ``left`` goes: ``out_dir / relpath(left, root)`` with suffix ``.png``;
    ``ValueError`` when ``left`` is not inside ``root`` (absolute paths, symlinks not resolved)."""
    try:
        rel = Path(os.path.abspath(left)).relative_to(os.path.abspath(root))
    except ValueError:
        raise ValueError(f"left image {left} is outside root {root}") from None
    return Path(os.path.abspath(out_dir)) / rel.with_suffix(".png")


def _image_tensor(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 ``[H, W, 3]`` -> float32 ``[1, 3, H, W]`` in 0..255 on ``device``."""
    return torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1).unsqueeze(0).to(device).float()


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
    """Write one edge pseudo-label PNG per left image (:func:`predict_edge`), of the left
    image's size, at :func:`label_path` ``(left, root, out_dir)``.

    Args:
        model, estimator: moved to ``device``, in eval mode during the run (every
            submodule's flag restored afterwards).
        root: existing folder that every left image lies in.
        iters, amp, width, kind: as :func:`predict_edge`.
        overwrite: recompute labels that already exist (default: skip them).
        progress: a progress bar (tqdm, else a stderr line per 10 %) and
            :meth:`PseudoLabelSummary.line` on stdout at the end.

    Returns the :class:`PseudoLabelSummary` (``ok``: no pair failed).

    Raises:
        ValueError: a bad argument (named in the message); per-pair problems never raise.
    """
    for name, module in (("model", model), ("estimator", estimator)):
        if not isinstance(module, nn.Module):
            raise TypeError(f"{name} must be a torch.nn.Module, got {type(module).__name__}")
    spec = facts_of(model, kind=kind).require_spec()
    iters = _checks.integer("iters", iters, low=1)
    width = _check_width(width)
    dev = available(device)
    autocast(dev, amp)  # checks amp for this device (ValueError) before any pair
    if isinstance(pairs, (str, bytes, os.PathLike)) or not isinstance(pairs, Iterable):
        raise TypeError(f"pairs must be an iterable of (left, right) paths, got {type(pairs).__name__}")
    pair_list: List[Tuple[Path, Path]] = []
    for i, pair in enumerate(pairs):
        ok = isinstance(pair, (tuple, list)) and len(pair) == 2
        ok = ok and all(isinstance(p, (str, os.PathLike)) for p in pair)
        if not ok:
            raise ValueError(f"pairs[{i}] must be a (left, right) pair of paths, got {pair!r}")
        pair_list.append((Path(pair[0]), Path(pair[1])))
    if not isinstance(root, (str, os.PathLike)) or not os.path.isdir(root):
        raise ValueError(f"root must be an existing folder, got {root!r}")
    if not isinstance(out_dir, (str, os.PathLike)):
        raise ValueError(f"out_dir must be a path, got {out_dir!r}")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"out_dir {out_dir!r} exists and is not a folder")
    _pil()  # fail early, before any model work, when Pillow is missing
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
                out.parent.mkdir(parents=True, exist_ok=True)
                write_image(out, values)  # uint8 [H, W] -> mode "L", atomically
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
    """Pairs from glob patterns (one or more per side; ``**`` recursive; an existing path
    matches itself): each side's matches sorted and zipped.

    Raises:
        ValueError: a side matches nothing, or the two sides match different counts.
    """
    def expand(side: str, patterns: Sequence[str]) -> List[str]:
        found = {p for pattern in patterns for p in glob.glob(os.fspath(pattern), recursive=True) if os.path.isfile(p)}
        if not found:
            raise ValueError(f"--{side} {' '.join(map(str, patterns))!s} matches no file")
        return sorted(found)

    lefts, rights = expand("left", left), expand("right", right)
    if len(lefts) != len(rights):
        raise ValueError(f"--left matches {len(lefts)} files but --right matches {len(rights)}; they must be equal")
    return [(Path(a), Path(b)) for a, b in zip(lefts, rights)]


def read_pairs_file(path: PathLike, root: PathLike) -> List[Tuple[Path, Path]]:
    """Pairs from a text file with one ``left right`` per line, split like a shell (quote
    paths with spaces; ``#`` comments), relative paths against ``root``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a line without exactly two fields (file and line number named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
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
        pairs.append(tuple(Path(root) / f for f in fields))  # an absolute f replaces root
    return pairs


def label_dataset(model: nn.Module, estimator: nn.Module, dataset: Sequence[Mapping[str, Any]],
                  out_dir: PathLike, *, iters: int = 32, device: Union[str, torch.device] = "cpu",
                  amp: str = "off") -> Path:
    """Pseudo labels for an in-memory dataset: its images written as PNGs under
    ``out_dir/target_images`` and labelled with :func:`generate_pseudo_labels`, so the label
    of item ``name`` is ``out_dir/pseudo_labels/<name>.png`` (a
    :class:`~stepreg.engine.data.TrainingSet`'s ``edge_root``). Returns the label folder;
    ``RuntimeError`` if any item failed."""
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
