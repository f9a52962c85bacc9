"""Readers for the stereo benchmarks, laid out as their archives unpack.

Every reader is a :class:`torch.utils.data.Dataset` whose items are dicts:

=========  ===============  ==================================================
key        shape / type     meaning
=========  ===============  ==================================================
left       [3,H,W] float32  left image, 0..255 (grayscale replicated)
right      [3,H,W] float32  right image
disp       [1,H,W] float32  left-view disparity in px, > 0 where valid, 0 elsewhere
valid      [1,H,W] bool     pixel has ground truth (finite, > 0, < ``max_disp``)
nocc       [1,H,W] bool     valid and non-occluded (only datasets with a mask)
edge       [1,H,W] float32  DAPE edge pseudo-label in [0, 1] (with ``edge_root``)
name       str              sample id (path of the left image relative to root)
=========  ===============  ==================================================

Common options (all readers):

* ``augment``: a callable ``sample -> sample`` (e.g.
  :class:`~stepreg.data.augment.StereoAugmentor` for SceneFlow,
  :class:`~stepreg.data.augment.SparseStereoAugmentor` for the real sets).
* ``edge_root``: directory of DAPE pseudo-label PNGs (8-bit, value/255;
  16-bit files are divided by 65535) at the left image's path relative to the
  dataset root, with extension ``.png``.
* ``sparsify`` (needs ``edge_root``): thin ``valid`` with
  :func:`stepreg.dape.sparsify` (drop pixels whose edge value is
  ``>= sparsify_t``, keep the rest with probability ``sparsify_keep``).
  ``"fresh"`` draws a new mask at every load, after augmentation (as the
  DAPE authors do); ``"fixed"`` draws one mask per sample from a generator
  seeded by ``(sparsify_seed, index)``, at the native resolution before
  augmentation, so every epoch sees the same ground-truth pixels (use a
  :class:`~stepreg.data.augment.SparseStereoAugmentor` then: the dense one's
  conservative mask resize erodes a sparse mask).
* ``max_disp``: ground truth at or above it is invalid (default: no limit;
  RAFT-Stereo trains SceneFlow with 512 and IGEV evaluates it with 192).

All file paths are checked when the reader is built: a missing root, folder
or file raises :class:`FileNotFoundError` naming the path, and a reader that
finds no samples raises :class:`FileNotFoundError` too.  A corrupt file raises
:class:`ValueError` naming the path when the sample is loaded.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from stepreg.dape.sparsify import sparsify

from . import io

__all__ = ["StereoDataset", "SceneFlow", "KITTI", "Middlebury", "ETH3D", "motorcycle", "read_edge_map", "sparsify_sample"]


@dataclass
class _Record:
    left: Path
    right: Path
    disp: Path
    nocc: Optional[Path] = None
    name: str = ""


def read_edge_map(path: Path, shape: Sequence[int]) -> torch.Tensor:
    """DAPE edge map ``[1, H, W]`` float32 in [0, 1] from an edge PNG
    (:func:`stepreg.data.read_edge_png`); ``ValueError`` unless it is ``shape`` (H, W)."""
    edge = io.read_edge_png(path)
    if edge.shape != tuple(shape):
        raise ValueError(f"edge map {path} is {edge.shape}, the sample is {tuple(shape)}")
    return torch.from_numpy(edge)[None]


def sparsify_sample(sample: dict, *, t: float, keep: float, generator: Optional[torch.Generator] = None) -> None:
    """DAPE's ground-truth sparsification (:func:`stepreg.dape.sparsify`) applied in
    place to a sample's ``valid``, ``disp`` (0 where no longer valid) and ``nocc``;
    needs the sample's ``edge``."""
    if "edge" not in sample:
        raise ValueError("sparsify needs DAPE edges (edge_root)")
    valid = sparsify(sample["valid"], sample["edge"], t=t, keep=keep, generator=generator)
    sample["valid"] = valid
    sample["disp"] = torch.where(valid, sample["disp"], torch.zeros_like(sample["disp"]))
    if "nocc" in sample:
        sample["nocc"] = sample["nocc"] & valid


def _require_dir(path: Path) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"no such directory: {path}")
    return path


def _require_files(*paths: Optional[Path]) -> None:
    for p in paths:
        if p is not None and not p.is_file():
            raise FileNotFoundError(f"no such file: {p}")


class StereoDataset(Dataset):
    """Base class: a list of records plus the common loading pipeline.

    Subclasses fill ``self.records`` (left, right, disparity and optional
    non-occlusion paths) and implement :meth:`_read_gt`.
    """

    has_nocc = False

    def __init__(
        self,
        root,
        *,
        augment: Optional[Callable] = None,
        edge_root=None,
        sparsify: Optional[str] = None,
        sparsify_t: float = 0.25,
        sparsify_keep: float = 0.5,
        sparsify_seed: int = 0,
        max_disp: Optional[float] = None,
    ):
        self.root = Path(root)
        _require_dir(self.root)
        self.augment = augment
        self.edge_root = None if edge_root is None else Path(edge_root)
        if self.edge_root is not None:
            _require_dir(self.edge_root)
        if sparsify not in (None, "fresh", "fixed"):
            raise ValueError(f"sparsify must be None, 'fresh' or 'fixed', got {sparsify!r}")
        if sparsify is not None and self.edge_root is None:
            raise ValueError("sparsify needs edge_root (the DAPE edge pseudo-labels)")
        self.sparsify = sparsify
        self.sparsify_t = float(sparsify_t)
        self.sparsify_keep = float(sparsify_keep)
        self.sparsify_seed = int(sparsify_seed)
        self.max_disp = None if max_disp is None else float(max_disp)
        self.records: List[_Record] = []

    # -- helpers for subclasses ---------------------------------------------
    def _finish(self, records: List[_Record], what: str) -> None:
        if not records:
            raise FileNotFoundError(f"no {what} samples found under {self.root}")
        for r in records:
            _require_files(r.left, r.right, r.disp, r.nocc, self._edge_path(r))
        self.records = records

    def _edge_path(self, rec: _Record) -> Optional[Path]:
        if self.edge_root is None:
            return None
        rel = rec.left.relative_to(self.root)
        return (self.edge_root / rel).with_suffix(".png")

    def _read_gt(self, rec: _Record):
        """Return ``(disp float32 [H,W], valid bool [H,W], nocc bool [H,W] | None)``."""
        raise NotImplementedError

    # -- Dataset API ----------------------------------------------------------
    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index = index % len(self)
        rec = self.records[index]
        left = io.read_image(rec.left)
        right = io.read_image(rec.right)
        disp, valid, nocc = self._read_gt(rec)
        if left.shape != right.shape or left.shape[:2] != disp.shape:
            raise ValueError(
                f"size mismatch in sample {rec.name}: left {left.shape[:2]}, right {right.shape[:2]}, "
                f"disparity {disp.shape} ({rec.disp})"
            )
        valid = valid & np.isfinite(disp) & (disp > 0)
        if self.max_disp is not None:
            valid &= disp < self.max_disp
        disp = np.where(valid, disp, 0.0).astype(np.float32)
        sample = {
            "left": torch.from_numpy(left).permute(2, 0, 1).float(),
            "right": torch.from_numpy(right).permute(2, 0, 1).float(),
            "disp": torch.from_numpy(disp)[None],
            "valid": torch.from_numpy(valid)[None],
            "name": rec.name,
        }
        if nocc is not None:
            sample["nocc"] = torch.from_numpy(nocc & valid)[None]
        edge_path = self._edge_path(rec)
        if edge_path is not None:
            sample["edge"] = read_edge_map(edge_path, disp.shape)
        if self.sparsify == "fixed":
            seed = int(np.random.SeedSequence([self.sparsify_seed, index]).generate_state(1, np.uint64)[0] >> 1)
            self._apply_sparsify(sample, torch.Generator().manual_seed(seed))
        if self.augment is not None:
            sample = self.augment(sample)
        if self.sparsify == "fresh":
            self._apply_sparsify(sample, None)
        return sample

    def _apply_sparsify(self, sample: dict, generator) -> None:
        sparsify_sample(sample, t=self.sparsify_t, keep=self.sparsify_keep, generator=generator)


def _pfm_disp(path: Path) -> np.ndarray:
    d = io.read_pfm(path)
    if d.ndim == 3:  # some SceneFlow exports carry 3 identical channels
        d = d[..., 0]
    return d


class SceneFlow(StereoDataset):
    """SceneFlow (FlyingThings3D, Monkaa, Driving).

    Layout (``root`` holds the three subsets)::

        FlyingThings3D/frames_{cleanpass,finalpass}/{TRAIN,TEST}/{A,B,C}/NNNN/{left,right}/NNNN.png
        FlyingThings3D/disparity/{TRAIN,TEST}/{A,B,C}/NNNN/left/NNNN.pfm
        Monkaa/frames_*/<scene>/{left,right}/NNNN.png,  Monkaa/disparity/<scene>/left/NNNN.pfm
        Driving/frames_*/<focal>/<direction>/<speed>/{left,right}/NNNN.png,
        Driving/disparity/<focal>/<direction>/<speed>/left/NNNN.pfm

    Every PNG below ``frames_<pass>`` in a folder named ``left`` is a sample;
    its right image and disparity are at the same path with the ``left``
    folder renamed ``right`` and ``frames_<pass>`` renamed ``disparity``
    (extension ``.pfm``).  ``split="train"``: FlyingThings3D ``TRAIN`` plus
    all of Monkaa and Driving (those in ``subsets``); ``split="test"``:
    FlyingThings3D ``TEST`` only (the usual SceneFlow test set; Monkaa and
    Driving have no test split and are ignored).  Every requested subset must
    exist.  No occlusion masks (no ``nocc``).
    """

    SUBSETS = ("FlyingThings3D", "Monkaa", "Driving")

    def __init__(
        self,
        root,
        split: str = "train",
        pass_: str = "clean",
        subsets: Sequence[str] = SUBSETS,
        **kwargs,
    ):
        super().__init__(root, **kwargs)
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if pass_ not in ("clean", "final"):
            raise ValueError(f"pass_ must be 'clean' or 'final', got {pass_!r}")
        for s in subsets:
            if s not in self.SUBSETS:
                raise ValueError(f"unknown SceneFlow subset {s!r}; choose from {self.SUBSETS}")
        self.split, self.pass_ = split, pass_
        frames = f"frames_{pass_}pass"
        use = [s for s in subsets if split == "train" or s == "FlyingThings3D"]
        records: List[_Record] = []
        for subset in use:
            base = _require_dir(self.root / subset)
            top = _require_dir(base / frames)
            if subset == "FlyingThings3D":
                top = _require_dir(top / ("TRAIN" if split == "train" else "TEST"))
            _require_dir(base / "disparity")
            for left in sorted(top.rglob("*.png")):
                if left.parent.name != "left":
                    continue
                rel = left.relative_to(base / frames)
                parts = rel.parts
                right = base / frames / Path(*parts[:-2]) / "right" / parts[-1]
                disp = (base / "disparity" / rel).with_suffix(".pfm")
                name = str(left.relative_to(self.root).with_suffix("")).replace(os.sep, "/")
                records.append(_Record(left, right, disp, None, name))
        self._finish(records, f"SceneFlow {split}/{pass_}")

    def _read_gt(self, rec):
        d = _pfm_disp(rec.disp)
        return d, np.isfinite(d), None


class KITTI(StereoDataset):
    """KITTI stereo 2012 / 2015 (training split, reference frames ``*_10.png``).

    ``root`` is the folder holding ``training/`` (``data_stereo_flow`` for
    2012, ``data_scene_flow`` for 2015).  Layout::

        2012: training/colored_0/NNNNNN_10.png, training/colored_1/..., training/disp_occ/...
              optional training/disp_noc/...
        2015: training/image_2/NNNNNN_10.png,  training/image_3/...,   training/disp_occ_0/...
              optional training/disp_noc_0/...

    Disparities are 16-bit PNGs (value / 256, 0 = no ground truth).  When the
    ``disp_noc`` folder exists, ``nocc`` is its valid mask.
    """

    LAYOUT = {
        2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
        2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
    }

    def __init__(self, root, year: int = 2015, split: str = "training", **kwargs):
        super().__init__(root, **kwargs)
        if year not in self.LAYOUT:
            raise ValueError(f"year must be 2012 or 2015, got {year!r}")
        if split != "training":
            raise ValueError("only the 'training' split has ground truth")
        self.year, self.split = year, split
        im_l, im_r, occ, noc = self.LAYOUT[year]
        base = _require_dir(self.root / split)
        dl, dr, dd = _require_dir(base / im_l), _require_dir(base / im_r), _require_dir(base / occ)
        dn = base / noc
        self.has_nocc = dn.is_dir()
        records = []
        for left in sorted(dl.glob("*_10.png")):
            records.append(
                _Record(left, dr / left.name, dd / left.name, (dn / left.name) if self.has_nocc else None,
                        f"{split}/{im_l}/{left.stem}")
            )
        self._finish(records, f"KITTI {year} {split}")

    def _read_gt(self, rec):
        d, v = io.read_kitti_disp(rec.disp)
        n = None
        if rec.nocc is not None:
            dn, n = io.read_kitti_disp(rec.nocc)
            if dn.shape != d.shape:
                raise ValueError(f"{rec.nocc} is {dn.shape}, {rec.disp} is {d.shape}")
        return d, v, n


def _read_nocc_mask(path: Path, shape) -> np.ndarray:
    m = io.read_png_raw(path)
    if m.shape != shape:
        raise ValueError(f"mask {path} is {m.shape}, the disparity is {shape}")
    return m == (255 if m.dtype == np.uint8 else 65535)


class Middlebury(StereoDataset):
    """Middlebury 2014 as packaged for MiddEval3 (training scenes).

    ``root`` is the ``MiddEval3`` folder (or its parent).  Layout::

        training{F,H,Q}/<scene>/im0.png, im1.png, disp0GT.pfm, mask0nocc.png

    ``disp0GT.pfm`` marks missing ground truth with ``inf``; ``mask0nocc.png``
    is 255 on non-occluded pixels (128 occluded, 0 invalid) -> ``nocc``.
    """

    has_nocc = True

    def __init__(self, root, resolution: str = "F", split: str = "training", **kwargs):
        super().__init__(root, **kwargs)
        if resolution not in ("F", "H", "Q"):
            raise ValueError(f"resolution must be 'F', 'H' or 'Q', got {resolution!r}")
        if split != "training":
            raise ValueError("only the 'training' split has ground truth")
        self.resolution, self.split = resolution, split
        base = self.root / "MiddEval3" if (self.root / "MiddEval3").is_dir() else self.root
        top = _require_dir(base / f"{split}{resolution}")
        records = []
        for scene in sorted(p for p in top.iterdir() if p.is_dir()):
            records.append(
                _Record(scene / "im0.png", scene / "im1.png", scene / "disp0GT.pfm", scene / "mask0nocc.png",
                        f"{split}{resolution}/{scene.name}")
            )
        self._finish(records, f"Middlebury {split}{resolution}")

    def _read_gt(self, rec):
        d = _pfm_disp(rec.disp)
        return d, np.isfinite(d), _read_nocc_mask(rec.nocc, d.shape)


class ETH3D(StereoDataset):
    """ETH3D low-res two-view (training scenes).

    ``root`` holds::

        two_view_training/<scene>/im0.png, im1.png           (grayscale, replicated to RGB)
        two_view_training_gt/<scene>/disp0GT.pfm, mask0nocc.png

    ``inf`` in ``disp0GT.pfm`` = no ground truth; ``mask0nocc.png`` 255 = non-occluded.
    """

    has_nocc = True

    def __init__(self, root, split: str = "training", **kwargs):
        super().__init__(root, **kwargs)
        if split != "training":
            raise ValueError("only the 'training' split has ground truth")
        self.split = split
        img_top = _require_dir(self.root / f"two_view_{split}")
        gt_top = _require_dir(self.root / f"two_view_{split}_gt")
        records = []
        for scene in sorted(p for p in img_top.iterdir() if p.is_dir()):
            g = gt_top / scene.name
            records.append(
                _Record(scene / "im0.png", scene / "im1.png", g / "disp0GT.pfm", g / "mask0nocc.png",
                        f"two_view_{split}/{scene.name}")
            )
        self._finish(records, f"ETH3D {split}")

    def _read_gt(self, rec):
        d = _pfm_disp(rec.disp)
        return d, np.isfinite(d), _read_nocc_mask(rec.nocc, d.shape)


def motorcycle() -> dict:
    """The Middlebury 2014 "Motorcycle" pair that scikit-image ships (quarter size).

    Uses :func:`skimage.data.stereo_motorcycle`, which returns ``(left,
    right, disp)``: two ``uint8 [500, 741, 3]`` images and a ``float32
    [500, 741]`` *left-view* disparity (``left(x) ~ right(x - disp)``; checked
    photometrically) with ``inf`` where there is no ground truth.

    Returns a sample dict like the readers' (``"left"``, ``"right"``
    ``[3,H,W]``, ``"disp"`` ``[1,H,W]`` with 0 at invalid pixels, ``"valid"``
    ``[1,H,W]`` = finite ground truth, ``"name"``).  Needs scikit-image (the
    ``data`` extra).
    """
    try:
        from skimage import data as skdata
    except ImportError as exc:
        raise ImportError(
            "motorcycle() needs scikit-image: pip install 'stepreg[data]' (or pip install scikit-image)"
        ) from exc
    left, right, disp = skdata.stereo_motorcycle()
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim == 3:
        disp = disp[..., 0]
    valid = np.isfinite(disp) & (disp > 0)
    return {
        "left": torch.from_numpy(np.ascontiguousarray(left[..., :3])).permute(2, 0, 1).float(),
        "right": torch.from_numpy(np.ascontiguousarray(right[..., :3])).permute(2, 0, 1).float(),
        "disp": torch.from_numpy(np.where(valid, disp, 0.0).astype(np.float32))[None],
        "valid": torch.from_numpy(valid)[None],
        "name": "skimage/motorcycle",
    }
