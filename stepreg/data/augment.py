"""Training augmentation for stereo samples, after RAFT-Stereo / IGEV-Stereo (what it does:
docs/programs.md, "Augmentation"). Both augmentors take the sample dicts of
:mod:`stepreg.data.datasets` (``nocc`` treated like ``valid``, ``edge`` like the images, other keys
passed through) and return a new dict. Randomness: the ``rng=`` given to ``__call__``, or the
augmentor's own generator seeded from ``seed`` (re-derived from the worker seed inside a
:class:`torch.utils.data.DataLoader` worker, so workers do not repeat each other).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["StereoAugmentor", "SparseStereoAugmentor", "AugmentParams", "PhotoParams"]


@dataclass
class PhotoParams:
    """Colour jitter for one image (factors of 1 = identity)."""

    order: Tuple[int, ...] = (0, 1, 2)  # 0 brightness, 1 contrast, 2 saturation
    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    gamma: float = 1.0
    gain: float = 1.0


@dataclass
class AugmentParams:
    """Everything one call of an augmentor draws (see ``sample_params``)."""

    photo_left: Optional[PhotoParams] = None
    photo_right: Optional[PhotoParams] = None
    erase_boxes: list = field(default_factory=list)  # (y0, x0, dy, dx) on the right image
    out_size: Optional[Tuple[int, int]] = None  # resized (H, W); None = no resize
    vflip: bool = False
    crop_y: int = 0
    crop_x: int = 0
    crop_y_right: int = 0


def _gray(img: torch.Tensor) -> torch.Tensor:
    # ITU-R 601-2 luma, as PIL/torchvision use
    return (0.299 * img[..., 0:1, :, :] + 0.587 * img[..., 1:2, :, :] + 0.114 * img[..., 2:3, :, :])


def _apply_photo(img: torch.Tensor, p: PhotoParams) -> torch.Tensor:
    """Colour jitter on a float 0..255 image ``[3, H, W]`` (clamped after every step, as on uint8 images)."""
    out = img
    for op in p.order:
        if op == 0 and p.brightness != 1.0:
            out = (out * p.brightness).clamp(0, 255)
        elif op == 1 and p.contrast != 1.0:
            m = _gray(out).mean()
            out = ((out - m) * p.contrast + m).clamp(0, 255)
        elif op == 2 and p.saturation != 1.0:
            g = _gray(out)
            out = ((out - g) * p.saturation + g).clamp(0, 255)
    if p.gamma != 1.0 or p.gain != 1.0:
        out = (255.0 * p.gain * (out / 255.0).clamp(min=0) ** p.gamma).clamp(0, 255)
    return out


def _resize_bilinear(x: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    return F.interpolate(x[None].float(), size=size, mode="bilinear", align_corners=False)[0]


class StereoAugmentor:
    """Augmentation for dense ground truth.

    Args:
        crop_size: ``(H, W)`` of the output crop.
        min_scale, max_scale: log2 range of the random zoom (``2**U(min, max)``);
            the zoom is raised where needed so the crop fits (with a margin).
        do_flip: ``False`` or ``"v"`` (vertical flip with probability ``v_flip_prob``).
        yjitter: crop the right image up to ±2 rows off the left crop.
        spatial_prob: probability of the random zoom (otherwise only the
            minimum zoom that lets the crop fit is applied).
        stretch_prob, max_stretch: probability and log2 range of an extra
            independent x / y stretch.
        brightness, contrast: jitter factors are drawn from ``[1-v, 1+v]``.
        saturation: ``(lo, hi)`` range of the saturation factor.
        gamma: ``(gamma_min, gamma_max, gain_min, gain_max)``.
        asymmetric_prob: probability that left and right get independent
            colour jitter (otherwise both get the same, with statistics
            computed over the pair).
        eraser_prob, eraser_bounds: probability of pasting 1-2 boxes of the
            mean colour into the right image, box side range in pixels
            (clipped to the image size).  Ground truth is unchanged (the
            boxes mimic occlusions).
        photometric: set ``False`` to switch colour jitter and eraser off.
        seed: seed of the augmentor's own generator (``None``: fresh entropy).
    """

    def __init__(
        self,
        crop_size: Sequence[int],
        min_scale: float = -0.2,
        max_scale: float = 0.5,
        do_flip=False,
        yjitter: bool = False,
        *,
        spatial_prob: float = 1.0,
        stretch_prob: float = 0.8,
        max_stretch: float = 0.2,
        v_flip_prob: float = 0.1,
        brightness: float = 0.4,
        contrast: float = 0.4,
        saturation: Sequence[float] = (0.6, 1.4),
        gamma: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
        asymmetric_prob: float = 0.2,
        eraser_prob: float = 0.5,
        eraser_bounds: Sequence[int] = (50, 100),
        photometric: bool = True,
        seed: Optional[int] = None,
    ):
        if do_flip not in (False, None, "v"):
            raise ValueError(
                "do_flip must be False or 'v': a horizontally flipped stereo pair needs "
                "the right-view disparity, which is not available"
            )
        self.crop_size = (int(crop_size[0]), int(crop_size[1]))
        self.min_scale, self.max_scale = float(min_scale), float(max_scale)
        self.do_flip = do_flip or False
        self.yjitter = bool(yjitter)
        self.spatial_prob = float(spatial_prob)
        self.stretch_prob = float(stretch_prob)
        self.max_stretch = float(max_stretch)
        self.v_flip_prob = float(v_flip_prob)
        self.brightness = float(brightness)
        self.contrast = float(contrast)
        self.saturation = (float(saturation[0]), float(saturation[1]))
        if len(gamma) != 4:
            raise ValueError("gamma must be (gamma_min, gamma_max, gain_min, gain_max)")
        self.gamma = tuple(float(g) for g in gamma)
        self.asymmetric_prob = float(asymmetric_prob)
        self.eraser_prob = float(eraser_prob)
        self.eraser_bounds = (int(eraser_bounds[0]), int(eraser_bounds[1]))
        self.photometric = bool(photometric)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._worker_key = None

    def _own_rng(self) -> np.random.Generator:
        info = torch.utils.data.get_worker_info()
        key = None if info is None else (info.id, info.seed)
        if key != self._worker_key:
            self._worker_key = key
            if key is not None:
                entropy = [info.seed % (2**63)] + ([] if self.seed is None else [int(self.seed)])
                self._rng = np.random.default_rng(entropy)
        return self._rng

    def _margin(self) -> int:
        return 8

    def _photo(self, rng) -> PhotoParams:
        b, c = self.brightness, self.contrast
        return PhotoParams(
            order=tuple(int(i) for i in rng.permutation(3)),
            brightness=float(rng.uniform(max(0.0, 1 - b), 1 + b)),
            contrast=float(rng.uniform(max(0.0, 1 - c), 1 + c)),
            saturation=float(rng.uniform(*self.saturation)),
            gamma=float(rng.uniform(self.gamma[0], self.gamma[1])),
            gain=float(rng.uniform(self.gamma[2], self.gamma[3])),
        )

    def sample_params(self, shape: Tuple[int, int], rng: Optional[np.random.Generator] = None) -> AugmentParams:
        """Draw the parameters of one augmentation of an ``H x W`` sample."""
        rng = self._own_rng() if rng is None else rng
        ht, wd = int(shape[0]), int(shape[1])
        p = AugmentParams()
        if self.photometric:
            if rng.random() < self.asymmetric_prob:
                p.photo_left, p.photo_right = self._photo(rng), self._photo(rng)
            else:
                p.photo_left = p.photo_right = self._photo(rng)
            if rng.random() < self.eraser_prob:
                lo, hi = self.eraser_bounds
                for _ in range(int(rng.integers(1, 3))):
                    y0, x0 = int(rng.integers(0, ht)), int(rng.integers(0, wd))
                    dy = int(rng.integers(min(lo, ht), min(hi, ht) + 1))
                    dx = int(rng.integers(min(lo, wd), min(hi, wd) + 1))
                    p.erase_boxes.append((y0, x0, dy, dx))
        ch, cw = self.crop_size
        m = self._margin()
        need = max((ch + m) / ht, (cw + m) / wd)  # the zoom that lets the crop fit (with a margin)
        sx = sy = 2 ** rng.uniform(self.min_scale, self.max_scale)
        if rng.random() < self.stretch_prob:
            sx *= 2 ** rng.uniform(-self.max_stretch, self.max_stretch)
            sy *= 2 ** rng.uniform(-self.max_stretch, self.max_stretch)
        if rng.random() >= self.spatial_prob:  # no random zoom: only the one the crop needs
            sx = sy = 1.0
        nh, nw = max(int(round(ht * max(sy, need))), ch), max(int(round(wd * max(sx, need))), cw)
        if (nh, nw) != (ht, wd):
            p.out_size = (nh, nw)
        if self.do_flip == "v":
            p.vflip = bool(rng.random() < self.v_flip_prob)
        jit = 2 if self.yjitter and nh >= ch + 4 else 0
        p.crop_y = int(rng.integers(jit, nh - ch - jit + 1))
        p.crop_x = int(rng.integers(0, nw - cw + 1))
        p.crop_y_right = p.crop_y + (int(rng.integers(-jit, jit + 1)) if jit else 0)
        return p

    def _resize_gt(self, disp, valid, nocc, size, fx):
        """Dense resize: bilinear disparity, conservative masks."""
        d = _resize_bilinear(torch.where(valid, disp, torch.zeros_like(disp)), size) * fx
        v = _resize_bilinear(valid, size) >= 1.0 - 1e-5
        return d, v, None if nocc is None else (_resize_bilinear(nocc & valid, size) >= 1.0 - 1e-5) & v

    def apply(self, sample: dict, params: AugmentParams) -> dict:
        """Apply ``params`` (from :meth:`sample_params`) to ``sample``."""
        out = dict(sample)
        left = torch.as_tensor(sample["left"]).float()
        right = torch.as_tensor(sample["right"]).float()
        disp = torch.as_tensor(sample["disp"]).float()
        valid = torch.as_tensor(sample["valid"]).bool()
        nocc = None if sample.get("nocc") is None else torch.as_tensor(sample["nocc"]).bool()
        edge = None if sample.get("edge") is None else torch.as_tensor(sample["edge"]).float()
        ht, wd = left.shape[-2:]

        # photometric (symmetric: statistics over the pair)
        if params.photo_left is not None:
            if params.photo_left is params.photo_right:
                pair = _apply_photo(torch.cat([left, right], dim=-2), params.photo_left)
                left, right = pair[..., :ht, :], pair[..., ht:, :]
            else:
                left = _apply_photo(left, params.photo_left)
                right = _apply_photo(right, params.photo_right)
        if params.erase_boxes:
            right = right.clone()
            mean = right.reshape(3, -1).mean(dim=1)[:, None, None]
            for y0, x0, dy, dx in params.erase_boxes:
                right[:, y0 : y0 + dy, x0 : x0 + dx] = mean

        if params.out_size is not None:
            size = params.out_size
            left = _resize_bilinear(left, size)
            right = _resize_bilinear(right, size)
            disp, valid, nocc = self._resize_gt(disp, valid, nocc, size, size[1] / wd)
            if edge is not None:
                edge = _resize_bilinear(edge, size).clamp(0, 1)
        if params.vflip:
            left, right, disp, valid, nocc, edge = (None if t is None else t.flip(-2)
                                                    for t in (left, right, disp, valid, nocc, edge))
        ch, cw = self.crop_size
        y0, x0, y1 = params.crop_y, params.crop_x, params.crop_y_right

        def crop(t, y=y0):
            return t[..., y : y + ch, x0 : x0 + cw].contiguous()

        out["left"] = crop(left)
        out["right"] = crop(right, y1)
        out["disp"] = crop(torch.where(valid, disp, torch.zeros_like(disp)))
        out["valid"] = crop(valid)
        if nocc is not None:
            out["nocc"] = crop(nocc & valid)
        if edge is not None:
            out["edge"] = crop(edge)
        return out

    def __call__(self, sample: dict, rng: Optional[np.random.Generator] = None) -> dict:
        return self.apply(sample, self.sample_params(sample["left"].shape[-2:], rng))


# the keyword arguments whose defaults SparseStereoAugmentor changes
_SPARSE_DEFAULTS = dict(spatial_prob=0.8, stretch_prob=0.0, brightness=0.3, contrast=0.3, saturation=(0.7, 1.3),
                       asymmetric_prob=0.0)


class SparseStereoAugmentor(StereoAugmentor):
    """Augmentation for sparse ground truth (KITTI, Middlebury, ETH3D, sparsified labels).

    Same parameters as :class:`StereoAugmentor`, with the upstream sparse
    defaults: ``spatial_prob=0.8``, ``stretch_prob=0``, ``brightness=contrast=0.3``,
    ``saturation=(0.7, 1.3)``, ``asymmetric_prob=0``.  The resize *moves* every valid ground-truth pixel to the
    nearest pixel of the resized grid (``x' = round((x + 0.5) * fx - 0.5)``,
    the same geometry as the bilinear image resize) with its disparity
    multiplied by ``fx``; pixels nothing lands on are invalid.
    """

    def __init__(self, *args, **options):
        super().__init__(*args, **{**_SPARSE_DEFAULTS, **options})

    def _margin(self) -> int:
        return 1 + (4 if self.yjitter else 0)

    def _resize_gt(self, disp, valid, nocc, size, fx):
        """Sparse resize: every valid sample moved (vectorised); collisions keep the largest disparity."""
        ht, wd = disp.shape[-2:]
        nh, nw = int(size[0]), int(size[1])
        fx, fy = nw / wd, nh / ht
        d = disp.reshape(-1).float()
        v = valid.reshape(-1).bool() & torch.isfinite(d)
        xt = torch.round((torch.arange(wd, dtype=torch.float32).repeat(ht) + 0.5) * fx - 0.5).long()
        yt = torch.round((torch.arange(ht, dtype=torch.float32).repeat_interleave(wd) + 0.5) * fy - 0.5).long()
        inb = v & (xt >= 0) & (xt < nw) & (yt >= 0) & (yt < nh)
        tgt = torch.where(inb, yt * nw + xt, torch.full_like(xt, nh * nw))  # dump slot at the end
        n = nh * nw + 1
        dval = torch.where(inb, d, torch.full_like(d, -float("inf")))
        best = torch.full((n,), -float("inf")).scatter_reduce(0, tgt, dval, reduce="amax", include_self=True)
        is_best = inb & (dval == best[tgt])
        src = torch.arange(d.numel())
        win = torch.full((n,), -1, dtype=torch.long).scatter_reduce(
            0, tgt, torch.where(is_best, src, torch.full_like(src, -1)), reduce="amax", include_self=True
        )[:-1]
        has = win >= 0
        widx = win.clamp(min=0)
        out_d = torch.where(has, d[widx] * fx, torch.zeros(())).reshape(1, nh, nw)
        out_n = None if nocc is None else (has & nocc.reshape(-1).bool()[widx]).reshape(1, nh, nw)
        return out_d, has.reshape(1, nh, nw), out_n
