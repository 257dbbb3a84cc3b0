"""Anchor layouts and walkable areas of the scene families (scenes/__init__.py).

Each family draws, from one generator, a `Layout`: the anchors, the area the target and
the mobiles may walk in (a union of axis-aligned boxes: one for most families, two for the
L-shaped room), the heights a 3-D target is carried at, and whether the walls are real
(then the scene writes them as its `[region]`). Sizes are in metres; `scale` is the
family's size for the noise model in use (a UWB room is smaller than an outdoor field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Box = tuple[np.ndarray, np.ndarray]  # (lower, upper) of the horizontal plane, 2 numbers each


@dataclass(frozen=True)
class Layout:
    """What a family drew: anchors (N, m) and where the target may go."""

    anchors: np.ndarray
    walk: tuple[Box, ...]  # the walkable area (horizontal plane), a union of boxes
    heights: tuple[float, float] | None  # 3-D: the range of the target's height
    walls: Box | None  # real walls: written as the scene's [region] (with its heights)
    ceiling: float | None = None  # 3-D: the top of the region

    @property
    def dimension(self) -> int:
        return int(self.anchors.shape[1])

    def inside(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(K,) bool: the points (K, >= 2) are in the walkable area, `margin` inside it."""
        p = np.atleast_2d(np.asarray(xy, dtype=float))[:, :2]
        ok = np.zeros(len(p), dtype=bool)
        for lo, hi in self.walk:
            ok |= np.all((p >= lo + margin) & (p <= hi - margin), axis=1)
        return ok

    def region(self) -> tuple[list[float], list[float]] | None:
        """The [region] corners of a walled family (3-D: floor to ceiling)."""
        if self.walls is None:
            return None
        lo, hi = (list(map(float, c)) for c in self.walls)
        if self.dimension == 3:
            lo.append(0.0)
            hi.append(float(self.ceiling if self.ceiling is not None else 3.0))
        return lo, hi


def _box(lo: tuple[float, float], hi: tuple[float, float]) -> Box:
    return np.array(lo, dtype=float), np.array(hi, dtype=float)


def _jittered_grid(rng: np.random.Generator, n: int, lo: np.ndarray, hi: np.ndarray,
                   jitter: float = 0.3) -> np.ndarray:
    """n points on a grid over the box (cells as square as the box allows), each moved
    by up to `jitter` of its cell; the grid's extra cells are dropped at random."""
    size = hi - lo
    cols = max(2, round(math.sqrt(n * size[0] / size[1])))
    rows = max(2, math.ceil(n / cols))
    cell = size / np.array([cols, rows])
    pts = [lo + cell * (np.array([i, j]) + 0.5 + jitter * rng.uniform(-1, 1, 2))
           for j in range(rows) for i in range(cols)]
    keep = rng.choice(len(pts), size=n, replace=False)
    return np.array([pts[k] for k in sorted(keep)])


def open_field(rng: np.random.Generator, scale: float) -> Layout:
    """Open field (2-D): 8-20 anchors on a jittered grid over a square or a 3:2 field;
    the target stays 10 % inside the anchors' box."""
    w = scale * rng.uniform(0.6, 1.0)
    h = w * rng.choice([1.0, 0.67])
    n = int(rng.integers(8, 21))
    lo, hi = np.array([-w / 2, -h / 2]), np.array([w / 2, h / 2])
    anchors = _jittered_grid(rng, n, lo, hi)
    a_lo, a_hi = anchors.min(axis=0), anchors.max(axis=0)
    inset = 0.1 * (a_hi - a_lo)
    return Layout(anchors, (_box(tuple(a_lo + inset), tuple(a_hi - inset)),), None, None)


def ring(rng: np.random.Generator, scale: float) -> Layout:
    """Ring (2-D): 6-24 anchors on a circle or a mild ellipse (angles jittered), 0-2 more
    near the centre; the target inside 55 % of the radius."""
    r = 0.5 * scale * rng.uniform(0.6, 1.0)
    aspect = rng.uniform(1.0, 1.4)
    n = int(rng.integers(6, 25))
    ang = 2 * math.pi * (np.arange(n) + rng.uniform(-0.25, 0.25, n)) / n + rng.uniform(0, 6.3)
    pts = np.stack([aspect * r * np.cos(ang), r * np.sin(ang)], axis=1)
    inner = rng.normal(0.0, 0.15 * r, (int(rng.integers(0, 3)), 2))
    anchors = np.vstack([pts, inner])
    half = 0.55 * r / math.sqrt(2.0)
    return Layout(anchors, (_box((-aspect * half, -half), (aspect * half, half)),), None, None)


def sparse(rng: np.random.Generator, scale: float) -> Layout:
    """Sparse (2-D): 4-6 anchors around a square (one per side or corner, jittered), none
    inside; the target in the middle 60 % of the square."""
    w = scale * rng.uniform(0.4, 0.8)
    n = int(rng.integers(4, 7))
    ang = 2 * math.pi * (np.arange(n) + rng.uniform(-0.2, 0.2, n)) / n + rng.uniform(0, 6.3)
    rad = 0.5 * w * rng.uniform(0.9, 1.3, n)
    anchors = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    half = 0.3 * w
    return Layout(anchors, (_box((-half, -half), (half, half)),), None, None)


def hall3d(rng: np.random.Generator, scale: float) -> Layout:
    """3-D hall: anchors at two heights (under the ceiling on a grid, low on the walls
    and pillars), 8-24 in all; the target carried at 0.8-1.8 m, 10 % inside the walls."""
    length = scale * rng.uniform(0.7, 1.1)
    width = length * rng.uniform(0.4, 0.8)
    height = rng.uniform(0.25, 0.45) * min(width, 12.0)
    n = int(rng.integers(8, 25))
    n_top = n // 2 + int(rng.integers(0, 2))
    lo, hi = np.array([0.0, 0.0]), np.array([length, width])
    top = _jittered_grid(rng, n_top, lo, hi, 0.2)
    low = _jittered_grid(rng, n - n_top, lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), 0.2)
    z_top = height - rng.uniform(0.2, 0.6)
    z_low = rng.uniform(0.3, 1.2)
    anchors = np.vstack([np.column_stack([top, np.full(len(top), z_top)]),
                         np.column_stack([low, np.full(len(low), z_low)])])
    inset = 0.1 * (hi - lo)
    return Layout(anchors, (_box(tuple(lo + inset), tuple(hi - inset)),), (0.8, 1.8),
                  _box((-0.5, -0.5), (length + 0.5, width + 0.5)), ceiling=float(height))


def corridor(rng: np.random.Generator, scale: float) -> Layout:
    """Corridor: 15-60 m long (less for UWB), 2-5 m wide, 6-14 anchors on the walls
    alternating sides; 2-D, or 3-D (one in three) with anchors at two heights."""
    length = scale * rng.uniform(0.6, 1.2)
    width = rng.uniform(2.0, 5.0)
    n = int(rng.integers(6, 15))
    xs = np.sort(np.linspace(0.0, length, n) + rng.uniform(-0.3, 0.3, n)
                 * (length / max(n - 1, 1)))
    xs = np.clip(xs, 0.0, length)
    side = (np.arange(n) + int(rng.integers(0, 2))) % 2
    ys = np.where(side == 0, 0.1, width - 0.1)
    flat = np.column_stack([xs, ys])
    walk = (_box((0.05 * length, 0.25 * width), (0.95 * length, 0.75 * width)),)
    walls = _box((0.0, 0.0), (length, width))
    if rng.random() < 1.0 / 3.0:
        height = rng.uniform(2.5, 4.0)
        z = np.where(np.arange(n) % 2 == 0, rng.uniform(0.2, 0.6), height - 0.3)
        return Layout(np.column_stack([flat, z]), walk, (0.8, 1.8), walls,
                      ceiling=float(height))
    return Layout(flat, walk, None, walls)


def l_room(rng: np.random.Generator, scale: float) -> Layout:
    """L-shaped room (2-D): a square with one corner cut out; anchors at the six corners
    (the inner one included) and 0-8 more on the walls; the target walks both arms."""
    s = scale * rng.uniform(0.5, 0.9)
    cx, cy = s * rng.uniform(0.4, 0.65), s * rng.uniform(0.4, 0.65)  # the cut's corner
    corners = np.array([[0, 0], [s, 0], [s, cy], [cx, cy], [cx, s], [0, s]], dtype=float)
    inset = 0.2
    corners = corners + inset * np.array([[1, 1], [-1, 1], [-1, -1], [-1, -1], [-1, -1],
                                          [1, -1]])
    walls = [(corners[i], corners[(i + 1) % 6]) for i in range(6)]
    extra = []
    for _ in range(int(rng.integers(0, 9))):
        a, b = walls[int(rng.integers(0, 6))]
        extra.append(a + rng.uniform(0.2, 0.8) * (b - a))
    anchors = np.vstack([corners, np.array(extra).reshape(-1, 2)])
    m = 0.12 * s
    walk = (_box((m, m), (s - m, cy - m)), _box((m, m), (cx - m, s - m)))
    return Layout(anchors, walk, None, _box((0.0, 0.0), (s, s)))


LAYOUTS = {"open-field": open_field, "ring": ring, "sparse": sparse, "hall3d": hall3d,
           "corridor": corridor, "l-room": l_room}
