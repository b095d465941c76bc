"""A procedural city along a drive, built into a KITTI360Pose-shaped dataset (the default data).

Each scene is a street grid (blocks of 55-130 m, roads of 7-14 m with sidewalks) rotated by a
random angle, a car trajectory that drives a random walk along its streets, and the objects near
the drive: roads, sidewalks, intersections, parking lots, terrain, trees and hedges, walls,
fences and guard rails (stuff), buildings, garages, poles, lamps, traffic lights and signs, stop
signs, bollards (smallpole), trash bins, vending machines and boxes (things). Every object is a
point cloud sampled on its surfaces with a class-typical size and density; its colour is one
class-typical anchor of ``scene.COLORS_RGB`` (re-weighted per block, so streets look different)
plus per-object and per-point noise. Cells, poses and hints then follow the KITTI360Pose
construction rules (``construction.py``), with the stuff-splitting threshold scaled to the point
density here (see ``Preset``).

Same preset and seed give byte-identical datasets.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from mambaplace_jax.data import construction as cons
from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store

GENERATOR_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Preset:
    """Size of a synthetic dataset.

    ``length`` is the drive length (m) of a scene with relative size 1 (``SCENE_SIZE``);
    ``density`` scales all point densities and counts. ``stuff_min`` scales the reference's 250
    points per stuff piece (15.6 m^2 of surface at KITTI-360's ~16 points/m^2) to our ~1 point/m^2
    times ``density``; ``eps`` is the voxel edge of the connected-pieces split (about 1.25x the
    point spacing, where the reference's DBSCAN eps of 0.75 m is 3x its spacing).
    """

    length: float
    min_length: float
    density: float
    stuff_min: int
    eps: float


PRESETS: dict[str, Preset] = {
    "tiny": Preset(length=35.0, min_length=35.0, density=0.5, stuff_min=8, eps=1.75),
    "small": Preset(length=330.0, min_length=120.0, density=1.0, stuff_min=15, eps=1.25),
    "kitti-scale": Preset(length=4700.0, min_length=1200.0, density=1.0, stuff_min=15, eps=1.25),
}

# Relative drive length per scene (train scenes are the long ones, as in KITTI-360).
SCENE_SIZE: dict[str, float] = {
    "0000": 1.3, "0002": 1.6, "0004": 1.2, "0006": 1.0, "0007": 0.5,
    "0010": 0.5, "0003": 0.3, "0005": 0.7, "0009": 1.4,
}

# Colour anchors (scene.COLOR_NAMES order): dark-green, gray, gray-green, bright-gray, gray, black,
# green, beige. Weights per class; each block re-weights them.
_COLOR_WEIGHTS: dict[str, tuple[float, ...]] = {
    "building":        (.03, .20, .07, .22, .10, .03, .02, .33),
    "garage":          (.02, .30, .08, .20, .15, .03, .02, .20),
    "wall":            (.03, .25, .12, .18, .12, .03, .02, .25),
    "fence":           (.15, .20, .18, .05, .10, .17, .07, .08),
    "guard rail":      (.00, .35, .05, .35, .25, .00, .00, .00),
    "road":            (.00, .22, .25, .00, .33, .10, .10, .00),
    "sidewalk":        (.00, .33, .10, .15, .20, .00, .02, .20),
    "parking":         (.00, .22, .28, .00, .28, .12, .10, .00),
    "terrain":         (.20, .03, .30, .00, .07, .02, .30, .08),
    "vegetation":      (.36, .00, .20, .00, .02, .10, .32, .00),
    "pole":            (.05, .33, .15, .04, .23, .20, .00, .00),
    "smallpole":       (.00, .30, .10, .15, .15, .30, .00, .00),
    "lamp":            (.12, .35, .08, .00, .15, .30, .00, .00),
    "traffic light":   (.15, .05, .12, .00, .18, .50, .00, .00),
    "traffic sign":    (.00, .30, .05, .35, .15, .00, .00, .15),
    "stop":            (.00, .35, .00, .40, .05, .00, .00, .20),
    "trash bin":       (.10, .20, .20, .00, .10, .20, .20, .00),
    "vending machine": (.00, .28, .05, .30, .10, .12, .00, .15),
    "box":             (.08, .28, .22, .12, .12, .03, .05, .10),
}

_BLOCK_TYPES = ("residential", "commercial", "park", "parking", "industrial")
_BLOCK_P = (0.34, 0.26, 0.14, 0.12, 0.14)
_NEAR = 50.0  # generate content within this distance (m) of the drive: cells reach ~45 m


# ----------------------------------------------------------------------------- point primitives

class _Builder:
    """Samples object point clouds in the city frame and collects them with their labels."""

    def __init__(self, rng: np.random.Generator, density: float,
                 ground: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.rng, self.density, self.ground = rng, density, ground
        self.objects: list[tuple[str, np.ndarray, np.ndarray]] = []
        self.bias = np.ones(8)

    def count(self, area: float, per_m2: float, lo: int, hi: int) -> int:
        n = self.rng.poisson(max(area * per_m2 * self.density, 0.0))
        return int(np.clip(n, lo * self.density, hi * self.density))

    def colour(self, label: str, n: int) -> np.ndarray:
        w = np.asarray(_COLOR_WEIGHTS[label]) * self.bias
        k = self.rng.choice(8, p=w / w.sum())
        base = sm.COLORS_RGB[k] + self.rng.normal(0, 0.018, 3) + self.rng.normal(0, 0.012)
        shade = self.rng.normal(0, 0.045, (n, 1)) + self.rng.normal(0, 0.015, (n, 3))
        return np.clip(base + shade, 0, 1).astype(np.float32)

    def add(self, label: str, xyz: np.ndarray) -> None:
        if len(xyz):
            self.objects.append((label, xyz, self.colour(label, len(xyz))))

    # --- shapes; (s, t) are coordinates along / across a frame (origin o, unit u, left normal v)
    def flat(self, f, s0, s1, t0, t1, dz, per_m2):
        n = self.rng.poisson(max((s1 - s0) * (t1 - t0), 0) * per_m2 * self.density)
        s, t = self.rng.uniform(s0, s1, n), self.rng.uniform(t0, t1, n)
        return self._lift(f, s, t, dz + self.rng.normal(0, 0.03, n))

    def vstrip(self, f, s0, s1, t, h0, h1, per_m2):
        n = self.rng.poisson(max(s1 - s0, 0) * (h1 - h0) * per_m2 * self.density)
        s = self.rng.uniform(s0, s1, n)
        return self._lift(f, s, t + self.rng.normal(0, 0.04, n), self.rng.uniform(h0, h1, n))

    def box(self, f, sc, tc, ws, wt, h, n, z0=0.0, roof=True):
        """Points on the walls (and roof) of a box centred at (sc, tc), base at ground + z0."""
        areas = np.array([ws * h, ws * h, wt * h, wt * h, ws * wt if roof else 0.0])
        face = self.rng.choice(5, size=n, p=areas / areas.sum())
        a, b = self.rng.uniform(-0.5, 0.5, n), self.rng.uniform(0, 1, n)
        s = np.select([face < 2, face < 4], [a * ws, np.where(face == 2, -0.5, 0.5) * ws], a * ws)
        t = np.select([face < 2, face < 4], [np.where(face == 0, -0.5, 0.5) * wt, a * wt],
                      self.rng.uniform(-0.5, 0.5, n) * wt)
        z = np.where(face == 4, h, b * h) + z0
        base = self.ground(*self._xy(f, np.array([sc]), np.array([tc])))[0]
        xy = np.stack(self._xy(f, sc + s, tc + t), axis=1)
        return np.column_stack([xy, base + z])

    def cylinder(self, x, y, z0, r, h, n):
        a, zz = self.rng.uniform(0, 2 * np.pi, n), self.rng.uniform(0, h, n)
        base = self.ground(np.array([x]), np.array([y]))[0]
        return np.column_stack([x + r * np.cos(a), y + r * np.sin(a), base + z0 + zz])

    def ellipsoid(self, x, y, zc, radii, n):
        d = self.rng.normal(size=(n, 3))
        d *= (self.rng.uniform(0.75, 1.0, (n, 1)) / np.linalg.norm(d, axis=1, keepdims=True))
        base = self.ground(np.array([x]), np.array([y]))[0]
        return d * np.asarray(radii) + np.array([x, y, base + zc])

    def _xy(self, f, s, t):
        (ox, oy), (ux, uy) = f
        return ox + s * ux - t * uy, oy + s * uy + t * ux

    def _lift(self, f, s, t, dz):
        x, y = self._xy(f, s, t)
        return np.column_stack([x, y, self.ground(x, y) + dz])

    def point_of(self, f, s, t):
        x, y = self._xy(f, np.array([s]), np.array([t]))
        return float(x[0]), float(y[0])

    # --- composite things
    def tree(self, x, y):
        rz, rxy = self.rng.uniform(1.5, 3.0), self.rng.uniform(1.5, 3.5)
        zc = self.rng.uniform(2.5, 4.5) + rz * 0.8
        n_crown = self.count(4 * np.pi * rxy * rxy, 1.0, 40, 220)
        crown = self.ellipsoid(x, y, zc, (rxy, rxy, rz), n_crown)
        trunk = self.cylinder(x, y, 0.0, 0.15, zc - rz * 0.6, max(6, n_crown // 10))
        return np.concatenate([crown, trunk])

    def pole_like(self, label, x, y, h, r, lo, hi, head=None):
        n = self.count(2 * np.pi * r * h, 25.0, lo, hi)
        pts = [self.cylinder(x, y, 0.0, r, h, n)]
        if head is not None:  # (dx, dy, size): a lamp / light head at the top
            dx, dy, size = head
            hf = ((x + dx, y + dy), (1.0, 0.0))
            pts.append(self.box(hf, 0, 0, size[0], size[1], size[2], max(8, n // 3),
                                z0=h - size[2]))
        self.add(label, np.concatenate(pts))

    def sign(self, label, x, y, facing):
        """A sign plate on its own pole (the pole is a separate "pole" object, as in KITTI-360)."""
        h = self.rng.uniform(2.0, 2.6)
        f = ((x, y), facing)
        self.add(label, self.box(f, 0, 0, 0.7, 0.06, 0.7, self.count(1.0, 40, 25, 60), z0=h))
        if self.rng.random() < 0.8:
            self.add("pole", self.cylinder(x, y, 0.0, 0.05, h, self.count(h, 10, 20, 40)))

    def small_thing(self, label, f, s, t):
        dims = {"trash bin": (0.6, 0.6, 1.0), "vending machine": (1.0, 0.8, 1.8),
                "box": (self.rng.uniform(0.5, 1.5), self.rng.uniform(0.4, 1.0),
                        self.rng.uniform(0.8, 1.6)),
                "garage": (3.0, 6.0, 2.6)}[label]
        area = 2 * (dims[0] + dims[1]) * dims[2] + dims[0] * dims[1]
        lo, hi = {"garage": (80, 250)}.get(label, (30, 100))
        self.add(label, self.box(f, s, t, dims[0], dims[1], dims[2], self.count(area, 12, lo, hi)))


# ----------------------------------------------------------------------------- the city

class _City:
    """A street grid in the city frame (x east, y north before the scene's rotation)."""

    def __init__(self, rng: np.random.Generator, length: float):
        self.rng = rng
        n = max(3, int(length / 70) + 3)
        self.n = 2 * n + 1

        def lines():
            pos = np.concatenate([[0.0], np.cumsum(rng.uniform(55, 130, self.n - 1))])
            return pos - pos[n]

        self.X, self.Y = lines(), lines()
        widths = np.array([7.0, 9.0, 11.0, 14.0])
        self.WX = rng.choice(widths, self.n, p=[.3, .35, .25, .1])
        self.WY = rng.choice(widths, self.n, p=[.3, .35, .25, .1])
        self.SX, self.SY = rng.uniform(2.0, 4.0, self.n), rng.uniform(2.0, 4.0, self.n)
        self.center = (n, n)

    def node(self, i, j):
        return np.array([self.X[i], self.Y[j]])

    def drive(self, length: float) -> np.ndarray:
        """A random walk along the streets, sampled every metre on the right lane (T, 2)."""
        rng, (i, j) = self.rng, self.center
        moves = ((1, 0), (0, 1), (-1, 0), (0, -1))
        heading, visited, legs, total = int(rng.integers(4)), set(), [], 0.0
        while total < length:
            options, weights = [], []
            for d, (di, dj) in enumerate(moves):
                a, b = i + di, j + dj
                if not (0 <= a < self.n and 0 <= b < self.n) or d == (heading + 2) % 4:
                    continue
                edge = (min(i, a), min(j, b), di != 0)
                options.append(d)
                weights.append((3.0 if d == heading else 1.0) * (0.08 if edge in visited else 1.0))
            if not options:
                options, weights = [(heading + 2) % 4], [1.0]
            w = np.asarray(weights)
            d = options[int(rng.choice(len(options), p=w / w.sum()))]
            a, b = i + moves[d][0], j + moves[d][1]
            visited.add((min(i, a), min(j, b), moves[d][0] != 0))
            p, q = self.node(i, j), self.node(a, b)
            seg = np.linalg.norm(q - p)
            u = (q - p) / seg
            lane = (self.WY[j] if moves[d][0] else self.WX[i]) / 4
            s = np.arange(0.0, seg, 1.0)
            legs.append(p + s[:, None] * u + lane * np.array([u[1], -u[0]]))
            total += seg
            i, j, heading = a, b, d
        return np.concatenate(legs)[: int(length) + 1]


def _rect_dist(pts: np.ndarray, x0, y0, x1, y1) -> float:
    lo, hi = pts.min(axis=0), pts.max(axis=0)  # cheap rejection of far rectangles first
    gap = max(x0 - hi[0], lo[0] - x1, y0 - hi[1], lo[1] - y1)
    if gap > 0:
        return float(gap)
    dx = np.maximum(np.maximum(x0 - pts[:, 0], 0), pts[:, 0] - x1)
    dy = np.maximum(np.maximum(y0 - pts[:, 1], 0), pts[:, 1] - y1)
    return float(np.min(np.hypot(dx, dy)))


def _street(b: _Builder, f, length: float, hw: float, sw: float, style: dict) -> None:
    """A street segment in frame f (s along 0..length, t across, road centre at t=0)."""
    rng = b.rng
    b.add("road", b.flat(f, 0, length, -hw, hw, 0.0, 0.8))
    for side in (1, -1):
        t0, t1 = sorted((side * hw, side * (hw + sw)))
        b.add("sidewalk", b.flat(f, 0, length, t0, t1, 0.15, 1.0))
        curb = side * (hw + 0.4)
        if style["lamps"] == 2 or (style["lamps"] == 1 and side == 1):
            for s in np.arange(rng.uniform(3, 15), length - 2, style["lamp_gap"]):
                x, y = b.point_of(f, s, curb)
                hx, hy = b.point_of(f, s, curb - side * 1.2)
                b.pole_like("lamp", x, y, rng.uniform(5, 8), 0.12, 40, 100,
                            head=(hx - x, hy - y, (0.6, 0.3, 0.25)))
        if rng.random() < style["trees"]:
            row = [b.tree(*b.point_of(f, s, side * (hw + sw * 0.7)))
                   for s in np.arange(rng.uniform(2, 8), length - 2, rng.uniform(7, 14))]
            if row:
                b.add("vegetation", np.concatenate(row))
        if rng.random() < style["guard_rail"]:
            s0, s1 = sorted(rng.uniform(0, length, 2))
            b.add("guard rail", b.vstrip(f, s0, s1, side * (hw + 0.3), 0.3, 0.8, 4.0))
        for _ in range(rng.poisson(length / 45)):
            s = rng.uniform(1, length - 1)
            x, y = b.point_of(f, s, side * (hw + sw * rng.uniform(0.3, 0.9)))
            b.pole_like("pole", x, y, rng.uniform(4, 9), rng.uniform(0.08, 0.2), 30, 80)
        for _ in range(rng.poisson(length / 55)):
            x, y = b.point_of(f, rng.uniform(1, length - 1), curb)
            b.sign("traffic sign", x, y, f[1])
        for label, per_m in (("trash bin", 90), ("box", 110), ("vending machine", 600)):
            for _ in range(rng.poisson(length / per_m)):
                b.small_thing(label, f, rng.uniform(1, length - 1), side * (hw + sw * 0.6))
        if rng.random() < 0.12:
            s0 = rng.uniform(0, length)
            for s in np.arange(s0, min(length, s0 + rng.uniform(4, 12)), 1.5):
                x, y = b.point_of(f, s, curb)
                b.pole_like("smallpole", x, y, rng.uniform(0.8, 1.2), 0.06, 20, 40)


def _intersection(b: _Builder, x, y, wx, wy) -> None:
    rng = b.rng
    b.add("road", b.flat(((x, y), (1.0, 0.0)), -wx / 2, wx / 2, -wy / 2, wy / 2, 0.0, 0.8))
    p_light = 0.75 if min(wx, wy) >= 9 else 0.3
    for cx, cy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        px, py = x + cx * (wx / 2 + 0.6), y + cy * (wy / 2 + 0.6)
        if rng.random() < p_light:
            b.pole_like("traffic light", px, py, rng.uniform(3.5, 5.0), 0.1, 40, 100,
                        head=(0.0, 0.0, (0.35, 0.35, 1.0)))
        elif rng.random() < 0.12:
            b.sign("stop", px, py, (1.0, 0.0))


def _frontage(b: _Builder, f, length: float, depth: float, kind: str) -> None:
    """The band of a block along one street: s along 0..length, t inward 0..depth."""
    rng = b.rng
    if length < 6 or depth < 4:
        return
    if kind == "residential":
        s = rng.uniform(0, 3)
        while s < length - 6:
            w = min(rng.uniform(10, 20), length - s)
            hwid, hd, hh = min(w - 2, rng.uniform(7, 14)), rng.uniform(8, 13), rng.uniform(5, 11)
            setback = rng.uniform(3, 7)
            if setback + hd <= depth and hwid > 4:
                b.add("building", b.box(f, s + w / 2, setback + hd / 2, hwid, hd, hh,
                                        b.count(2 * (hwid + hd) * hh + hwid * hd, 0.35, 150, 600)))
            b.add("terrain", b.flat(f, s, s + w, 0.5, setback, 0.05, 0.7))
            r = rng.random()
            if r < 0.35:
                b.add("fence", b.vstrip(f, s, s + w - 0.5, 0.3, 0.0, rng.uniform(1.0, 1.8), 1.5))
            elif r < 0.6:
                hh2 = rng.uniform(1.0, 1.6)
                b.add("vegetation", b.box(f, s + w / 2, 0.6, w - 1, 0.8, hh2,
                                          b.count(w * hh2 * 2, 1.5, 20, 200)))
            if rng.random() < 0.25 and setback + 6.5 < depth:
                b.small_thing("garage", f, s + w - 1.5, min(setback + 3, depth - 3))
            if rng.random() < 0.4:
                b.add("vegetation", b.tree(*b.point_of(f, s + rng.uniform(1, w - 1),
                                                        rng.uniform(1, setback))))
            if rng.random() < 0.25:
                b.small_thing("trash bin", f, s + rng.uniform(0.5, w - 0.5), 1.0)
            s += w
    elif kind in ("commercial", "industrial"):
        big = kind == "industrial"
        s = rng.uniform(0, 2)
        if big and rng.random() < 0.6:
            h = rng.uniform(2, 3)
            for a, c in _gaps(rng, 0, length, 3.0, 6.0):
                b.add("wall", b.vstrip(f, a, c, 0.5, 0.0, h, 1.5))
        while s < length - 8:
            w = min(rng.uniform(20, 50) if big else rng.uniform(15, 40), length - s)
            d = min(rng.uniform(15, 30) if big else rng.uniform(12, 25), depth)
            h = rng.uniform(7, 14) if big else rng.uniform(10, 25)
            setback = rng.uniform(3, 10) if big else rng.uniform(0, 1.5)
            if setback + 4 < depth:
                d = min(d, depth - setback)
                b.add("building", b.box(f, s + w / 2, setback + d / 2, w, d, h,
                                        b.count(2 * (w + d) * h + w * d, 0.2, 200, 600)))
            if big and setback > 4:
                b.add("terrain", b.flat(f, s, s + w, 1.0, setback - 0.5, 0.05, 0.6))
            for label, p in (("trash bin", 0.4), ("vending machine", 0.15), ("box", 0.35),
                             ("garage", 0.3 if big else 0.0)):
                if rng.random() < p:
                    b.small_thing(label, f, s + rng.uniform(1, w - 1),
                                  rng.uniform(0.6, max(0.7, setback - 0.5)) if label != "garage"
                                  else min(setback + d / 2, depth - 3))
            s += w + rng.uniform(0, 4)
    elif kind == "park":
        cuts = np.sort(rng.uniform(0, length, rng.integers(0, 3)))
        for a, c in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [length]])):
            b.add("terrain", b.flat(f, a, c, 0.5, depth, 0.05, 0.6))
        trees = [(rng.uniform(1, length - 1), rng.uniform(2, depth - 1))
                 for _ in range(rng.poisson(length / 10))]
        trees.sort()
        for k in range(0, len(trees), 4):
            b.add("vegetation", np.concatenate([b.tree(*b.point_of(f, s, t))
                                                for s, t in trees[k:k + 4]]))
        if rng.random() < 0.5:
            sp = rng.uniform(2, length - 4)
            b.add("sidewalk", b.flat(f, sp, sp + 2.0, 0.0, depth, 0.1, 1.0))
            for t in np.arange(5, depth, 12):
                b.pole_like("lamp", *b.point_of(f, sp - 0.5, t), rng.uniform(3.5, 4.5), 0.1,
                            30, 80, head=(0.0, 0.0, (0.4, 0.4, 0.4)))
        if rng.random() < 0.3:
            b.add("fence", b.vstrip(f, 0, length, 0.3, 0.0, rng.uniform(1.0, 1.5), 1.5))
        for _ in range(rng.poisson(length / 40)):
            b.small_thing("trash bin", f, rng.uniform(1, length - 1), rng.uniform(1, 4))
    elif kind == "parking":
        s0 = rng.uniform(0, 4)
        s1 = length - rng.uniform(0, 4)
        d1 = min(depth - 1, rng.uniform(15, 30))
        if s1 - s0 > 6:
            b.add("parking", b.flat(f, s0, s1, 1.0, d1, 0.03, 0.8))
        if rng.random() < 0.5:
            label = "wall" if rng.random() < 0.4 else "fence"
            b.add(label, b.vstrip(f, 0, length, 0.4, 0.0, rng.uniform(1.0, 2.2), 1.5))
        for _ in range(rng.poisson(length / 25)):
            b.small_thing("box", f, rng.uniform(1, length - 1), rng.uniform(1.5, d1))
        for t in np.arange(rng.uniform(5, 10), d1, 14):
            for s in np.arange(rng.uniform(4, 12), length - 2, 25):
                b.pole_like("lamp", *b.point_of(f, s, t), rng.uniform(6, 9), 0.12, 40, 100,
                            head=(0.0, 0.0, (0.5, 0.5, 0.3)))
        if rng.random() < 0.4:
            row = [b.tree(*b.point_of(f, s, d1 + 0.5)) for s in np.arange(3, length - 3, 9)]
            if row and d1 + 3 < depth:
                b.add("vegetation", np.concatenate(row))
        if rng.random() < 0.3:
            for s in np.arange(s0, s1, 2.5):
                b.pole_like("smallpole", *b.point_of(f, s, 0.6), rng.uniform(0.8, 1.1), 0.06,
                            20, 40)


def _gaps(rng, a, c, gap_lo, gap_hi):
    """Pieces of [a, c] separated by gates (a wall with entries)."""
    out, s = [], a
    while s < c:
        e = min(c, s + rng.uniform(15, 40))
        out.append((s, e))
        s = e + rng.uniform(gap_lo, gap_hi)
    return out


def _build_city(rng: np.random.Generator, length: float, density: float):
    """Trajectory (T, 3) and objects [(label, xyz, rgb)] in world metres."""
    city = _City(rng, length)
    traj2 = city.drive(length)
    amp, lam, ph = rng.uniform(0.5, 2.0, 2), rng.uniform(150, 400, 2), rng.uniform(0, 2 * np.pi, 2)

    def ground(x, y):
        return amp[0] * np.sin(x / lam[0] + ph[0]) + amp[1] * np.sin(y / lam[1] + ph[1])

    b = _Builder(rng, density, ground)
    probe = traj2[::5]
    X, Y, n = city.X, city.Y, city.n
    lo, hi = probe.min(axis=0) - 200, probe.max(axis=0) + 200  # lines beyond cannot be near
    ii, jj = np.flatnonzero((X > lo[0]) & (X < hi[0])), np.flatnonzero((Y > lo[1]) & (Y < hi[1]))
    I, J = range(max(ii[0] - 1, 0), min(ii[-1] + 2, n)), range(max(jj[0] - 1, 0), min(jj[-1] + 2, n))
    I1, J1 = range(I.start, min(I.stop, n - 1)), range(J.start, min(J.stop, n - 1))
    # streets and intersections near the drive
    for j in J:
        for i in I1:
            x0, x1 = X[i] + city.WX[i] / 2, X[i + 1] - city.WX[i + 1] / 2
            hw, sw = city.WY[j] / 2, city.SY[j]
            if _rect_dist(probe, x0, Y[j] - hw - sw, x1, Y[j] + hw + sw) <= _NEAR:
                _street(b, ((x0, Y[j]), (1.0, 0.0)), x1 - x0, hw, sw, _street_style(rng))
    for i in I:
        for j in J1:
            y0, y1 = Y[j] + city.WY[j] / 2, Y[j + 1] - city.WY[j + 1] / 2
            hw, sw = city.WX[i] / 2, city.SX[i]
            if _rect_dist(probe, X[i] - hw - sw, y0, X[i] + hw + sw, y1) <= _NEAR:
                _street(b, ((X[i], y0), (0.0, 1.0)), y1 - y0, hw, sw, _street_style(rng))
    for i in I:
        for j in J:
            wx, wy = city.WX[i], city.WY[j]
            if _rect_dist(probe, X[i] - wx / 2, Y[j] - wy / 2, X[i] + wx / 2, Y[j] + wy / 2) <= _NEAR:
                _intersection(b, X[i], Y[j], wx, wy)
    # block frontages near the drive
    for i in I1:
        for j in J1:
            x0 = X[i] + city.WX[i] / 2 + city.SX[i]
            x1 = X[i + 1] - city.WX[i + 1] / 2 - city.SX[i + 1]
            y0 = Y[j] + city.WY[j] / 2 + city.SY[j]
            y1 = Y[j + 1] - city.WY[j + 1] / 2 - city.SY[j + 1]
            if _rect_dist(probe, x0, y0, x1, y1) > _NEAR:
                continue
            kind = _BLOCK_TYPES[int(rng.choice(len(_BLOCK_TYPES), p=_BLOCK_P))]
            b.bias = rng.dirichlet(np.full(8, 1.5)) * 8 + 0.3  # this block's colour style
            depth = min(35.0, (y1 - y0) / 2)
            side = min(35.0, (x1 - x0) / 2)
            bands = [  # (frame, length, depth, rect for the nearness test)
                (((x0, y0), (1.0, 0.0)), x1 - x0, depth, (x0, y0, x1, y0 + depth)),
                (((x1, y1), (-1.0, 0.0)), x1 - x0, depth, (x0, y1 - depth, x1, y1)),
            ]
            if y1 - y0 > 2 * depth + 6:
                h = y1 - y0 - 2 * depth
                bands += [(((x1, y0 + depth), (0.0, 1.0)), h, side, (x1 - side, y0, x1, y1)),
                          (((x0, y1 - depth), (0.0, -1.0)), h, side, (x0, y0, x0 + side, y1))]
            for f, length_b, d, rect in bands:
                if _rect_dist(probe, *rect) <= _NEAR:
                    _frontage(b, f, length_b, d, kind)
            b.bias = np.ones(8)
    # the drive's z: 1.7 m above the road (the KITTI-360 poses are the vehicle's)
    traj = np.column_stack([traj2, ground(traj2[:, 0], traj2[:, 1]) + 1.7])
    # into the world frame: rotation about z plus an offset
    theta = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    offset = rng.uniform(500, 3000, 2)

    def world(p):
        return np.column_stack([p[:, :2] @ rot.T + offset, p[:, 2]])

    return world(traj), [(label, world(xyz), rgb) for label, xyz, rgb in b.objects]


def _street_style(rng) -> dict:
    return {"lamps": int(rng.choice(3, p=[.25, .45, .3])), "lamp_gap": rng.uniform(20, 35),
            "trees": rng.uniform(0.1, 0.7), "guard_rail": 0.12}


def _scene_objects(traj: np.ndarray, raw) -> list[cons.SceneObject]:
    """Objects in scan order: by 250 m window of the drive (like the KITTI-360 ply files), then
    class in CLASS_TO_LABEL order, then instance id; ids are ``label_id * 100000 + k``."""
    arclen = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1))])
    probe, probe_s = traj[::5, :2], arclen[::5]
    keys = []
    for k, (label, xyz, _) in enumerate(raw):
        c = xyz[:, :2].mean(axis=0)
        window = int(probe_s[np.argmin(np.linalg.norm(probe - c, axis=1))] // 250)
        keys.append((window, sm.CLASS_INDEX[label], k))
    counters: dict[str, int] = {}
    out = []
    for _, _, k in sorted(keys):
        label, xyz, rgb = raw[k]
        counters[label] = counters.get(label, 0) + 1
        out.append(cons.SceneObject(instance_id=sm.KITTI360_LABEL[label] * 100000 + counters[label],
                                    label=label, xyz=xyz, rgb=rgb))
    return out


# ----------------------------------------------------------------------------- datasets

def scene_names() -> list[str]:
    return [name for split in ("train", "val", "test") for name in sm.SPLITS[split]]


def construction_params(preset: Preset) -> cons.ConstructionParams:
    return cons.ConstructionParams(stuff_min=preset.stuff_min, eps=preset.eps)


def _preset(preset: str | Preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[preset]


def _rngs(name: str, seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    ss = np.random.SeedSequence([int(seed), int(sm.short_scene_name(name))])
    city, poses = ss.spawn(2)
    return np.random.default_rng(city), np.random.default_rng(poses)


def city_of_scene(name: str, preset: str | Preset, seed: int
                  ) -> tuple[np.ndarray, list[cons.SceneObject]]:
    """The drive (T, 3) and the whole objects (scene order, world metres) of a synthetic scene."""
    p = _preset(preset)
    length = max(p.min_length, p.length * SCENE_SIZE[sm.short_scene_name(name)])
    traj, raw = _build_city(_rngs(name, seed)[0], length, p.density)
    return traj, _scene_objects(traj, raw)


def generate_scene(name: str, preset: str | Preset, seed: int,
                   stats: Optional[cons.PoseStats] = None) -> sm.Scene:
    """One synthetic scene; deterministic in (name, preset, seed)."""
    traj, objects = city_of_scene(name, preset, seed)
    return cons.build_scene(name, traj, objects, _rngs(name, seed)[1],
                            construction_params(_preset(preset)), stats)


def generate_dataset(out: str | Path, preset: str = "small", seed: int = 0, *,
                     overwrite: bool = False, progress: bool = True) -> tuple[Path, dict]:
    """Build all nine scenes and write them as a dataset; returns (path, counts)."""
    _preset(preset)
    totals = {"scenes": 0, "cells": 0, "poses": 0, "objects": 0, "points": 0}
    stats = cons.PoseStats()

    def scenes() -> Iterator[tuple[str, dict]]:
        from tqdm import tqdm

        for name in tqdm(scene_names(), desc=f"make-synthetic {preset}", unit="scene",
                         disable=not progress, leave=False, file=sys.stderr):
            scene = generate_scene(name, preset, seed, stats)
            arrays, _ = store.validate(store.scene_to_arrays(scene), f"synthetic {name}")
            totals["scenes"] += 1
            totals["cells"] += len(arrays["cell_id"])
            totals["poses"] += len(arrays["pose"])
            totals["objects"] += len(arrays["obj_label"])
            totals["points"] += len(arrays["obj_xyz"])
            yield name, arrays

    extra = {"generator": {"preset": preset, "seed": int(seed), "version": GENERATOR_VERSION}}
    path = store.write_dataset(out, scenes(), source="synthetic", extra=extra, overwrite=overwrite)
    totals.update(dataclasses.asdict(stats))
    return path, totals


def cli_make_synthetic(args) -> int:
    """``mambaplace make-synthetic --preset P --seed S --out DIR [--overwrite]``."""
    t0 = time.time()
    path, c = generate_dataset(args.out, args.preset, args.seed, overwrite=args.overwrite,
                               progress=sys.stderr.isatty())
    print(f"wrote {path}: preset {args.preset}, seed {args.seed}, {c['scenes']} scenes, "
          f"{c['cells']} cells, {c['poses']} poses, {c['objects']} objects, {c['points']} points "
          f"in {time.time() - t0:.1f}s")
    return 0
