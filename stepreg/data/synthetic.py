"""Procedural rectified stereo pairs with dense, exact ground truth: :class:`SyntheticStereo` and
its three parameter sets (:data:`SOURCE_DOMAIN`, :data:`VALIDATION_DOMAIN`, :data:`TARGET_DOMAIN`).

An item of ``size = (H, W)`` is the top-left window of a scene ``scene_width`` pixels wide, drawn
here and rendered exactly by :mod:`stepreg.data.scene`; the photos need scikit-image (the ``data``
extra). The scene model: docs/programs.md; the measured statistics and costs: docs/benchmarks.md.
"""

from __future__ import annotations

import inspect
import math
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from .scene import BAR, INF_BOX, KIND, PLANE, SHAPES, SLAB, Surface, SyntheticScene, draw_shape
from .textures import (
    PHOTO_SETS,
    load_photos,
    random_flat_texture,
    random_photo_texture,
    random_procedural_texture,
)

__all__ = ["SyntheticStereo", "SyntheticScene", "SOURCE_DOMAIN", "VALIDATION_DOMAIN", "TARGET_DOMAIN"]

Range = Union[float, Sequence[float]]

# the source domain's shape mix, the default of SyntheticStereo's shape_mix
_SOURCE_SHAPE_MIX = dict(ellipse=1.0, polygon=1.0, blob=2.0, silhouette=0.5)


def _gaussian_blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of ``[C, H, W]`` (std ``sigma`` px, replicate border)."""
    if sigma <= 0.05:
        return img
    r = max(1, int(math.ceil(3 * sigma)))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float32) / sigma) ** 2)
    k = k / k.sum()
    c = img.shape[0]
    x = F.conv2d(F.pad(img[None], (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)
    return x[0]


def _range(name: str, value: Range) -> Tuple[float, float]:
    v = (float(value), float(value)) if np.isscalar(value) else (float(value[0]), float(value[1]))
    if not (0.0 <= v[0] <= v[1]) or not all(math.isfinite(t) for t in v):
        raise ValueError(f"{name} must be a number or a (lo, hi) range with 0.0 <= lo <= hi, got {value!r}")
    return v


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else float(lo)


def _count(rng: np.random.Generator, r: Tuple[float, float]) -> int:
    return int(rng.integers(int(r[0]), int(r[1]) + 1))


class SyntheticStereo(Dataset):
    """Procedural stereo dataset.

    Args:
        size: ``(H, W)`` of the items (the rendered window).
        scene_width: width in px of the virtual scene the window is cut from
            (``>= W``; default ``2 W``): disparities, sizes and texture scales
            are in its units.
        photos: photo set of the textures, ``"train"``, ``"validation"`` or
            ``"target"`` (:data:`stepreg.data.textures.PHOTO_SETS`).
        disp_frac: ``(lo, hi)`` fraction of ``scene_width`` of the objects'
            disparities (log-uniform, and above the background's).
        background_frac: ``(lo, hi)`` of the background plane's disparity.
        num_shapes, thin_structures, slabs: ``(lo, hi)`` counts per item.
        shape_mix: relative frequency of each of :data:`SHAPES`.
        shape_size: ``(lo, hi)`` object radius as a fraction of the scene
            height (``scene_width * H / W``), log-uniform.
        slant: largest tangent ``|t|`` of a surface's tilt: its plane ``d = a + b x + c y``
            has ``(b, c) = d0 t / scene_width`` (near surfaces get steeper gradients).
        fronto_prob: probability that an object is fronto-parallel.
        texture_scale: ``(lo, hi)`` photo pixels per scene pixel at
            ``scene_width`` 256 (log-uniform; scaled with the scene width).
        procedural_prob, textureless_prob: probabilities of a procedural or
            a flat texture (otherwise a photo).
        photometric: strength of the per-view gain / gamma / colour /
            illumination changes (0 = none).
        asymmetric_prob: probability that the right view gets its own extra draw.
        blur: ``(lo, hi)`` std of the Gaussian blur (px); noise: ``(lo, hi)``
            std of the sensor noise (grey levels).
        seed: base seed; item ``i`` is drawn from ``SeedSequence([seed, i])``.

    Items: ``"left"``, ``"right"`` ``[3,H,W]`` float32 in 0..255, ``"disp"``
    ``[1,H,W]`` float32 (> 0, px), ``"valid"`` ``[1,H,W]`` bool (all true),
    ``"nocc"`` ``[1,H,W]`` bool (visible in both views: there ``left(x) == right(x - disp(x))``
    exactly before the photometric stage), ``"name"``.
    """

    def __init__(
        self,
        num_samples: int = 1000,
        size: Sequence[int] = (64, 128),
        scene_width: Optional[float] = None,
        photos: str = "train",
        disp_frac: Range = (0.008, 0.25),
        background_frac: Range = (0.004, 0.05),
        num_shapes: Range = (3, 9),
        shape_mix: Optional[Mapping[str, float]] = None,
        shape_size: Range = (0.05, 0.4),
        thin_structures: Range = (0, 2),
        slabs: Range = (0, 2),
        slant: float = 1.5,
        fronto_prob: float = 0.3,
        texture_scale: Range = (1.5, 8.0),
        procedural_prob: float = 0.1,
        textureless_prob: float = 0.05,
        photometric: float = 0.1,
        asymmetric_prob: float = 0.5,
        blur: Range = (0.0, 0.8),
        noise: Range = (0.5, 2.5),
        seed: int = 0,
    ):
        if num_samples < 1:
            raise ValueError("num_samples must be >= 1")
        self.num_samples = int(num_samples)
        self.size = (int(size[0]), int(size[1]))
        if min(self.size) < 8:
            raise ValueError("size must be at least 8 x 8")
        self.scene_width = float(2 * self.size[1] if scene_width is None else scene_width)
        if not self.scene_width >= self.size[1]:
            raise ValueError(f"scene_width must be >= W = {self.size[1]}, got {scene_width}")
        if photos not in PHOTO_SETS:
            raise ValueError(f"photos must be one of {tuple(PHOTO_SETS)}, got {photos!r}")
        self.photos = photos
        self.disp_frac = _range("disp_frac", disp_frac)
        self.background_frac = _range("background_frac", background_frac)
        if not (0 < self.background_frac[0] and 0 < self.disp_frac[0] and self.disp_frac[1] < 1):
            raise ValueError("disparity fractions must lie in (0, 1)")
        self.num_shapes = _range("num_shapes", num_shapes)
        self.thin_structures = _range("thin_structures", thin_structures)
        self.slabs = _range("slabs", slabs)
        mix = dict(_SOURCE_SHAPE_MIX if shape_mix is None else shape_mix)
        if set(mix) - set(SHAPES) or any(v < 0 for v in mix.values()) or sum(mix.values()) <= 0:
            raise ValueError(f"shape_mix must map some of {SHAPES} to weights >= 0 (not all 0), got {mix!r}")
        self.shape_mix = {k: float(mix.get(k, 0.0)) for k in SHAPES}
        self.shape_size = _range("shape_size", shape_size)
        if not 0 < self.shape_size[0]:
            raise ValueError("shape_size must be > 0")
        self.slant = float(slant)
        if not 0 <= self.slant <= 10:
            raise ValueError("slant must be in [0, 10]")
        self.fronto_prob = float(fronto_prob)
        self.texture_scale = _range("texture_scale", texture_scale)
        if not 0 < self.texture_scale[0]:
            raise ValueError("texture_scale must be > 0")
        self.procedural_prob = float(procedural_prob)
        self.textureless_prob = float(textureless_prob)
        if not (0 <= self.procedural_prob and 0 <= self.textureless_prob
                and self.procedural_prob + self.textureless_prob <= 1):
            raise ValueError("procedural_prob and textureless_prob must be >= 0 and sum to at most 1")
        self.photometric = float(photometric)
        self.asymmetric_prob = float(asymmetric_prob)
        self.blur = _range("blur", blur)
        self.noise = _range("noise", noise)
        self.seed = int(seed)

    @classmethod
    def _domain(cls, params: Mapping[str, object], num_samples: int, size, seed: int, overrides: dict):
        p = dict(params)
        if size is not None:
            size = (int(size[0]), int(size[1]))
            p["scene_width"] = float(p["scene_width"]) * size[1] / p["size"][1]
            p["size"] = size
        p.update(overrides)
        return cls(num_samples=num_samples, seed=seed, **p)

    @classmethod
    def source_domain(cls, num_samples: int = 1000, size=None, seed: int = 0, **overrides) -> "SyntheticStereo":
        """Training parameter set :data:`SOURCE_DOMAIN` (scene width scaled by ``W / 128``)."""
        return cls._domain(SOURCE_DOMAIN, num_samples, size, seed, overrides)

    @classmethod
    def validation_domain(cls, num_samples: int = 1000, size=None, seed: int = 2, **overrides) -> "SyntheticStereo":
        """:data:`VALIDATION_DOMAIN`: the source statistics on held-out photos (tune on this)."""
        return cls._domain(VALIDATION_DOMAIN, num_samples, size, seed, overrides)

    @classmethod
    def target_domain(cls, num_samples: int = 1000, size=None, seed: int = 1, **overrides) -> "SyntheticStereo":
        """Shifted parameter set :data:`TARGET_DOMAIN` (other photos, shapes, stronger photometric shift)."""
        return cls._domain(TARGET_DOMAIN, num_samples, size, seed, overrides)

    def __len__(self) -> int:
        return self.num_samples

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))

    def _plane(self, rng, d0: float, centre, half_ext, slant: float, min_frac: float = 0.4):
        """Plane with disparity ``d0`` at ``centre`` and tilt tangent ``|t| <= slant``; the
        disparity over the box ``centre +- half_ext`` stays within ``[min_frac, 2] * d0``
        and ``|b| <= 0.5``."""
        f = self.scene_width
        r, phi = slant * math.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        b, c = d0 * r * math.cos(phi) / f, d0 * r * math.sin(phi) / f
        span = abs(b) * half_ext[0] + abs(c) * half_ext[1]  # largest deviation from d0 over the box
        k = min(1.0, (1.0 - min_frac) * d0 / span if span > 0 else 1.0, 0.5 / abs(b) if b else 1.0)
        b, c = b * k, c * k
        return float(d0 - b * centre[0] - c * centre[1]), float(b), float(c)

    def _texture(self, rng, extent, photos):
        u = rng.random()
        if u < self.textureless_prob:
            return random_flat_texture(rng, extent)
        unit = self.scene_width / 256.0
        if u < self.textureless_prob + self.procedural_prob:
            return random_procedural_texture(rng, extent, scale=float(rng.uniform(2.0, 8.0)) * unit)
        lo, hi = self.texture_scale
        return random_photo_texture(rng, photos, (lo / unit, hi / unit), extent)

    def scene(self, index: int) -> SyntheticScene:
        """The scene of item ``index`` (also gives access to exact sub-pixel rendering)."""
        return self._scene(self._rng(index))

    def _scene(self, rng) -> SyntheticScene:
        h, w = self.size
        ws = self.scene_width
        hs = ws * h / w
        unit = ws / 256.0
        photos = load_photos(self.photos) if self.procedural_prob + self.textureless_prob < 1 else []
        dmax = self.disp_frac[1] * ws
        extent = (w + dmax, float(h))
        surfaces = []
        # background: covers the left window and everything the right window sees
        f_bg = _log_uniform(rng, *self.background_frac)
        half = ((w + dmax) / 2, h / 2)
        plane = self._plane(rng, f_bg * ws, half, half, 0.5 * self.slant, min_frac=0.5)
        surfaces.append(Surface(PLANE, plane, (), INF_BOX, self._texture(rng, extent, photos)))
        lo_obj = max(self.disp_frac[0], 1.1 * f_bg)
        hi_obj = max(self.disp_frac[1], 1.2 * lo_obj)
        for _ in range(_count(rng, self.slabs)):
            # a large planar surface (wall, table top) bounded by one straight line
            d0 = _log_uniform(rng, lo_obj, math.sqrt(lo_obj * hi_obj))  # the far half (in log) of the objects' range
            phi = rng.uniform(0, 2 * np.pi)
            nx, ny = math.cos(phi), math.sin(phi)
            px, py = rng.uniform(0, w + d0 * ws), rng.uniform(0, h)
            plane = self._plane(rng, d0 * ws, (px, py), half, self.slant, min_frac=0.5)
            surfaces.append(Surface(SLAB, plane, (nx, ny, nx * px + ny * py), INF_BOX,
                                     self._texture(rng, extent, photos)))
        names = [k for k in SHAPES if self.shape_mix[k] > 0]
        weights = np.array([self.shape_mix[k] for k in names])
        n_obj = _count(rng, self.num_shapes)
        kinds = [KIND[names[i]] for i in rng.choice(len(names), size=n_obj, p=weights / weights.sum())]
        kinds += [BAR] * _count(rng, self.thin_structures)
        for kind in kinds:
            d0 = _log_uniform(rng, lo_obj, hi_obj) * ws
            if kind == BAR:
                half_len = rng.uniform(0.2, 0.6) * hs
                half_wid = rng.uniform(0.75, 2.0) * unit
                t = rng.uniform(0, np.pi)
                cx, cy = rng.uniform(-0.2 * w, 1.2 * w + d0), rng.uniform(0, h)
                geo = (cx, cy, half_len, half_wid, math.cos(t), math.sin(t))
                ex = abs(math.cos(t)) * half_len + abs(math.sin(t)) * half_wid
                ey = abs(math.sin(t)) * half_len + abs(math.cos(t)) * half_wid
            else:
                r = _log_uniform(rng, self.shape_size[0] * hs, self.shape_size[1] * hs)
                cx, cy = rng.uniform(-0.5 * r, w + d0 + 0.5 * r), rng.uniform(-0.5 * r, h + 0.5 * r)
                geo, (ex, ey) = draw_shape(rng, kind, cx, cy, r)
            slant = 0.0 if rng.random() < self.fronto_prob else self.slant
            plane = self._plane(rng, d0, (cx, cy), (ex, ey), slant)
            surfaces.append(Surface(kind, plane, geo, (cx - ex - 1, cx + ex + 1, cy - ey - 1, cy + ey + 1),
                                     self._texture(rng, (2 * ex + 2, 2 * ey + 2), photos)))
        return SyntheticScene(surfaces, (h, w))

    def _photo_params(self, rng) -> Dict[str, np.ndarray]:
        k = self.photometric
        return dict(gain=rng.uniform(-k, k) + rng.uniform(-0.5 * k, 0.5 * k, size=3), gamma=rng.uniform(-k, k),
                    ramp=rng.uniform(-k, k, size=2), shift=rng.uniform(-20 * k, 20 * k))

    def _apply_photometric(self, img: torch.Tensor, p: Dict[str, np.ndarray]) -> torch.Tensor:
        """``[3, H, W]`` 0..255 -> gain * illumination ramp * 255 (img / 255) ** gamma + shift."""
        h, w = img.shape[-2:]
        gy = torch.linspace(-0.5, 0.5, h).view(1, h, 1)
        gx = torch.linspace(-0.5, 0.5, w).view(1, 1, w)
        gain = torch.from_numpy(np.exp(p["gain"]).astype(np.float32)).view(3, 1, 1)
        ramp = 1.0 + float(p["ramp"][0]) * gx + float(p["ramp"][1]) * gy
        out = 255.0 * (img / 255.0).clamp(min=0) ** float(np.exp(p["gamma"]))
        return out * gain * ramp + float(p["shift"])

    def _finish(self, left: torch.Tensor, right: torch.Tensor, rng) -> Tuple[torch.Tensor, torch.Tensor]:
        """Photometric changes, blur and noise of both views."""
        sigma = sigma_right = rng.uniform(*self.blur)
        if self.photometric > 0:
            shared = own = self._photo_params(rng)
            if rng.random() < self.asymmetric_prob:  # the right view gets its own extra draw
                extra = self._photo_params(rng)
                own = {k: shared[k] + 0.5 * extra[k] for k in shared}
                sigma_right = sigma * float(np.exp(rng.uniform(-0.25, 0.25)))
            left, right = self._apply_photometric(left, shared), self._apply_photometric(right, own)
        left, right = _gaussian_blur(left, sigma), _gaussian_blur(right, sigma_right)
        noise = rng.uniform(*self.noise)
        if noise > 0:
            n = rng.standard_normal((2, 3, *self.size), dtype=np.float32) * np.float32(noise)
            left = left + torch.from_numpy(n[0])
            right = right + torch.from_numpy(n[1])
        return left.clamp(0, 255), right.clamp(0, 255)

    def __getitem__(self, index: int) -> dict:
        if not -self.num_samples <= index < self.num_samples:
            raise IndexError(index)
        index = index % self.num_samples
        rng = self._rng(index)
        r = self._scene(rng).render()
        left = torch.from_numpy(r["left"]).permute(2, 0, 1).contiguous()
        right = torch.from_numpy(r["right"]).permute(2, 0, 1).contiguous()
        left, right = self._finish(left, right, rng)
        return {
            "left": left,
            "right": right,
            "disp": torch.from_numpy(r["disp"])[None],
            "valid": torch.ones(1, *self.size, dtype=torch.bool),
            "nocc": torch.from_numpy(r["nocc"])[None],
            "name": f"synthetic/{index:06d}",
        }


#: The training domain's parameters, at the reference window 64 x 128 (scene width 256): the
#: defaults of :class:`SyntheticStereo`.
SOURCE_DOMAIN: Dict[str, object] = dict(
    {k: p.default for k, p in inspect.signature(SyntheticStereo).parameters.items()
     if k not in ("num_samples", "seed")},
    scene_width=256.0,
    shape_mix=_SOURCE_SHAPE_MIX,
)
#: The source domain with the validation photos.
VALIDATION_DOMAIN: Dict[str, object] = dict(SOURCE_DOMAIN, photos="validation")
#: The designed target domain (cross-domain tests): the source domain with other photos and nuisances.
TARGET_DOMAIN: Dict[str, object] = dict(
    SOURCE_DOMAIN,
    photos="target",
    disp_frac=(0.005, 0.3),
    background_frac=(0.003, 0.08),
    num_shapes=(4, 10),
    shape_mix=dict(ellipse=1.0, polygon=2.0, blob=0.0, silhouette=0.0),
    thin_structures=(2, 4),
    slabs=(0, 1),
    slant=2.5,
    procedural_prob=0.45,
    textureless_prob=0.2,
    photometric=0.25,
    asymmetric_prob=0.8,
    blur=(0.3, 1.5),
    noise=(1.5, 5.0),
)
