"""Photographic, procedural and flat textures for :mod:`stepreg.data.synthetic`.

Photos are scikit-image's natural images (:mod:`skimage.data`, imported lazily), in three
disjoint sets (:data:`PHOTO_SETS`) so that a model can be tuned on textures it never trained
on; the test pair ``stereo_motorcycle`` and ``cat`` (a duplicate of ``chelsea``) are never
used. A texture maps left-image coordinates ``(x, y)`` (pixels) to RGB in 0..255.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Dict, List, Tuple

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["PHOTO_SETS", "Photo", "load_photos", "load_silhouettes", "PhotoTexture", "ProceduralTexture",
           "sample_bilinear", "FlatTexture", "random_photo_texture",
           "random_procedural_texture", "random_flat_texture"]

#: The scikit-image photos of each texture set: name -> image names.
PHOTO_SETS: Dict[str, Tuple[str, ...]] = {
    "train": ("astronaut", "coffee", "rocket", "camera", "brick", "grass", "coins", "immunohistochemistry", "page"),
    "validation": ("chelsea", "gravel", "text"),
    "target": ("retina", "moon", "hubble_deep_field", "clock", "cell"),
}
PYRAMID_LEVELS = 4


@dataclass(frozen=True)
class Photo:
    """One photo: ``levels[k]`` is ``float32 [H/2^k, W/2^k, 3]`` in 0..255 (2x2 box pyramid);
    ``mean`` its mean colour ``[3]``."""

    name: str
    levels: Tuple[np.ndarray, ...]
    grey: bool
    mean: np.ndarray


def _skimage_data(what: str = "the synthetic stereo set's photo textures need"):
    """:mod:`skimage.data`, or an ImportError saying that ``what`` scikit-image and how to install it."""
    try:
        from skimage import data as skdata
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(f"{what} scikit-image: pip install 'stepreg[data]' (or pip install scikit-image)") from exc
    return skdata


def _pyramid(img: np.ndarray) -> Tuple[np.ndarray, ...]:
    levels = [img]
    for _ in range(PYRAMID_LEVELS - 1):
        a = levels[-1]
        h, w = (a.shape[0] // 2) * 2, (a.shape[1] // 2) * 2
        if h < 16 or w < 16:
            break
        a = a[:h, :w]
        levels.append(np.ascontiguousarray(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2])))
    return tuple(levels)


@lru_cache(maxsize=None)
def _photo(name: str) -> Photo:
    img = np.asarray(getattr(_skimage_data(), name)())
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255)
    img = img.astype(np.float32)
    grey = img.ndim == 2
    img = np.repeat(img[..., None], 3, axis=-1) if grey else np.ascontiguousarray(img[..., :3])
    return Photo(name, _pyramid(img), grey, img.reshape(-1, 3).mean(axis=0))


def load_photos(which: str) -> List[Photo]:
    """The photos of set ``which`` (a key of :data:`PHOTO_SETS`), loaded once per process."""
    if which not in PHOTO_SETS:
        raise ValueError(f"photo set must be one of {tuple(PHOTO_SETS)}, got {which!r}")
    return [_photo(n) for n in PHOTO_SETS[which]]


@lru_cache(maxsize=None)
def load_silhouettes() -> Tuple[np.ndarray, ...]:
    """Shape masks ``bool [H, W]`` (True = inside): scikit-image's horse, cropped to its bounding box."""
    horse = ~np.asarray(_skimage_data().horse(), dtype=bool)  # the file is a black horse on white
    ys, xs = np.nonzero(horse)
    return (np.ascontiguousarray(horse[ys.min(): ys.max() + 1, xs.min(): xs.max() + 1]),)


def _mirror(t: np.ndarray, n: int) -> np.ndarray:
    """Reflect coordinates into ``[0, n - 1]`` (period ``2 (n - 1)``): a seamless tiling."""
    period = 2.0 * (n - 1)
    t = np.mod(t, period)
    return np.where(t > n - 1, period - t, t)


def sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples ``[N, C]`` of ``img [H, W, C]`` at column ``u`` / row ``v`` (float, any
    range: mirrored wrap-around)."""
    h, w = img.shape[:2]
    u = _mirror(u.astype(np.float32), w)
    v = _mirror(v.astype(np.float32), h)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
    fu = (u - u0).astype(np.float32)[:, None]
    fv = (v - v0).astype(np.float32)[:, None]
    flat = img.reshape(-1, img.shape[2])
    i00 = v0 * w + u0
    top = flat[i00] * (1 - fu) + flat[i00 + 1] * fu
    bot = flat[i00 + w] * (1 - fu) + flat[i00 + w + 1] * fu
    return top * (1 - fv) + bot * fv


@dataclass
class PhotoTexture:
    """``rgb(x, y) = sample(level, A @ [x, y, 1]) @ colour.T + offset``.

    ``affine`` ``[2, 3]`` maps left-image pixels to (column, row) of ``image``
    (one pyramid level of a photo); ``colour`` ``[3, 3]`` and ``offset`` ``[3]``
    act on 0..255 RGB."""

    image: np.ndarray
    affine: np.ndarray
    colour: np.ndarray
    offset: np.ndarray

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        a = self.affine
        u = a[0, 0] * x + a[0, 1] * y + a[0, 2]
        v = a[1, 0] * x + a[1, 1] * y + a[1, 2]
        return sample_bilinear(self.image, u, v) @ self.colour.T + self.offset


def random_photo_texture(rng: np.random.Generator, photos: List[Photo], scale: Tuple[float, float],
                         extent: Tuple[float, float]) -> PhotoTexture:
    """A random view of a random photo.

    ``scale``: log-uniform range of photo pixels per image pixel at full
    resolution (> 1 minifies: the pyramid level is chosen so that the step in
    the level stays within about [0.7, 1.4]); ``extent``: ``(W, H)`` of the
    region the texture will cover (for the random offset)."""
    photo = photos[int(rng.integers(len(photos)))]
    s = float(np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1]))))
    level = int(np.clip(round(math.log2(max(s, 1e-6))), 0, len(photo.levels) - 1))
    img = photo.levels[level]
    step = s / 2 ** level
    theta = rng.uniform(-np.pi, np.pi) if rng.random() < 0.5 else rng.normal(0.0, 0.15)
    aniso = float(np.exp(rng.uniform(-0.2, 0.2)))
    ct, st = math.cos(theta) * step, math.sin(theta) * step
    flip = -1.0 if rng.random() < 0.5 else 1.0
    lin = np.array([[flip * ct * aniso, -st], [flip * st * aniso, ct]], dtype=np.float32)
    h, w = img.shape[:2]
    centre = np.array([extent[0] / 2, extent[1] / 2], dtype=np.float32)
    target = np.array([rng.uniform(0, w), rng.uniform(0, h)], dtype=np.float32)
    affine = np.concatenate([lin, (target - lin @ centre)[:, None]], axis=1).astype(np.float32)
    contrast = float(rng.uniform(0.5, 1.3))
    mean = photo.mean
    if photo.grey:
        # grey photo: a random duotone (dark -> bright colour) along its luminance
        lo = rng.uniform(0, 120, size=3)
        hi = rng.uniform(130, 255, size=3)
        colour = np.outer(hi - lo, np.full(3, 1.0 / 3.0)) / 255.0 * contrast
        offset = lo + (hi - lo) * (1 - contrast) * mean.mean() / 255.0
    else:
        perm = rng.permutation(3) if rng.random() < 0.3 else np.arange(3)
        gains = rng.uniform(0.75, 1.25, size=3)
        colour = np.eye(3)[perm] * gains[:, None] * contrast
        offset = (mean[perm] * gains) * (1 - contrast)
    offset = offset + rng.uniform(-30, 30)
    return PhotoTexture(img, affine, colour.astype(np.float32), offset.astype(np.float32))


@dataclass
class ProceduralTexture:
    """``rgb(x, y) = base + contrast * t(x, y) * tint`` with ``t`` value noise or a
    sum of oriented sinusoids (roughly unit amplitude)."""

    kind: str  # "noise" | "stripes"
    params: tuple
    base: np.ndarray
    tint: np.ndarray
    contrast: float

    def field(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.kind == "noise":
            lattice, x0, y0, spacing = self.params
            gh, gw = lattice.shape[-2:]
            u = (x - x0) / spacing
            v = (y - y0) / spacing
            grid = np.stack([2.0 * u / (gw - 1) - 1.0, 2.0 * v / (gh - 1) - 1.0], axis=-1).astype(np.float32)
            val = F.grid_sample(lattice, torch.from_numpy(grid).view(1, 1, -1, 2), mode="bicubic",
                                padding_mode="border", align_corners=True)
            return val.view(-1).numpy()
        freqs, phases, amps = self.params  # freqs [K, 2] cycles/px
        arg = x[:, None] * freqs[None, :, 0] + y[:, None] * freqs[None, :, 1]
        return (np.sin(2 * np.pi * arg + phases[None, :]) * amps[None, :]).sum(axis=1).astype(np.float32)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.base[None, :] + (self.contrast * self.field(x, y))[:, None] * self.tint[None, :]


def random_procedural_texture(rng: np.random.Generator, extent: Tuple[float, float], scale: float) -> ProceduralTexture:
    """Value noise (lattice spacing ``scale`` px, three octaves) or three oriented
    sinusoids (periods 2.5-10 x ``scale``) over ``extent = (W, H)``; random colours."""
    w, h = extent
    base = rng.uniform(30, 225, size=3).astype(np.float32)
    tint = rng.uniform(0.7, 1.3, size=3).astype(np.float32)
    contrast = float(rng.uniform(25, 70))
    if rng.random() < 0.5:
        gw = int(math.ceil((w + 16) / scale)) + 2
        gh = int(math.ceil((h + 16) / scale)) + 2
        lat = torch.zeros(1, 1, gh, gw)
        for o in range(3):
            f = 2 ** o
            ch, cw = int(math.ceil(gh / f)) + 2, int(math.ceil(gw / f)) + 2
            coarse = torch.from_numpy(rng.standard_normal((1, 1, ch, cw)).astype(np.float32))
            if f > 1:
                coarse = F.interpolate(coarse, size=((ch - 1) * f + 1, (cw - 1) * f + 1), mode="bicubic",
                                       align_corners=True)
            lat += 1.25 ** o * coarse[..., :gh, :gw]
        lat = lat / lat.std().clamp(min=1e-6)
        return ProceduralTexture("noise", (lat.contiguous(), -8.0, -8.0, scale), base, tint, contrast)
    periods = 2.5 * scale * np.exp(rng.uniform(0, np.log(4.0), size=3))
    theta = rng.uniform(0, np.pi, size=3)
    freqs = (np.stack([np.cos(theta), np.sin(theta)], axis=1) / periods[:, None]).astype(np.float32)
    phases = rng.uniform(0, 2 * np.pi, size=3).astype(np.float32)
    amps = rng.uniform(0.3, 1.0, size=3)
    amps = (1.5 * amps / amps.sum()).astype(np.float32)
    return ProceduralTexture("stripes", (freqs, phases, amps), base, tint, contrast)


@dataclass
class FlatTexture:
    """A textureless surface: ``rgb(x, y) = base + (x, y) @ gradient`` (slow shading, 0..255)."""

    base: np.ndarray  # [3]
    gradient: np.ndarray  # [2] grey levels per pixel along x, y

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.base[None, :] + (self.gradient[0] * x + self.gradient[1] * y)[:, None]


def random_flat_texture(rng: np.random.Generator, extent: Tuple[float, float]) -> FlatTexture:
    """A random colour with a shading ramp of at most ~25 grey levels over ``extent = (W, H)``."""
    base = rng.uniform(30, 225, size=3).astype(np.float32)
    g = rng.uniform(-25, 25, size=2) / np.maximum(np.asarray(extent, dtype=np.float64), 1.0)
    return FlatTexture(base - g @ (np.asarray(extent) / 2), g.astype(np.float32))
