"""A small numpy rasterizer: orthographic views of point clouds and paths, image grids, PNG files.

Used for the validation pictures (:mod:`equiform.training.validation_pictures`) and ``equiform data view``
(:mod:`equiform.data.view`), so neither needs matplotlib (only in the optional ``plots`` extra).

A :class:`Panel` is one orthographic projection of world coordinates (metres) onto a square RGB
canvas. The three views of :data:`VIEWS` look along the world axes, each drawn as a viewer would
see it (not mirrored), with the larger world coordinate of the vertical axis up:

- ``"xy"``: from above (+z), x to the right, y up;
- ``"xz"``: from -y, x to the right, z up;
- ``"yz"``: from +x, y to the right, z up.

Points are shaded by depth (farther points darker) and drawn far to near, so nearer points cover
farther ones. All panels of one picture share a :class:`Bounds` (a cube: the same scale on every
axis, so shapes are not distorted).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from equiform.io.atomic import write_bytes_atomically

Color = tuple[int, int, int]

WHITE: Color = (255, 255, 255)
BLACK: Color = (0, 0, 0)
GREY: Color = (140, 140, 140)
LIGHT_GREY: Color = (200, 200, 200)
RED: Color = (220, 40, 40)
BLUE: Color = (40, 90, 220)
GREEN: Color = (30, 150, 60)


@dataclass(frozen=True)
class View:
    """An orthographic view: world axes drawn horizontally and vertically, and the axis towards the viewer."""

    horizontal: int
    vertical: int
    depth: int
    depth_sign: float  # +1: larger coordinates along ``depth`` are nearer the viewer


VIEWS: dict[str, View] = {
    "xy": View(0, 1, 2, 1.0),  # from above
    "xz": View(0, 2, 1, -1.0),  # from -y
    "yz": View(1, 2, 0, 1.0),  # from +x
}


@dataclass(frozen=True)
class Bounds:
    """An axis-aligned cube in world coordinates: ``centre (3,)`` and ``half`` its half-size (m)."""

    centre: np.ndarray
    half: float

    @classmethod
    def around(cls, *arrays: np.ndarray, margin: float = 0.08, min_half: float = 0.01) -> Bounds:
        """The cube holding the finite points of every ``(..., 3)`` array, plus ``margin`` of its size."""
        pts = [np.asarray(a, dtype=np.float64).reshape(-1, 3) for a in arrays]
        pts = [p[np.isfinite(p).all(axis=1)] for p in pts]
        stacked = np.concatenate(pts) if pts else np.zeros((0, 3))
        if stacked.shape[0] == 0:
            return cls(np.zeros(3), min_half)
        lo, hi = stacked.min(axis=0), stacked.max(axis=0)
        half = max(float((hi - lo).max()) / 2.0 * (1.0 + margin), min_half)
        return cls((lo + hi) / 2.0, half)


def _check_points(xyz: np.ndarray, what: str) -> np.ndarray:
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{what}: expected points of shape (N, 3), got {pts.shape}")
    return pts


def _check_color(color: Color | np.ndarray, n: int) -> np.ndarray:
    c = np.asarray(color, dtype=np.float64)
    if c.shape == (3,):
        return np.broadcast_to(c, (n, 3))
    if c.shape != (n, 3):
        raise ValueError(f"colors: expected one (3,) colour or (N, 3) = ({n}, 3), got {c.shape}")
    return c


class Panel:
    """One orthographic view of ``bounds`` on a ``size`` x ``size`` RGB canvas (``image``, uint8)."""

    def __init__(self, view: str, bounds: Bounds, size: int = 160, background: Color = WHITE) -> None:
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; known views: {sorted(VIEWS)}")
        if size < 8:
            raise ValueError(f"panel size must be >= 8 pixels, got {size}")
        self.view = VIEWS[view]
        self.bounds = bounds
        self.size = size
        self.image = np.empty((size, size, 3), dtype=np.uint8)
        self.image[:] = background

    def pixels(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``(N, 3)`` → pixel ``rows (N,)`` and ``cols (N,)`` (may lie outside the canvas)."""
        pts = _check_points(xyz, "Panel.pixels")
        v, b, s = self.view, self.bounds, self.size
        u = (pts[:, v.horizontal] - b.centre[v.horizontal]) / (2 * b.half) + 0.5  # 0..1 left to right
        w = (pts[:, v.vertical] - b.centre[v.vertical]) / (2 * b.half) + 0.5  # 0..1 bottom to top
        cols = np.floor(u * s).astype(np.int64)
        rows = (s - 1) - np.floor(w * s).astype(np.int64)
        return rows, cols

    def _splat(self, rows: np.ndarray, cols: np.ndarray, colors: np.ndarray, radius: int) -> None:
        s = self.size
        for dr in range(-radius, radius + 1):
            for dc in range(-radius, radius + 1):
                r, c = rows + dr, cols + dc
                inside = (r >= 0) & (r < s) & (c >= 0) & (c < s)
                self.image[r[inside], c[inside]] = colors[inside]

    def points(self, xyz: np.ndarray, color: Color | np.ndarray = GREY, radius: int = 1, shade: bool = True) -> None:
        """Draw points ``(N, 3)`` in one colour or per-point ``(N, 3)`` colours (0..255), far to near;
        ``shade`` darkens farther points (down to 55 % at the far side of the bounds). Non-finite points are skipped."""
        pts = _check_points(xyz, "Panel.points")
        colors = _check_color(color, pts.shape[0])
        keep = np.isfinite(pts).all(axis=1)
        pts, colors = pts[keep], colors[keep]
        if pts.shape[0] == 0:
            return
        v, b = self.view, self.bounds
        nearness = v.depth_sign * (pts[:, v.depth] - b.centre[v.depth]) / (2 * b.half) + 0.5  # 0 far .. 1 near
        order = np.argsort(nearness, kind="stable")
        pts, colors, nearness = pts[order], colors[order], nearness[order]
        if shade:
            colors = colors * (0.55 + 0.45 * np.clip(nearness, 0.0, 1.0))[:, None]
        rows, cols = self.pixels(pts)
        self._splat(rows, cols, np.clip(np.rint(colors), 0, 255).astype(np.uint8), radius)

    def polyline(self, xyz: np.ndarray, color: Color = BLACK, radius: int = 0) -> None:
        """Straight segments between consecutive points ``(N, 3)`` (drawn over everything before)."""
        pts = _check_points(xyz, "Panel.polyline")
        pts = pts[np.isfinite(pts).all(axis=1)]
        if pts.shape[0] < 2:
            return
        rows, cols = self.pixels(pts)
        samples_r, samples_c = [], []
        for i in range(pts.shape[0] - 1):
            n = int(max(abs(rows[i + 1] - rows[i]), abs(cols[i + 1] - cols[i]))) + 1
            t = np.linspace(0.0, 1.0, n + 1)
            samples_r.append(np.rint(rows[i] + t * (rows[i + 1] - rows[i])).astype(np.int64))
            samples_c.append(np.rint(cols[i] + t * (cols[i + 1] - cols[i])).astype(np.int64))
        r, c = np.concatenate(samples_r), np.concatenate(samples_c)
        self._splat(r, c, _check_color(color, r.shape[0]).astype(np.uint8), radius)

    def border(self, color: Color = LIGHT_GREY) -> None:
        """A one-pixel frame around the canvas."""
        self.image[[0, -1], :] = color
        self.image[:, [0, -1]] = color


def views(bounds: Bounds, size: int = 160, names: Sequence[str] = ("xy", "xz", "yz")) -> list[Panel]:
    """One :class:`Panel` per view name, sharing ``bounds``."""
    return [Panel(name, bounds, size) for name in names]


def grid(rows: Sequence[Sequence[np.ndarray]], gap: int = 4, background: Color = WHITE) -> np.ndarray:
    """Images ``(H, W, 3)`` uint8 arranged in rows (each row left to right) → one image; cells are as
    large as the largest image, with ``gap`` pixels between them."""
    cells = [np.asarray(img) for row in rows for img in row]
    if not cells:
        raise ValueError("grid: no images")
    for img in cells:
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"grid: expected (H, W, 3) uint8 images, got {img.shape} {img.dtype}")
    ch = max(img.shape[0] for img in cells)
    cw = max(img.shape[1] for img in cells)
    ncols = max(len(row) for row in rows)
    out = np.empty((len(rows) * ch + (len(rows) - 1) * gap, ncols * cw + (ncols - 1) * gap, 3), dtype=np.uint8)
    out[:] = background
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            r, c = i * (ch + gap), j * (cw + gap)
            out[r : r + img.shape[0], c : c + img.shape[1]] = img
    return out


def encode_png(image: np.ndarray) -> bytes:
    """An ``(H, W, 3)`` uint8 RGB image → PNG bytes (8-bit truecolour, zlib, no filtering)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8 or 0 in img.shape:
        raise ValueError(f"encode_png: expected a non-empty (H, W, 3) uint8 image, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    rows = np.concatenate([np.zeros((h, 1), dtype=np.uint8), np.ascontiguousarray(img).reshape(h, w * 3)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, RGB, deflate, no filter, no interlace
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) + chunk(b"IEND", b"")


def write_png(image: np.ndarray, path: str | Path) -> Path:
    """Write ``image`` as a PNG file (atomically, :mod:`equiform.io.atomic`)."""
    return write_bytes_atomically(path, encode_png(image))
