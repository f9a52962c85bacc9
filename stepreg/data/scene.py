"""Scenes of planar surfaces (:class:`Surface`, disparity planes ``d = a + b x + c y`` in left-image
coordinates), rendered exactly in both views of a rectified pair: the nearest surface wins at every
point of either view, and the right camera's ``x_r`` maps back to ``x_l = (x_r + a + c y) / (1 - b)``,
so ``left(x) == right(x - disp(x))`` wherever a point is visible in both. :mod:`stepreg.data.synthetic`
draws the scenes; this module only evaluates them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Tuple

import numpy as np

from .textures import load_silhouettes

__all__ = ["SyntheticScene", "Surface", "SHAPES", "KIND", "covers", "draw_shape",
           "PLANE", "ELLIPSE", "POLYGON", "BLOB", "MASK", "BAR", "SLAB", "INF_BOX"]

#: The object kinds a shape mix may name.
SHAPES = ("ellipse", "polygon", "blob", "silhouette")

#: The surface kinds, as integer codes.
PLANE, ELLIPSE, POLYGON, BLOB, MASK, BAR, SLAB = range(7)
#: Maps a shape-mix name to its surface kind.
KIND = {"ellipse": ELLIPSE, "polygon": POLYGON, "blob": BLOB, "silhouette": MASK}
#: A bounding box that every pixel passes (no bounding-box pre-test).
INF_BOX = (-np.inf, np.inf, -np.inf, np.inf)


@dataclass
class Surface:
    """One surface of a scene: its kind, disparity plane, geometry, bounding box and texture."""

    kind: int
    plane: Tuple[float, float, float]  # a, b, c of d = a + b*x + c*y (left coordinates)
    shape: tuple  # kind-specific geometry
    bbox: Tuple[float, float, float, float]  # x_lo, x_hi, y_lo, y_hi (left coordinates)
    texture: Callable[[np.ndarray, np.ndarray], np.ndarray]  # (x, y) [N] -> rgb [N, 3]


def covers(s: Surface, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Which left-image points ``(x, y)`` (1-d float arrays) lie inside surface ``s``."""
    if s.kind == PLANE:
        return np.ones(x.shape, dtype=bool)
    if s.kind == SLAB:
        nx, ny, c0 = s.shape
        return nx * x + ny * y >= c0
    if s.kind in (ELLIPSE, BAR):
        cx, cy, ra, rb, ct, st = s.shape
        dx, dy = x - cx, y - cy
        u = (dx * ct + dy * st) / ra
        v = (dy * ct - dx * st) / rb
        if s.kind == BAR:
            return (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0)
        return u * u + v * v <= 1.0
    if s.kind == MASK:
        mask, inv = s.shape
        col = np.floor(inv[0, 0] * x + inv[0, 1] * y + inv[0, 2]).astype(np.int64)
        row = np.floor(inv[1, 0] * x + inv[1, 1] * y + inv[1, 2]).astype(np.int64)
        h, w = mask.shape
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.zeros(x.shape, dtype=bool)
        out[inside] = mask[row[inside], col[inside]]
        return out
    cx, cy = s.shape[0], s.shape[1]
    dx, dy = x - cx, y - cy
    if s.kind == BLOB:
        r0, ks, amps, phases = s.shape[2:]
        phi = np.arctan2(dy, dx)
        r = r0 * (1.0 + (amps[None, :] * np.cos(ks[None, :] * phi[:, None] + phases[None, :])).sum(axis=1))
        return dx * dx + dy * dy <= r * r
    # star-shaped polygon around its centre, vertices counter-clockwise
    angles, vx, vy = s.shape[2:]
    phi = np.arctan2(dy, dx) % (2 * np.pi)
    k = (np.searchsorted(angles, phi, side="right") - 1) % len(angles)
    k1 = (k + 1) % len(angles)
    ex, ey = vx[k1] - vx[k], vy[k1] - vy[k]
    return ex * (dy - vy[k]) - ey * (dx - vx[k]) >= 0


class SyntheticScene:
    """One procedural scene; evaluates both views at arbitrary coordinates."""

    def __init__(self, surfaces, size):
        self.surfaces = surfaces
        self.size = tuple(size)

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
            if s.bbox == INF_BOX:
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
            if s.kind != PLANE:
                upd &= covers(s, xl, ys)
            sel = np.flatnonzero(upd) if idx is None else idx[upd]
            best_d[sel] = d[upd]
            best_id[sel] = i
            if view != "left":
                best_xl[sel] = xl[upd]
        return best_id.reshape(shape), best_d.reshape(shape), best_xl.reshape(shape)

    def shade(self, sid: np.ndarray, xl: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Colour ``[..., 3]`` (0..255) of surface ``sid`` at left coordinates ``(xl, y)``."""
        sid = np.asarray(sid)
        xl = np.asarray(xl, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        flat_id, fx, fy = sid.reshape(-1), xl.reshape(-1), np.broadcast_to(y, xl.shape).reshape(-1)
        out = np.zeros((flat_id.size, 3), dtype=np.float32)
        order = np.argsort(flat_id, kind="stable")
        bounds = np.searchsorted(flat_id[order], np.arange(len(self.surfaces) + 1))
        for i, s in enumerate(self.surfaces):
            sel = order[bounds[i]:bounds[i + 1]]
            if sel.size:
                out[sel] = s.texture(fx[sel], fy[sel])
        return np.clip(out, 0.0, 255.0).reshape(*sid.shape, 3)

    def sample_right(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Right view at (possibly fractional) coordinates, before the photometric stage: ``[..., 3]``."""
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


def draw_shape(rng: np.random.Generator, kind: int, cx: float, cy: float, r: float):
    """Geometry and half extent (x, y) of an object of radius ~``r`` at ``(cx, cy)``."""
    if kind == ELLIPSE:
        ra, rb = r, r * rng.uniform(0.3, 1.0)
        t = rng.uniform(0, np.pi)
        return (cx, cy, ra, rb, math.cos(t), math.sin(t)), (ra, ra)
    if kind == POLYGON:
        n = int(rng.integers(3, 9))
        # jittered, evenly spread vertex angles: gaps stay below pi, so the
        # polygon is star-shaped around its centre
        a0 = rng.uniform(0, 2 * np.pi)
        ang = np.sort((a0 + np.arange(n) * 2 * np.pi / n + rng.uniform(-0.3, 0.3, n) * np.pi / n) % (2 * np.pi))
        radii = r * rng.uniform(0.5, 1.0, size=n)
        return (cx, cy, ang, radii * np.cos(ang), radii * np.sin(ang)), (r, r)
    if kind == BLOB:
        k = np.arange(2, 7, dtype=np.float64)
        amps = rng.uniform(0, 1, size=k.size) / k ** 1.2
        amps *= 0.6 / max(amps.sum(), 1e-6) * rng.uniform(0.3, 1.0)
        return (cx, cy, r, k, amps, rng.uniform(0, 2 * np.pi, size=k.size)), (1.6 * r, 1.6 * r)
    mask = load_silhouettes()[0]
    mh, mw = mask.shape
    s = 2.0 * r / max(mh, mw)  # image px per mask px
    t = rng.normal(0.0, 0.3)
    flip = -1.0 if rng.random() < 0.5 else 1.0
    ct, st = math.cos(t), math.sin(t)
    lin = np.array([[flip * ct * s, -st * s], [flip * st * s, ct * s]])  # mask (col, row) -> image
    inv = np.linalg.inv(lin)
    offset = np.array([mw / 2, mh / 2]) - inv @ np.array([cx, cy])
    return (mask, np.concatenate([inv, offset[:, None]], axis=1)), (r * 1.5, r * 1.5)
