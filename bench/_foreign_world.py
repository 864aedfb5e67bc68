"""An independent forest world for ``bench/foreign_forest.py``: own tree models, terrain,
sensors and sessions, sharing no code with ``hotfloc_core.sim`` (only open3d's ray caster).

Meshes are (vertices (V, 3) float32 metres, faces (F, 3) int64) in the world frame (z up).
Tree families: ``spruce`` (tapered trunk, whorls of drooping branches with needle cards to a
conical crown), ``birch`` (leaning trunk, upward limbs, leaf cards in a few ellipsoid lobes;
leaf-off in winter), ``oak`` (short trunk, wide flat crown of lobes; leaf-off in winter),
``snag`` (broken dead trunk). Ground clutter: shrubs (leaf clusters), fallen logs, boulders.
Terrain: a sum of random plane waves plus a slope, as a 1 m grid mesh.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DECIDUOUS = ('birch', 'oak')


@dataclass
class Mesh:
    verts: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    count: int = 0

    def add(self, v: np.ndarray, f: np.ndarray) -> None:
        self.verts.append(np.asarray(v, np.float32))
        self.faces.append(np.asarray(f, np.int64) + self.count)
        self.count += len(v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self.verts), np.concatenate(self.faces)


class Terrain:
    """z(x, y) = slope . (x, y) + sum_i a_i sin(k_i . (x, y) + phi_i)."""

    def __init__(self, rng: np.random.Generator, relief_m: float) -> None:
        n = 5
        self.amp = relief_m * rng.uniform(0.2, 1.0, n) / np.arange(1, n + 1) ** 0.5
        wavelength = rng.uniform(15.0, 90.0, n)
        theta = rng.uniform(0, 2 * np.pi, n)
        self.k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
        self.phi = rng.uniform(0, 2 * np.pi, n)
        self.slope = rng.normal(0, 0.03, 2)

    def z(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return xy @ self.slope + (np.sin(xy @ self.k.T + self.phi) * self.amp).sum(1)

    def mesh(self, lo: np.ndarray, hi: np.ndarray, mesh: Mesh, step: float = 1.0) -> None:
        xs, ys = np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step)
        gx, gy = np.meshgrid(xs, ys, indexing='ij')
        xy = np.stack([gx.ravel(), gy.ravel()], 1)
        v = np.column_stack([xy, self.z(xy)])
        nx, ny = len(xs), len(ys)
        i = np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None]
        i = i.ravel()
        f = np.concatenate([np.stack([i, i + ny, i + 1], 1),
                            np.stack([i + 1, i + ny, i + ny + 1], 1)])
        mesh.add(v, f)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to ``axis`` and to each other."""
    a = axis / np.linalg.norm(axis)
    t = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(a, t)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def frustum(mesh: Mesh, p0, p1, r0: float, r1: float, sides: int) -> None:
    """Open truncated cone from p0 (radius r0) to p1 (radius r1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    u, w = _frame(p1 - p0)
    ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w
    v = np.concatenate([p0 + r0 * ring, p1 + r1 * ring])
    j = np.arange(sides)
    k = (j + 1) % sides
    f = np.concatenate([np.stack([j, k, j + sides], 1), np.stack([k, k + sides, j + sides], 1)])
    mesh.add(v, f)


def cards(mesh: Mesh, centres: np.ndarray, size: float, rng: np.random.Generator) -> None:
    """One randomly oriented triangle (edge ~size) per centre: leaves or needle tufts."""
    n = len(centres)
    if n == 0:
        return
    e1 = rng.normal(size=(n, 3))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(e1, rng.normal(size=(n, 3)))
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True) + 1e-9
    s = size * rng.uniform(0.6, 1.4, (n, 1))
    v = np.stack([centres, centres + s * e1, centres + s * e2], 1).reshape(-1, 3)
    mesh.add(v, np.arange(3 * n).reshape(n, 3))


def _polyline_trunk(mesh, base, height, r_base, lean, rng, segments=6, top_ratio=0.25):
    """Trunk as chained frusta with a leaning random walk; returns the axis points."""
    pts = [np.asarray(base, float)]
    direction = np.array([lean[0], lean[1], 1.0])
    for _ in range(segments):
        direction = direction + np.append(rng.normal(0, 0.04, 2), 0.0)
        step = direction / np.linalg.norm(direction) * height / segments
        pts.append(pts[-1] + step)
    radii = r_base * np.linspace(1.0, top_ratio, segments + 1)
    for s in range(segments):
        frustum(mesh, pts[s], pts[s + 1], radii[s], radii[s + 1], 8)
    return np.array(pts), radii


def spruce(mesh, base, rng, leaf_on=True, scale=1.0):
    h = rng.uniform(12, 28) * scale
    r = rng.uniform(0.12, 0.3) * scale
    axis, _ = _polyline_trunk(mesh, base, h, r, rng.normal(0, 0.02, 2), rng, top_ratio=0.08)
    crown_base = rng.uniform(0.15, 0.5) * h
    crown_r = rng.uniform(1.5, 3.5) * scale
    tufts = []
    z = crown_base
    while z < h * 0.97:
        frac = (h - z) / (h - crown_base)
        length = crown_r * frac ** 0.9 + 0.2
        root = axis[0] + (axis[-1] - axis[0]) * (z / h)
        phase = rng.uniform(0, 2 * np.pi)
        for b in range(int(rng.integers(4, 8))):
            az = phase + 2 * np.pi * b / 6 + rng.normal(0, 0.2)
            droop = np.radians(rng.uniform(-35, 5))
            d = np.array([np.cos(az) * np.cos(droop), np.sin(az) * np.cos(droop), np.sin(droop)])
            tip = root + length * d
            frustum(mesh, root, tip, 0.03 * scale, 0.01, 3)
            if leaf_on:   # evergreen: the needles stay in every season
                t = rng.uniform(0.2, 1.0, (int(6 + 10 * frac), 1))
                tufts.append(root + t * (tip - root) + rng.normal(0, 0.15, (len(t), 3)))
        z += rng.uniform(0.35, 0.7)
    if tufts:
        cards(mesh, np.concatenate(tufts), 0.25, rng)


def _lobed_crown(mesh, centre, radii, lobes, density, rng, leaf_on, limb_from):
    """Limbs from ``limb_from`` to each lobe; leaf cards inside the lobes when leaf-on."""
    leaves = []
    for _ in range(lobes):
        c = centre + rng.normal(0, 1, 3) * radii * np.array([0.6, 0.6, 0.35])
        rr = radii * rng.uniform(0.4, 0.7)
        frustum(mesh, limb_from, c, 0.06, 0.02, 4)
        for _ in range(int(rng.integers(2, 5))):   # twigs, visible leaf-off
            tip = c + rng.normal(0, 1, 3) * rr
            frustum(mesh, c, tip, 0.02, 0.008, 3)
        if leaf_on:
            n = int(density * np.prod(rr))
            u = rng.normal(size=(n, 3))
            u *= (rng.uniform(size=(n, 1)) ** (1 / 3)) / np.linalg.norm(u, axis=1, keepdims=True)
            leaves.append(c + u * rr)
    if leaves:
        cards(mesh, np.concatenate(leaves), 0.14, rng)


def _broadleaf(mesh, base, rng, leaf_on, scale, height, radius, lean_sd, trunk_frac, segments,
               top_ratio, crown_xy, crown_z, crown_jitter, lift, lobes, density):
    """Trunk to ``trunk_frac`` of the height, then a crown of lobes above its top."""
    h = rng.uniform(*height) * scale
    r = rng.uniform(*radius) * scale
    axis, _ = _polyline_trunk(mesh, base, h * trunk_frac, r, rng.normal(0, lean_sd, 2), rng,
                              segments=segments, top_ratio=top_ratio)
    top = axis[-1]
    crown = np.array([crown_xy, crown_xy, h * crown_z]) * rng.uniform(*crown_jitter) * scale
    _lobed_crown(mesh, top + np.array([0, 0, crown[2] * lift]), crown,
                 int(rng.integers(*lobes)), density, rng, leaf_on, top)


def birch(mesh, base, rng, leaf_on=True, scale=1.0):
    _broadleaf(mesh, base, rng, leaf_on, scale, (9, 20), (0.08, 0.2), 0.08, 0.7, 6, 0.4, 2.0,
               0.25, (0.7, 1.3), 0.6, (4, 8), 90.0)


def oak(mesh, base, rng, leaf_on=True, scale=1.0):
    _broadleaf(mesh, base, rng, leaf_on, scale, (8, 16), (0.2, 0.45), 0.03, 0.4, 3, 0.7, 4.5,
               0.3, (0.7, 1.2), 0.8, (6, 11), 45.0)


def snag(mesh, base, rng, leaf_on=True, scale=1.0):
    h = rng.uniform(3, 12) * scale
    _polyline_trunk(mesh, base, h, rng.uniform(0.12, 0.35), rng.normal(0, 0.06, 2), rng,
                    segments=3, top_ratio=0.7)


TREES = {'spruce': spruce, 'birch': birch, 'oak': oak, 'snag': snag}


def shrub(mesh, base, rng, leaf_on=True):
    rr = rng.uniform(0.4, 1.4, 3) * np.array([1, 1, 0.7])
    n = int(60 * np.prod(rr) * (1.0 if leaf_on else 0.25)) + 5
    u = rng.normal(size=(n, 3))
    u *= (rng.uniform(size=(n, 1)) ** (1 / 3)) / np.linalg.norm(u, axis=1, keepdims=True)
    cards(mesh, base + np.array([0, 0, rr[2]]) + u * rr, 0.18, rng)


def log_(mesh, base, rng, terrain):
    az = rng.uniform(0, np.pi)
    length = rng.uniform(2, 8)
    d = np.array([np.cos(az), np.sin(az), 0.0]) * length / 2
    r = rng.uniform(0.12, 0.3)
    a, b = base - d, base + d
    a[2] = terrain.z(a[:2])[0] + r * 0.8
    b[2] = terrain.z(b[:2])[0] + r * 0.8
    frustum(mesh, a, b, r, r * 0.8, 7)


def boulder(mesh, base, rng):
    """An irregular octahedron-derived blob."""
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5],
                  [0, 3, 5]])
    mid = {}
    faces = []
    verts = list(v)
    for a, b, c in f:        # one subdivision
        ids = []
        for p, q in ((a, b), (b, c), (c, a)):
            key = (min(p, q), max(p, q))
            if key not in mid:
                mid[key] = len(verts)
                verts.append((verts[p] + verts[q]) / 2)
            ids.append(mid[key])
        ab, bc, ca = ids
        faces += [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]
    verts = np.array(verts)
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    radii = rng.uniform(0.3, 1.2) * rng.uniform(0.6, 1.0, 3)
    verts = verts * radii * rng.uniform(0.85, 1.15, (len(verts), 1))
    mesh.add(verts + base, np.array(faces))
