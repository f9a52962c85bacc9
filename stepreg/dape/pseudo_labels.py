"""DAPE step 2: write edge pseudo labels for a target-domain image set.

The pre-trained stereo model (RAFT-Stereo or IGEV-Stereo) and the trained
:class:`stepreg.dape.EdgeEstimator` are run on every stereo pair; the
estimator's edge map of the left image is written as an 8-bit grayscale PNG
(``value = round(255 * edge)``; :func:`stepreg.data.read_edge_png` reads it
back as ``value / 255``, within ``1/510`` of the edge probability).

Which disparity the estimator reads:

* IGEV-Stereo: the full-resolution initial disparity ``init_disp`` (the
  geometry-encoding-volume regression, context-upsampled), as in the authors'
  pipeline.  It does not depend on the number of GRU updates, so one update is
  run and ``iters`` is ignored.
* RAFT-Stereo: the final full-resolution prediction after ``iters`` updates
  (``-flow``), which is what the estimator should be trained on (see
  :func:`stepreg.dape.edge_estimator_loss`).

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

Command line (also installed as ``stepreg-pseudo-labels``)::

    python -m stepreg.dape.pseudo_labels \\
        --checkpoint sr_igev.pth --model igev_stereo \\
        --left 'kitti/training/image_2/*_10.png' --right 'kitti/training/image_3/*_10.png' \\
        --root kitti --out kitti_edges

The model is rebuilt by :func:`stepreg.evaluation.load_model`, with the same
flags as ``examples/evaluate.py`` and ``examples/predict.py``: a stepreg
checkpoint knows its ``--model``, ``--config`` preset, ``--objective`` and
``--m``, so ``--checkpoint`` alone is enough; for published checkpoints pass
``--model`` / ``--config`` (default raft_stereo with its published preset;
SRU weights, SR-Stereo's ``unnet.*`` included, are detected by name).
``--estimator`` defaults to the edge estimator that ``--checkpoint`` carries.
``--valid-iters`` (32) are RAFT-Stereo's updates, ``--amp off|fp16|bf16`` the
stereo model's autocast, ``--device auto|cpu|cuda`` (auto: CUDA when
available). The older spellings ``--iters`` and ``--sru-m`` still work and
print a deprecation warning.

Pillow is imported lazily (the ``dape`` extra); tqdm is used for the
progress bar when it is installed, otherwise a line is printed every 10 %.
"""
from __future__ import annotations

import argparse
import glob
import math
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from stepreg.training import AMP_MODES, IGEV_PRESETS, MODELS, OBJECTIVES, RAFT_PRESETS, autocast, select_device

__all__ = [
    "PseudoLabelSummary",
    "generate_pseudo_labels",
    "predict_edge",
    "label_path",
    "load_estimator",
    "pairs_from_globs",
    "read_pairs_file",
    "build_parser",
    "main",
    "DIVIS_BY",
    "RAFT_PRESETS",
    "IGEV_PRESETS",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Both models are padded to multiples of 32 (IGEV-Stereo requires it; for
#: RAFT-Stereo it is what the upstream evaluation scripts use, and it keeps the
#: coarsest GRU level of every preset on an integer grid).
DIVIS_BY = 32
KINDS = MODELS
_PROG = "stepreg-pseudo-labels"


# --------------------------------------------------------------------------- summary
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


# --------------------------------------------------------------------------- helpers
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


def _check_kind(model: nn.Module, kind: Optional[str]) -> str:
    if kind is None:
        from stepreg.adapters import model_kind

        return model_kind(model)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS} or None, got {kind!r}")
    return kind


def _check_iters(iters: Any) -> int:
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 1:
        raise ValueError(f"iters must be an int >= 1, got {iters!r}")
    return iters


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
        raise ValueError(f"pairs must be an iterable of (left, right) paths, got {type(pairs).__name__}")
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


# --------------------------------------------------------------------------- core
def predict_edge(
    model: nn.Module,
    estimator: nn.Module,
    left: torch.Tensor,
    right: torch.Tensor,
    *,
    kind: Optional[str] = None,
    iters: int = 32,
    amp: str = "off",
    divis_by: int = DIVIS_BY,
) -> torch.Tensor:
    """Edge map of ``left`` from a stereo model and an edge estimator (no grad).

    The pair is padded to multiples of ``divis_by`` (replicate padding,
    :class:`stepreg.data.InputPadder` "sintel" mode), the disparity is cropped
    back to ``H x W``, and the estimator reads it with the *unpadded* left
    image normalised to ``[-1, 1]`` (``left / 127.5 - 1``).  The modules are
    used in their current train/eval mode: put them in eval mode first
    (:func:`generate_pseudo_labels` does).

    Args:
        model: RAFT-Stereo or IGEV-Stereo (ours or upstream-structured).
        estimator: :class:`stepreg.dape.EdgeEstimator` or a module with the
            same ``forward(disp, image)``.
        left, right: ``[B, 3, H, W]`` images, values 0..255, on the modules'
            device; any ``H, W``.
        kind: ``"raft_stereo"``, ``"igev_stereo"`` or None (from the class name).
        iters: RAFT-Stereo updates (>= 1); IGEV-Stereo's ``init_disp`` does not
            depend on it (one update is run).
        amp: the stereo model's autocast mode (``stepreg.training.AMP_MODES``);
            the estimator always runs in float32.
        divis_by: padding multiple (:data:`DIVIS_BY`; at least the model's own).

    Returns:
        ``[B, 1, H, W]`` float32 edge probabilities in ``[0, 1]``.
    """
    from stepreg.data import InputPadder

    kind = _check_kind(model, kind)
    iters = _check_iters(iters)
    if not (isinstance(left, torch.Tensor) and left.dim() == 4 and left.shape[1] == 3):
        raise ValueError(f"left must be a [B, 3, H, W] tensor, got {getattr(left, 'shape', type(left).__name__)}")
    if not isinstance(right, torch.Tensor) or right.shape != left.shape:
        raise ValueError(
            f"right must be a tensor of left's shape {tuple(left.shape)}, "
            f"got {getattr(right, 'shape', type(right).__name__)}"
        )
    padder = InputPadder(left.shape, divis_by=divis_by)
    left_p, right_p = padder.pad(left.float(), right.float())
    with torch.no_grad(), autocast(left_p.device, amp):
        if kind == "raft_stereo":
            _, flow_up = model(left_p, right_p, iters=iters, test_mode=True)
            disp = -flow_up[:, :1]
        else:
            # The training-return call gives (init_disp, preds); in eval mode it
            # only differs from training by BatchNorm using running statistics.
            disp, _ = model(left_p, right_p, iters=1)
    with torch.no_grad():
        disp = padder.unpad(disp.float()).contiguous()
        image = left.float() / 127.5 - 1.0
        return estimator(disp, image).float()


def _write_png_atomic(path: Path, array: np.ndarray, mode: int) -> None:
    """Write ``uint8 [H, W]`` as a grayscale PNG at ``path`` atomically.

    Encoded into ``.<name>.<random>.tmp`` in the same folder, flushed and
    fsynced, then :func:`os.replace`'d onto ``path``; the temporary file is
    removed if anything (including KeyboardInterrupt) stops it before the rename.
    """
    Image = _pil_image()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            Image.fromarray(array).save(f, format="PNG")  # uint8 [H, W] -> mode "L"
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)  # mkstemp creates 0600; give the label the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


class _Progress:
    """tqdm bar when tqdm is importable, else a stderr line per 10 %; also routes messages."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.count = total, enabled, 0
        self.bar = None
        self._decile = 0
        self._start = time.monotonic()
        if enabled and total > 0:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=total, desc="pseudo labels", unit="img", file=sys.stderr)

    def write(self, message: str) -> None:
        if self.bar is not None:
            self.bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def update(self) -> None:
        self.count += 1
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(1)
            return
        decile = (10 * self.count) // self.total
        if decile > self._decile:
            self._decile = decile
            pct = 100 * self.count // self.total
            print(
                f"pseudo labels: {pct:3d}% ({self.count}/{self.total}) {time.monotonic() - self._start:.1f} s",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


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
    kind: Optional[str] = None,
    progress: bool = True,
    amp: str = "off",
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
        kind: ``"raft_stereo"``, ``"igev_stereo"`` or None (from the model's
            class name).
        progress: show a progress bar (tqdm if installed, else a stderr line
            per 10 %) and print :meth:`PseudoLabelSummary.line` to stdout at
            the end.  Failures are reported on stderr either way.
        amp: the stereo model's autocast mode, one of
            ``stepreg.training.AMP_MODES`` (``"fp16"`` needs CUDA).

    Returns:
        :class:`PseudoLabelSummary`; ``summary.ok`` is False when any pair failed.

    Raises:
        ValueError: a bad argument (named in the message).  Per-pair problems
        never raise; they are counted in ``failed``.
    """
    if not isinstance(model, nn.Module):
        raise ValueError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    if not isinstance(estimator, nn.Module):
        raise ValueError(f"estimator must be a torch.nn.Module, got {type(estimator).__name__}")
    kind = _check_kind(model, kind)
    iters = _check_iters(iters)
    dev = _check_device(device)
    autocast(dev, amp)  # checks amp for this device (ValueError) before any pair
    pair_list = _check_pairs(pairs)
    if not isinstance(root, (str, os.PathLike)) or not os.path.isdir(root):
        raise ValueError(f"root must be an existing folder, got {root!r}")
    if not isinstance(out_dir, (str, os.PathLike)):
        raise ValueError(f"out_dir must be a path, got {out_dir!r}")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"out_dir {out_dir!r} exists and is not a folder")
    from stepreg.data import read_image

    _pil_image()  # fail early, before any model work, when Pillow is missing
    start = time.monotonic()
    summary = PseudoLabelSummary()
    inputs = {_abspath(p) for pair in pair_list for p in pair}
    claimed: Dict[Path, Path] = {}
    file_mode = _file_mode()
    # every submodule's own flag, so e.g. frozen BatchNorms stay frozen afterwards
    modes = [(m, m.training) for net in (model, estimator) for m in net.modules()]
    model.to(dev).eval()
    estimator.to(dev).eval()
    bar = _Progress(len(pair_list), progress)
    try:
        for left_path, right_path in pair_list:
            try:
                out = label_path(left_path, root, out_dir)
                if out in claimed:
                    raise ValueError(f"its label {out} is also the label of {claimed[out]}")
                claimed[out] = left_path
                if out in inputs:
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
                    kind=kind, iters=iters, amp=amp,
                )[0, 0]
                if not bool(torch.isfinite(edge).all()):
                    raise ValueError("the edge map has non-finite values")
                values = torch.round(edge.clamp(0.0, 1.0) * 255.0).to(torch.uint8).cpu().numpy()
                _write_png_atomic(out, values, file_mode)
                summary.done += 1
                summary.written.append(out)
            except Exception as exc:  # one bad pair must not stop the run
                message = f"{type(exc).__name__}: {exc}"
                summary.failed += 1
                summary.failures.append((left_path, message))
                bar.write(f"{_PROG}: failed {left_path}: {message}")
            finally:
                bar.update()
    finally:
        bar.close()
        for module, training in modes:
            module.training = training
    summary.seconds = time.monotonic() - start
    if progress:
        print(summary.line(), flush=True)
    return summary


# --------------------------------------------------------------------------- loading
def load_estimator(source: Union[PathLike, Mapping[str, Any]]) -> nn.Module:
    """An :class:`stepreg.dape.EdgeEstimator` from a file or a loaded checkpoint.

    Accepts an estimator state dict (``layer1.*``, ``layer2.*``, ``conv3.*``),
    a full SR-Stereo / stepreg checkpoint whose ``edge_estimator.*`` entries
    are used (``module.`` prefixes stripped, possibly nested under ``"model"``
    or ``"state_dict"``), or a checkpoint dict with an ``"edge_estimator"``
    sub-dict.  Files are read with ``torch.load(weights_only=True)``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: no estimator weights in it, or they do not match.
    """
    from stepreg.adapters.checkpoint import extract_state_dict, read_checkpoint, strip_module_prefix
    from stepreg.dape import EdgeEstimator

    name = "estimator" if isinstance(source, Mapping) else f"estimator {source}"
    obj = source if isinstance(source, Mapping) else read_checkpoint(source, "estimator")
    if isinstance(obj, Mapping) and isinstance(obj.get("edge_estimator"), Mapping):
        state = strip_module_prefix(extract_state_dict(obj["edge_estimator"]))
    else:
        state = strip_module_prefix(extract_state_dict(obj))
        sub = {k[len("edge_estimator."):]: v for k, v in state.items() if k.startswith("edge_estimator.")}
        if sub:
            state = sub
    est = EdgeEstimator()
    try:
        result = est.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(f"{name} does not fit an EdgeEstimator: {exc}") from None
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{name} holds no EdgeEstimator weights: missing {result.missing_keys[:6]}, "
            f"unexpected {result.unexpected_keys[:6]} (expected an EdgeEstimator state dict or "
            f"a checkpoint with edge_estimator.* entries)"
        )
    return est


# --------------------------------------------------------------------------- pair lists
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


# --------------------------------------------------------------------------- CLI
class _Deprecated(argparse.Action):
    """An old spelling of an option: stores into the new option's ``dest`` and warns."""

    def __init__(self, option_strings, dest, new: str, **kwargs) -> None:
        super().__init__(option_strings, dest, default=argparse.SUPPRESS, help=argparse.SUPPRESS, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"{_PROG}: warning: {option_string} is deprecated, use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (see :func:`main` and the module docstring)."""
    p = argparse.ArgumentParser(
        prog=_PROG,
        description="DAPE step 2: write edge pseudo labels (8-bit PNG, round(255*edge)) for stereo pairs.",
        epilog="A stepreg checkpoint knows its model, preset, objective and m (and may carry the edge "
        "estimator): --checkpoint alone is enough. For published checkpoints pass --model / --config. "
        "Exit status: 0 when every pair was done or skipped, 1 when any failed, 2 for bad arguments, "
        "130 when interrupted (re-running resumes).",
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT",
                   help="pre-trained stereo weights (stepreg, upstream or SR-Stereo)")
    p.add_argument(
        "--estimator", default=None, metavar="FILE",
        help="EdgeEstimator state dict, or a full checkpoint with edge_estimator entries "
        "(default: the estimator --checkpoint carries)",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--left", nargs="+", metavar="GLOB", help="left images (glob(s), sorted; use with --right)")
    src.add_argument("--pairs", metavar="FILE", help="text file, one 'left right' per line, relative to --root")
    p.add_argument("--right", nargs="+", metavar="GLOB", help="right images (glob(s), sorted, zipped with --left)")
    p.add_argument("--root", required=True, help="dataset root; labels keep the left images' paths relative to it")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--model", choices=KINDS, default=None, help="default: from the checkpoint, else raft_stereo")
    p.add_argument(
        "--config", metavar="PRESET", default=None,
        help=f"model preset (default: from the checkpoint, else the published one): raft_stereo "
        f"{'/'.join(RAFT_PRESETS)} (sceneflow); igev_stereo {'/'.join(IGEV_PRESETS)} (default)",
    )
    p.add_argument("--objective", choices=tuple(OBJECTIVES), default=None,
                   help="only whether an SRU is attached matters here (default: from the checkpoint; "
                   "SRU weights are also detected by name)")
    p.add_argument("--m", type=float, default=None,
                   help="SRU clip-range unit (default: from the checkpoint, else 5 for RAFT-Stereo, 2 for IGEV)")
    p.add_argument("--valid-iters", type=int, default=32, metavar="N",
                   help="RAFT-Stereo updates (32); IGEV-Stereo labels come from init_disp")
    p.add_argument("--amp", choices=AMP_MODES, default="off", help="the stereo model's autocast (off)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: cuda when available, else cpu")
    p.add_argument("--overwrite", action="store_true", help="recompute existing labels (default: skip them)")
    p.add_argument("--iters", dest="valid_iters", type=int, action=_Deprecated, new="--valid-iters")
    p.add_argument("--sru-m", dest="m", type=float, action=_Deprecated, new="--m")
    return p


def _models(args: argparse.Namespace, device: torch.device) -> Tuple[Any, nn.Module]:
    """``(stepreg.evaluation.LoadedModel, estimator)`` for the parsed arguments."""
    from stepreg.evaluation import load_model

    try:
        loaded = load_model(args.checkpoint, model=args.model, preset=args.config, objective=args.objective,
                            m=args.m, device=device)
    except (ValueError, RuntimeError) as exc:  # RuntimeError: an embedded estimator that does not fit
        raise ValueError(f"--checkpoint {args.checkpoint}: {exc}") from None
    if args.estimator is None:
        if loaded.estimator is None:
            raise ValueError(f"--checkpoint {args.checkpoint} carries no edge estimator: pass --estimator FILE")
        return loaded, loaded.estimator
    same_file = os.path.isfile(args.estimator) and os.path.samefile(args.estimator, args.checkpoint)
    if same_file and loaded.estimator is not None:
        return loaded, loaded.estimator
    return loaded, load_estimator(args.estimator)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 1 a pair failed, 2 bad arguments,
    130 interrupted by Ctrl-C; every label written so far is complete, re-running resumes)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    if args.left is not None and args.right is None:
        parser.print_usage(sys.stderr)
        print(f"{_PROG}: error: --left needs --right", file=sys.stderr)
        return 2
    if args.pairs is not None and args.right is not None:
        parser.print_usage(sys.stderr)
        print(f"{_PROG}: error: --right goes with --left, not with --pairs", file=sys.stderr)
        return 2
    try:
        if args.valid_iters < 1:
            raise ValueError(f"--valid-iters must be >= 1, got {args.valid_iters}")
        if args.m is not None and not (math.isfinite(args.m) and args.m > 0):
            raise ValueError(f"--m must be > 0, got {args.m}")
        if args.model is not None and args.config is not None:
            presets = RAFT_PRESETS if args.model == "raft_stereo" else IGEV_PRESETS
            if args.config not in presets:
                raise ValueError(f"--config for {args.model} must be one of {presets}, got {args.config!r}")
        if not os.path.isdir(args.root):
            raise ValueError(f"--root {args.root} is not a folder")
        device = select_device(args.device, amp=args.amp)
        if args.pairs is not None:
            pairs = read_pairs_file(args.pairs, args.root)
        else:
            pairs = pairs_from_globs(args.left, args.right)
        loaded, estimator = _models(args, device)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return 2
    sru = f", SRU m={loaded.m:g}" if loaded.sru else ""
    print(f"{_PROG}: model {loaded.name} ({loaded.preset}{sru}) from {args.checkpoint}, device {device}",
          file=sys.stderr)
    try:
        summary = generate_pseudo_labels(
            loaded.model, estimator, pairs, args.out, args.root, iters=args.valid_iters, device=device,
            overwrite=args.overwrite, kind=loaded.name, progress=True, amp=args.amp,
        )
    except KeyboardInterrupt:
        print(f"{_PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return 0 if summary.ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
