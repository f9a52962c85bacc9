"""Readers for the stereo benchmarks, laid out as their archives unpack (the layouts, item keys and
options: docs/programs.md).

Every reader is a :class:`torch.utils.data.Dataset` of dicts: ``left``, ``right`` ``[3,H,W]``
float32 0..255, ``disp`` ``[1,H,W]`` float32 (px, 0 where invalid), ``valid`` ``[1,H,W]`` bool
(finite, > 0, < ``max_disp``), ``nocc`` (datasets with a mask), ``edge`` (with ``edge_root``) and
``name`` (the sample id). Common options: ``edge_root`` (DAPE pseudo-label PNGs at the left
image's path relative to the root, ``.png``) and ``max_disp``. Augmentation and DAPE's
sparsification are applied around a reader, seeded per item, by
:class:`stepreg.engine.data.TrainingSet`. A missing path (or no sample found) raises :class:`FileNotFoundError` when the
reader is built, a corrupt file :class:`ValueError` when its sample is loaded, both naming the path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from stepreg.dape.sparsify import sparsify

from . import io
from .textures import _skimage_data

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


def _sample(left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray, name: str) -> dict:
    """A sample dict of ``[H, W, >=3]`` images and an ``[H, W]`` disparity (stored as 0 where not ``valid``)."""
    return {
        "left": torch.from_numpy(np.ascontiguousarray(left[..., :3])).permute(2, 0, 1).float(),
        "right": torch.from_numpy(np.ascontiguousarray(right[..., :3])).permute(2, 0, 1).float(),
        "disp": torch.from_numpy(np.where(valid, disp, 0.0).astype(np.float32))[None],
        "valid": torch.from_numpy(valid)[None],
        "name": name,
    }


def _require_dir(path: Path) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"no such directory: {path}")
    return path


class StereoDataset(Dataset):
    """Base class: a list of records plus the common loading pipeline.

    Subclasses fill ``self.records`` (left, right, disparity and optional
    non-occlusion paths) and may override :meth:`_read_gt`.
    """

    def __init__(
        self,
        root,
        *,
        edge_root=None,
        max_disp: Optional[float] = None,
    ):
        self.root = _require_dir(Path(root))
        self.edge_root = None if edge_root is None else _require_dir(Path(edge_root))
        self.max_disp = None if max_disp is None else float(max_disp)
        self.records: List[_Record] = []

    def _finish(self, records: List[_Record], what: str) -> None:
        if not records:
            raise FileNotFoundError(f"no {what} samples found under {self.root}")
        for r in records:
            for path in (r.left, r.right, r.disp, r.nocc, self._edge_path(r)):
                if path is not None:
                    io._require_file(path)
        self.records = records

    def _edge_path(self, rec: _Record) -> Optional[Path]:
        if self.edge_root is None:
            return None
        return (self.edge_root / rec.left.relative_to(self.root)).with_suffix(".png")

    def _read_gt(self, rec: _Record):
        """``(disp float32 [H,W], valid bool [H,W], nocc bool [H,W] | None)`` from a PFM (``inf``: no
        ground truth) and the optional mask (255: non-occluded)."""
        d = io.read_pfm(rec.disp)
        if d.ndim == 3:  # some SceneFlow exports carry 3 identical channels
            d = d[..., 0]
        if rec.nocc is None:
            return d, np.isfinite(d), None
        m = io.read_png_raw(rec.nocc)
        if m.shape != d.shape:
            raise ValueError(f"mask {rec.nocc} is {m.shape}, the disparity is {d.shape}")
        return d, np.isfinite(d), m == (255 if m.dtype == np.uint8 else 65535)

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
        sample = _sample(left, right, disp, valid, rec.name)
        if nocc is not None:
            sample["nocc"] = torch.from_numpy(nocc & valid)[None]
        edge_path = self._edge_path(rec)
        if edge_path is not None:
            sample["edge"] = read_edge_map(edge_path, disp.shape)
        return sample


class SceneFlow(StereoDataset):
    """SceneFlow (FlyingThings3D, Monkaa, Driving), ``root`` holding the subsets as they unpack::

        FlyingThings3D/frames_{cleanpass,finalpass}/{TRAIN,TEST}/{A,B,C}/NNNN/{left,right}/NNNN.png
        FlyingThings3D/disparity/{TRAIN,TEST}/{A,B,C}/NNNN/left/NNNN.pfm
        Monkaa/..., Driving/...: the same below frames_<pass>/ and disparity/, without TRAIN/TEST

    Every PNG in a ``left`` folder below ``frames_<pass>`` is a sample. ``split="train"``:
    FlyingThings3D ``TRAIN`` plus Monkaa and Driving (those in ``subsets``, each of which must
    exist); ``split="test"``: FlyingThings3D ``TEST``. No ``nocc``.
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
            for left in sorted(top.rglob("left/*.png")):
                right = left.parent.parent / "right" / left.name
                disp = (base / "disparity" / left.relative_to(base / frames)).with_suffix(".pfm")
                name = str(left.relative_to(self.root).with_suffix("")).replace(os.sep, "/")
                records.append(_Record(left, right, disp, None, name))
        self._finish(records, f"SceneFlow {split}/{pass_}")


class KITTI(StereoDataset):
    """KITTI stereo 2012 / 2015, reference frames ``*_10.png`` of ``root/training``::

        2012: colored_0/NNNNNN_10.png, colored_1/..., disp_occ/... [, disp_noc/...]
        2015: image_2/NNNNNN_10.png,   image_3/...,   disp_occ_0/... [, disp_noc_0/...]

    Disparities are 16-bit PNGs (value / 256, 0 = no ground truth); ``nocc`` is the valid mask
    of ``disp_noc`` where that folder exists.
    """

    LAYOUT = {
        2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
        2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
    }

    def __init__(self, root, year: int = 2015, **kwargs):
        super().__init__(root, **kwargs)
        if year not in self.LAYOUT:
            raise ValueError(f"year must be 2012 or 2015, got {year!r}")
        self.year = year
        im_l, im_r, occ, noc = self.LAYOUT[year]
        base = _require_dir(self.root / "training")
        dl, dr, dd = _require_dir(base / im_l), _require_dir(base / im_r), _require_dir(base / occ)
        dn = base / noc
        records = [_Record(left, dr / left.name, dd / left.name, (dn / left.name) if dn.is_dir() else None,
                           f"training/{im_l}/{left.stem}") for left in sorted(dl.glob("*_10.png"))]
        self._finish(records, f"KITTI {year} training")

    def _read_gt(self, rec):
        d, v = io.read_kitti_disp(rec.disp)
        n = None
        if rec.nocc is not None:
            dn, n = io.read_kitti_disp(rec.nocc)
            if dn.shape != d.shape:
                raise ValueError(f"{rec.nocc} is {dn.shape}, {rec.disp} is {d.shape}")
        return d, v, n


class Middlebury(StereoDataset):
    """Middlebury 2014 as packaged for MiddEval3 (training scenes), ``root`` the ``MiddEval3``
    folder or its parent::

        training{F,H,Q}/<scene>/im0.png, im1.png, disp0GT.pfm (inf = no ground truth), mask0nocc.png (255 = nocc)
    """

    def __init__(self, root, resolution: str = "F", **kwargs):
        super().__init__(root, **kwargs)
        if resolution not in ("F", "H", "Q"):
            raise ValueError(f"resolution must be 'F', 'H' or 'Q', got {resolution!r}")
        self.resolution = resolution
        base = self.root / "MiddEval3" if (self.root / "MiddEval3").is_dir() else self.root
        top = _require_dir(base / f"training{resolution}")
        records = [_Record(scene / "im0.png", scene / "im1.png", scene / "disp0GT.pfm", scene / "mask0nocc.png",
                           f"training{resolution}/{scene.name}") for scene in sorted(top.iterdir()) if scene.is_dir()]
        self._finish(records, f"Middlebury training{resolution}")


class ETH3D(StereoDataset):
    """ETH3D low-res two-view, training scenes (grayscale images, replicated to RGB); ``root``
    holds::

        two_view_training/<scene>/im0.png, im1.png
        two_view_training_gt/<scene>/disp0GT.pfm (inf = no ground truth), mask0nocc.png (255 = nocc)
    """

    def __init__(self, root, **kwargs):
        super().__init__(root, **kwargs)
        img_top = _require_dir(self.root / "two_view_training")
        gt_top = _require_dir(self.root / "two_view_training_gt")
        records = [_Record(scene / "im0.png", scene / "im1.png", gt_top / scene.name / "disp0GT.pfm",
                           gt_top / scene.name / "mask0nocc.png", f"two_view_training/{scene.name}")
                   for scene in sorted(img_top.iterdir()) if scene.is_dir()]
        self._finish(records, "ETH3D training")


def motorcycle() -> dict:
    """The Middlebury 2014 "Motorcycle" pair that scikit-image ships (quarter size,
    :func:`skimage.data.stereo_motorcycle`) as a sample dict like the readers' (no ``nocc``;
    ``inf`` in its left-view disparity = no ground truth). Needs scikit-image (the ``data`` extra).
    """
    left, right, disp = _skimage_data("motorcycle() needs").stereo_motorcycle()
    disp = np.asarray(disp, dtype=np.float32)
    return _sample(left, right, disp, np.isfinite(disp) & (disp > 0), "skimage/motorcycle")
