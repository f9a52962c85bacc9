"""Procedural rectified stereo pairs with dense, exact ground truth.

A scene is a stack of planar surfaces seen by a rectified camera pair:

* a slanted background plane that covers everything, and
* ``num_shapes`` foreground shapes (rotated ellipses and star-shaped
  polygons) plus ``thin_structures`` thin bars (1.5-4 px wide), each on its
  own slanted plane at a larger disparity.

Every surface ``s`` carries a planar disparity ``d_s(x, y) = a + b x + c y``
(left-image coordinates, ``|b|, |c| <= slant``) and a smooth procedural
texture ``T_s(x, y)`` attached to its left-image coordinates: bicubic
multi-octave value noise or a sum of oriented sinusoids, or a constant colour
(textureless, with probability ``textureless_prob``).

Rendering is exact, per pixel and per view:

* left view at ``(x, y)``: among the surfaces whose shape contains
  ``(x, y)``, the one with the largest disparity (the nearest) is visible;
  ``left(x, y) = T_s(x, y)``, ``disp(x, y) = d_s(x, y)``;
* right view at ``(x_r, y)``: for each surface the left coordinate that
  projects there is ``x_l = (x_r + a + c y) / (1 - b)`` (the inverse of
  ``x_r = x_l - d_s(x_l, y)``); among the surfaces containing ``(x_l, y)``
  the nearest wins, and ``right(x_r, y) = T_s(x_l, y)``.

Hence ``left(x) == right(x - disp(x))`` holds exactly (as a function of the
continuous right-image coordinate; :meth:`SyntheticScene.sample_right`
evaluates it) wherever the point is visible in both views.  ``nocc`` marks
those pixels: the surface seen by the right camera at ``x - disp(x)`` is the
same surface, and ``x - disp(x)`` lies inside the right image.  ``valid`` is
all true.  Sensor noise (Gaussian, std ``noise`` in grey levels) and a
Gaussian blur (std ``blur`` px) are applied to both views *after* rendering.

Items are deterministic per ``(seed, index)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

__all__ = ["SyntheticStereo", "SyntheticScene", "SOURCE_DOMAIN", "TARGET_DOMAIN"]

# Parameter sets for domain-shift experiments, defined at the reference size
# 64 x 128; ``SyntheticStereo.source_domain`` / ``target_domain`` scale the
# disparity range with the image width (``W / 128``).
SOURCE_DOMAIN = dict(
    size=(64, 128),
    disp_range=(6.0, 80.0),
    num_shapes=5,
    thin_structures=1,
    slant=0.15,
    texture_kind="noise",
    texture_scale=4.0,
    texture_octaves=3,
    texture_contrast=0.45,
    color_range=(40.0, 215.0),
    textureless_prob=0.05,
    noise=1.0,
    blur=0.0,
)
TARGET_DOMAIN = dict(
    size=(64, 128),
    disp_range=(2.0, 96.0),
    num_shapes=7,
    thin_structures=3,
    slant=0.25,
    texture_kind="mixed",
    texture_scale=7.0,
    texture_octaves=2,
    texture_contrast=0.25,
    color_range=(15.0, 170.0),
    textureless_prob=0.3,
    noise=2.5,
    blur=0.7,
)

_ELLIPSE, _POLYGON, _BAR, _PLANE = 0, 1, 2, 3


@dataclass
class _Surface:
    kind: int
    plane: Tuple[float, float, float]  # a, b, c of d = a + b*x + c*y
    shape: tuple  # kind-specific geometry
    bbox: Tuple[float, float, float, float]  # x_lo, x_hi, y_lo, y_hi (left coordinates)
    base: np.ndarray  # (3,) base colour
    tint: np.ndarray  # (3,) per-channel texture gain
    contrast: float  # texture amplitude in grey levels (0 = textureless)
    texture: tuple  # ("noise", lattice [1,1,gh,gw] tensor, x0, y0, spacing) | ("stripes", freqs, phases, amps)


class SyntheticScene:
    """One procedural scene; evaluates both views at arbitrary coordinates."""

    def __init__(self, surfaces, size):
        self.surfaces = surfaces
        self.size = tuple(size)

    # --------------------------------------------------------------- geometry
    @staticmethod
    def _covers(s: _Surface, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if s.kind == _PLANE:
            return np.ones(x.shape, dtype=bool)
        if s.kind == _ELLIPSE:
            cx, cy, ra, rb, ct, st = s.shape
            dx, dy = x - cx, y - cy
            u = (dx * ct + dy * st) / ra
            v = (dy * ct - dx * st) / rb
            return u * u + v * v <= 1.0
        if s.kind == _BAR:
            cx, cy, half_len, half_wid, ct, st = s.shape
            dx, dy = x - cx, y - cy
            along = dx * ct + dy * st
            across = dy * ct - dx * st
            return (np.abs(along) <= half_len) & (np.abs(across) <= half_wid)
        # star-shaped polygon around its centre, vertices counter-clockwise
        cx, cy, angles, vx, vy = s.shape
        dx, dy = x - cx, y - cy
        phi = np.arctan2(dy, dx) % (2 * np.pi)
        k = (np.searchsorted(angles, phi, side="right") - 1) % len(angles)
        k1 = (k + 1) % len(angles)
        ex, ey = vx[k1] - vx[k], vy[k1] - vy[k]
        cross = ex * (dy - vy[k]) - ey * (dx - vx[k])
        return cross >= 0

    def composite(self, x: np.ndarray, y: np.ndarray, view: str = "left"):
        """Visible surface at ``(x, y)`` of ``view``.

        Returns ``(surface_id, disparity, x_left)``: the index of the visible
        surface, its disparity there, and the left-image x coordinate of the
        surface point (``== x`` for the left view).
        """
        x = np.asarray(x, dtype=np.float32)
        y = np.broadcast_to(np.asarray(y, dtype=np.float32), x.shape)
        shape = x.shape
        xf, yf = x.reshape(-1), y.reshape(-1)
        best_d = np.full(xf.shape, -np.inf, dtype=np.float32)
        best_id = np.full(xf.shape, -1, dtype=np.int64)
        best_xl = xf.copy()
        for i, s in enumerate(self.surfaces):
            a, b, c = (np.float32(v) for v in s.plane)
            inv = np.float32(1.0 / (1.0 - float(s.plane[1])))
            if s.kind == _PLANE:
                idx = None
                xs, ys = xf, yf
            else:
                # cheap bounding-box pre-test (in left coordinates) before the exact one
                x_lo, x_hi, y_lo, y_hi = s.bbox
                cand = (yf >= y_lo) & (yf <= y_hi)
                if view == "left":
                    cand &= (xf >= x_lo) & (xf <= x_hi)
                else:
                    t = xf + c * yf + a  # = (1 - b) * x_left
                    cand &= (t >= (1 - b) * x_lo) & (t <= (1 - b) * x_hi)
                idx = np.flatnonzero(cand)
                if idx.size == 0:
                    continue
                xs, ys = xf[idx], yf[idx]
            xl = xs if view == "left" else ((xs + a + c * ys) * inv).astype(np.float32)
            d = (a + b * xl + c * ys).astype(np.float32)
            upd = d > (best_d if idx is None else best_d[idx])
            if s.kind != _PLANE:
                upd &= self._covers(s, xl, ys)
            sel = np.flatnonzero(upd) if idx is None else idx[upd]
            best_d[sel] = d[upd]
            best_id[sel] = i
            if view != "left":
                best_xl[sel] = xl[upd]
        return best_id.reshape(shape), best_d.reshape(shape), best_xl.reshape(shape)

    # ---------------------------------------------------------------- texture
    def shade(self, sid: np.ndarray, xl: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Colour ``[..., 3]`` of surface ``sid`` at left coordinates ``(xl, y)``."""
        sid = np.asarray(sid)
        xl = np.asarray(xl, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        flat_id, fx, fy = sid.reshape(-1), xl.reshape(-1), np.broadcast_to(y, xl.shape).reshape(-1)
        out = np.zeros((flat_id.size, 3), dtype=np.float32)
        for i, s in enumerate(self.surfaces):
            sel = np.nonzero(flat_id == i)[0]
            if sel.size == 0:
                continue
            col = np.broadcast_to(s.base, (sel.size, 3)).astype(np.float32)
            if s.contrast > 0:
                t = _eval_texture(s.texture, fx[sel], fy[sel])
                col = col + (s.contrast * t)[:, None] * s.tint[None, :]
            out[sel] = col
        return np.clip(out, 0.0, 255.0).reshape(*sid.shape, 3)

    def sample_right(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Right view at (possibly fractional) coordinates, before noise/blur: ``[..., 3]``."""
        sid, _, xl = self.composite(x, y, "right")
        return self.shade(sid, xl, y)

    def render(self):
        """Render both views; returns numpy ``left, right [H,W,3]``, ``disp, nocc, sid [H,W]``."""
        h, w = self.size
        ys, xs = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
        sid_l, disp, _ = self.composite(xs, ys, "left")
        left = self.shade(sid_l, xs, ys)
        sid_r, _, xl_r = self.composite(xs, ys, "right")
        right = self.shade(sid_r, xl_r, ys)
        xr = xs - disp
        sid_m, _, _ = self.composite(xr, ys, "right")
        nocc = (sid_m == sid_l) & (xr >= 0) & (xr <= w - 1)
        return dict(left=left, right=right, disp=disp, nocc=nocc, sid=sid_l)


def _eval_texture(tex, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    if tex[0] == "noise":
        _, lattice, x0, y0, spacing = tex
        gh, gw = lattice.shape[-2:]
        u = (x - x0) / spacing
        v = (y - y0) / spacing
        grid = np.stack([2.0 * u / (gw - 1) - 1.0, 2.0 * v / (gh - 1) - 1.0], axis=-1).astype(np.float32)
        g = torch.from_numpy(grid).view(1, 1, -1, 2)
        val = F.grid_sample(lattice, g, mode="bicubic", padding_mode="border", align_corners=True)
        return val.view(-1).numpy()
    _, freqs, phases, amps = tex  # freqs [K,2] cycles/px
    arg = x[:, None] * freqs[None, :, 0] + y[:, None] * freqs[None, :, 1]
    return (np.sin(2 * np.pi * arg + phases[None, :]) * amps[None, :]).sum(axis=1).astype(np.float32)


def _gaussian_blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    if sigma <= 0:
        return img
    r = max(1, int(math.ceil(3 * sigma)))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float32) / sigma) ** 2)
    k = k / k.sum()
    c = img.shape[0]
    x = img[None]
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)
    return x[0]


class SyntheticStereo(Dataset):
    """Procedural stereo dataset (see the module docstring for the scene model).

    Args:
        num_samples: length of the dataset.
        size: ``(H, W)``.
        disp_range: ``(min, max)`` disparity in pixels (``min > 0``).  The
            background plane lives in the lower ~45 % of the range,
            foreground shapes in the upper ~75 %.
        num_shapes: foreground ellipses/polygons per scene.
        thin_structures: thin bars (1.5-4 px wide) per scene.
        slant: maximal disparity gradient ``|dd/dx|, |dd/dy|`` of a plane (< 1).
        texture_kind: ``"noise"`` (bicubic multi-octave value noise),
            ``"stripes"`` (sum of 3 oriented sinusoids) or ``"mixed"``
            (either, per surface).
        texture_scale: finest texture wavelength scale in px (lattice spacing
            of the noise; the shortest stripe period is ``2.5 *`` this).
        texture_octaves: octaves of the value noise.
        texture_contrast: texture amplitude as a fraction of 128 grey levels
            (each surface draws its own in ``[0.5, 1] *`` this).
        color_range: range of the surfaces' base grey level per channel.
        textureless_prob: probability that a surface is a flat colour.
        noise: std of the additive Gaussian sensor noise (grey levels).
        blur: std of the Gaussian blur in px (0 = none).
        seed: base seed; item ``i`` is drawn from ``SeedSequence([seed, i])``.
        augment: optional augmentor callable applied to each item.

    Items: ``"left"``, ``"right"`` ``[3,H,W]`` float32 in 0..255, ``"disp"``
    ``[1,H,W]`` float32 (> 0), ``"valid"`` ``[1,H,W]`` bool (all true),
    ``"nocc"`` ``[1,H,W]`` bool (visible in both views), ``"name"``.
    """

    def __init__(
        self,
        num_samples: int = 1000,
        size: Sequence[int] = (64, 128),
        disp_range: Sequence[float] = (6.0, 80.0),
        num_shapes: int = 5,
        thin_structures: int = 1,
        slant: float = 0.15,
        texture_kind: str = "noise",
        texture_scale: float = 4.0,
        texture_octaves: int = 3,
        texture_contrast: float = 0.45,
        color_range: Sequence[float] = (40.0, 215.0),
        textureless_prob: float = 0.05,
        noise: float = 1.0,
        blur: float = 0.0,
        seed: int = 0,
        augment: Optional[Callable] = None,
    ):
        if num_samples < 1:
            raise ValueError("num_samples must be >= 1")
        self.num_samples = int(num_samples)
        self.size = (int(size[0]), int(size[1]))
        if min(self.size) < 8:
            raise ValueError("size must be at least 8 x 8")
        self.disp_range = (float(disp_range[0]), float(disp_range[1]))
        if not 0 < self.disp_range[0] < self.disp_range[1]:
            raise ValueError("disp_range must satisfy 0 < min < max")
        if not 0 <= slant < 0.9:
            raise ValueError("slant must be in [0, 0.9)")
        if texture_kind not in ("noise", "stripes", "mixed"):
            raise ValueError("texture_kind must be 'noise', 'stripes' or 'mixed'")
        if texture_scale < 1:
            raise ValueError("texture_scale must be >= 1 px")
        self.num_shapes = int(num_shapes)
        self.thin_structures = int(thin_structures)
        self.slant = float(slant)
        self.texture_kind = texture_kind
        self.texture_scale = float(texture_scale)
        self.texture_octaves = max(1, int(texture_octaves))
        self.texture_contrast = float(texture_contrast)
        self.color_range = (float(color_range[0]), float(color_range[1]))
        self.textureless_prob = float(textureless_prob)
        self.noise = float(noise)
        self.blur = float(blur)
        self.seed = int(seed)
        self.augment = augment

    # ----------------------------------------------------------- parameter sets
    @classmethod
    def _domain(cls, params: dict, num_samples: int, size, seed: int, overrides: dict):
        p = dict(params)
        if size is not None:
            size = (int(size[0]), int(size[1]))
            f = size[1] / p["size"][1]
            p["disp_range"] = (p["disp_range"][0] * f, p["disp_range"][1] * f)
            p["size"] = size
        p.update(overrides)
        return cls(num_samples=num_samples, seed=seed, **p)

    @classmethod
    def source_domain(cls, num_samples: int = 1000, size=None, seed: int = 0, **overrides) -> "SyntheticStereo":
        """"Source" parameter set :data:`SOURCE_DOMAIN` (disparity range scaled by ``W/128``)."""
        return cls._domain(SOURCE_DOMAIN, num_samples, size, seed, overrides)

    @classmethod
    def target_domain(cls, num_samples: int = 1000, size=None, seed: int = 1, **overrides) -> "SyntheticStereo":
        """"Target" parameter set :data:`TARGET_DOMAIN` (disparity range scaled by ``W/128``)."""
        return cls._domain(TARGET_DOMAIN, num_samples, size, seed, overrides)

    def __len__(self) -> int:
        return self.num_samples

    # ------------------------------------------------------------ scene model
    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))

    def _plane(self, rng, lo, hi, x_ext, y_ext, centre):
        """Random plane with values in [lo, hi] over the box x_ext x y_ext."""
        b, c = rng.uniform(-self.slant, self.slant, size=2)
        xs = np.array([x_ext[0], x_ext[1], x_ext[0], x_ext[1]])
        ys = np.array([y_ext[0], y_ext[0], y_ext[1], y_ext[1]])
        rel = b * (xs - centre[0]) + c * (ys - centre[1])
        span = rel.max() - rel.min()
        if span > 0.8 * (hi - lo):
            k = 0.8 * (hi - lo) / span
            b, c, rel = b * k, c * k, rel * k
        d0 = rng.uniform(lo - rel.min(), hi - rel.max())
        a = d0 - b * centre[0] - c * centre[1]
        return float(a), float(b), float(c)

    def _texture(self, rng, h, w, dmax):
        kind = self.texture_kind
        if kind == "mixed":
            kind = "noise" if rng.random() < 0.5 else "stripes"
        sp = self.texture_scale
        if kind == "noise":
            x0, y0 = -8.0, -8.0
            gw = int(math.ceil((w + dmax + 16) / sp)) + 2
            gh = int(math.ceil((h + 16) / sp)) + 2
            lat = torch.zeros(1, 1, gh, gw)
            amp = 1.0
            for o in range(self.texture_octaves):
                f = 2**o
                ch, cw = int(math.ceil(gh / f)) + 2, int(math.ceil(gw / f)) + 2
                coarse = torch.from_numpy(rng.standard_normal((1, 1, ch, cw)).astype(np.float32))
                if f > 1:
                    coarse = F.interpolate(coarse, size=((ch - 1) * f + 1, (cw - 1) * f + 1), mode="bicubic", align_corners=True)
                lat += amp * coarse[..., :gh, :gw]
                amp *= 1.25  # coarser octaves slightly stronger
            lat = lat / lat.std().clamp(min=1e-6) * 0.6
            return ("noise", lat.contiguous(), x0, y0, sp)
        k = 3
        periods = 2.5 * sp * np.exp(rng.uniform(0, np.log(4.0), size=k))
        theta = rng.uniform(0, np.pi, size=k)
        freqs = np.stack([np.cos(theta), np.sin(theta)], axis=1) / periods[:, None]
        phases = rng.uniform(0, 2 * np.pi, size=k)
        amps = rng.uniform(0.3, 1.0, size=k)
        amps = amps / amps.sum()
        return ("stripes", freqs.astype(np.float32), phases.astype(np.float32), amps.astype(np.float32))

    def _appearance(self, rng, h, w, dmax):
        lo, hi = self.color_range
        grey = rng.uniform(lo, hi)
        base = np.clip(grey + rng.uniform(-0.25, 0.25, size=3) * (hi - lo), 0, 255).astype(np.float32)
        tint = rng.uniform(0.8, 1.2, size=3).astype(np.float32)
        textured = rng.random() >= self.textureless_prob
        contrast = float(128.0 * self.texture_contrast * rng.uniform(0.5, 1.0)) if textured else 0.0
        tex = self._texture(rng, h, w, dmax) if textured else None
        return base, tint, contrast, tex

    def scene(self, index: int) -> SyntheticScene:
        """The scene of item ``index`` (also gives access to exact sub-pixel rendering)."""
        rng = self._rng(index)
        return self._scene(rng)

    def _scene(self, rng) -> SyntheticScene:
        h, w = self.size
        dmin, dmax = self.disp_range
        span = dmax - dmin
        surfaces = []
        # background: covers the left image and everything the right view can see
        plane = self._plane(rng, dmin, dmin + 0.45 * span, (0.0, w - 1 + dmax), (0.0, h - 1.0), (w / 2, h / 2))
        surfaces.append(_Surface(_PLANE, plane, (), (-np.inf, np.inf, -np.inf, np.inf), *self._appearance(rng, h, w, dmax)))
        m = min(h, w)
        kinds = [(_ELLIPSE if rng.random() < 0.5 else _POLYGON) for _ in range(self.num_shapes)]
        kinds += [_BAR] * self.thin_structures
        for kind in kinds:
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            if kind == _ELLIPSE:
                ra, rb = rng.uniform(0.08, 0.3, size=2) * m
                t = rng.uniform(0, np.pi)
                shape = (cx, cy, ra, rb, math.cos(t), math.sin(t))
                rad = ex = ey = max(ra, rb)
            elif kind == _POLYGON:
                n = int(rng.integers(3, 8))
                r0 = rng.uniform(0.1, 0.32) * m
                # jittered, evenly spread vertex angles: gaps stay below pi, so
                # the polygon is star-shaped around its centre
                a0 = rng.uniform(0, 2 * np.pi)
                ang = np.sort((a0 + np.arange(n) * 2 * np.pi / n + rng.uniform(-0.3, 0.3, n) * np.pi / n) % (2 * np.pi))
                radii = r0 * rng.uniform(0.55, 1.0, size=n)
                vx, vy = radii * np.cos(ang), radii * np.sin(ang)
                shape = (cx, cy, ang, vx, vy)
                rad = ex = ey = r0
            else:
                half_len = rng.uniform(0.25, 0.6) * max(h, w)
                half_wid = rng.uniform(0.75, 2.0)
                t = rng.uniform(0, np.pi)
                shape = (cx, cy, half_len, half_wid, math.cos(t), math.sin(t))
                rad = half_len + half_wid
                ex = abs(math.cos(t)) * half_len + abs(math.sin(t)) * half_wid
                ey = abs(math.sin(t)) * half_len + abs(math.cos(t)) * half_wid
            plane = self._plane(
                rng, dmin + 0.25 * span, dmax, (cx - rad, cx + rad), (cy - rad, cy + rad), (cx, cy)
            )
            surfaces.append(_Surface(kind, plane, shape, (cx - ex - 1, cx + ex + 1, cy - ey - 1, cy + ey + 1), *self._appearance(rng, h, w, dmax)))
        return SyntheticScene(surfaces, (h, w))

    # ------------------------------------------------------------------ items
    def __getitem__(self, index: int) -> dict:
        if not -self.num_samples <= index < self.num_samples:
            raise IndexError(index)
        index = index % self.num_samples
        rng = self._rng(index)
        scene = self._scene(rng)
        r = scene.render()
        left = torch.from_numpy(r["left"]).permute(2, 0, 1).contiguous()
        right = torch.from_numpy(r["right"]).permute(2, 0, 1).contiguous()
        if self.blur > 0:
            left, right = _gaussian_blur(left, self.blur), _gaussian_blur(right, self.blur)
        if self.noise > 0:
            h, w = self.size
            n = rng.standard_normal((2, 3, h, w), dtype=np.float32) * np.float32(self.noise)
            left = left + torch.from_numpy(n[0])
            right = right + torch.from_numpy(n[1])
        sample = {
            "left": left.clamp(0, 255),
            "right": right.clamp(0, 255),
            "disp": torch.from_numpy(r["disp"])[None],
            "valid": torch.ones(1, *self.size, dtype=torch.bool),
            "nocc": torch.from_numpy(r["nocc"])[None],
            "name": f"synthetic/{index:06d}",
        }
        if self.augment is not None:
            sample = self.augment(sample)
        return sample
