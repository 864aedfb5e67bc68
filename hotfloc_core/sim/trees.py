"""Procedural tree, shrub, log and rock models emitted as primitives (map frame, metres).

Trees: a bent, leaning, tapered trunk; species-specific branches; foliage as clumps of small
cards (porous crowns that LiDAR partly penetrates). Species: ``eucalypt`` (tall, clumpy sparse
crown on a few big limbs), ``pine`` (plantation radiata: whorls, conical crown, dead stubs
below), ``conifer`` (dense cone to near the ground), ``broadleaf`` (forked trunk, ellipsoid
crown), ``snag`` (dead, broken top), ``mtree`` (decimated modular-tree branching, see
``mtree_library``). Every tree draws its geometry from its own seed, so an unchanged tree is
identical in every session.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hotfloc_core.sim.meshes import Primitives


@dataclass
class TreeSpec:
    x: float
    y: float
    z: float                      # ground height at the trunk base
    species: str
    height: float
    trunk_r: float
    lean_az: float                # radians
    lean: float                   # radians from vertical
    seed: int
    crown_scale: float = 1.0
    foliage_keep: float = 1.0
    state: str = 'standing'       # standing | fallen | cut
    leaf_scale: float = 1.0       # foliage card size multiplier (crown porosity)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _direction(az: np.ndarray, elev: np.ndarray) -> np.ndarray:
    """Unit vectors (M, 3) from azimuth and elevation above horizontal (radians)."""
    ce = np.cos(elev)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(elev)], -1)


def _trunk(t: TreeSpec, rng: np.random.Generator, height: float, segments: int = 5
           ) -> tuple[np.ndarray, np.ndarray]:
    """Trunk polyline (segments+1, 3) and radii; base sunk 0.3 m into the ground."""
    axis = np.array([np.sin(t.lean) * np.cos(t.lean_az), np.sin(t.lean) * np.sin(t.lean_az),
                     np.cos(t.lean)])
    pts = [np.array([t.x, t.y, t.z - 0.3])]
    step = (height + 0.3) / segments
    d = axis.copy()
    for _ in range(segments):
        d = _unit(d + rng.normal(0.0, 0.06, size=3) * np.array([1, 1, 0.2]))
        pts.append(pts[-1] + step * d)
    pts = np.array(pts)
    f = np.linspace(0.0, 1.0, segments + 1)
    radii = t.trunk_r * (1.0 - 0.85 * f ** 0.9)
    radii[0] *= 1.25  # root flare
    return pts, radii


def _along(pts: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Points (M, 3) at fractions f (M,) of a polyline (K, 3) by arclength."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = f * s[-1]
    return np.stack([np.interp(q, s, pts[:, i]) for i in range(3)], -1)


def _ellipsoid(rng: np.random.Generator, n: int, centre: np.ndarray, radii: np.ndarray,
               shell: float = 0.5) -> np.ndarray:
    """n points in an ellipsoid, biased to the outside (``shell`` -> 0 = surface only)."""
    d = _unit(rng.normal(size=(n, 3)))
    r = rng.uniform(0, 1, size=(n, 1)) ** shell
    return centre + d * r * radii


def _cards(p: Primitives, rng: np.random.Generator, centres: np.ndarray, size: float,
           keep: float) -> None:
    if keep < 1.0:
        centres = centres[rng.uniform(size=len(centres)) < keep]
    elif keep > 1.0:  # denser crowns: extra cards jittered around existing ones
        extra = centres[rng.uniform(size=len(centres)) < keep - 1.0]
        centres = np.concatenate([centres, extra + rng.normal(0.0, 0.3, size=extra.shape)])
    if len(centres):
        p.add_cards(centres, size * rng.uniform(0.7, 1.3, size=len(centres)), rng)


def add_tree(p: Primitives, t: TreeSpec, density: float = 1.0) -> None:
    """Append tree ``t`` to ``p`` (``density`` scales the foliage card count)."""
    rng = np.random.default_rng(t.seed)
    if t.state == 'cut':
        stump_h = rng.uniform(0.2, 0.6)
        p.add_segments([t.x, t.y, t.z - 0.2], [t.x, t.y, t.z + stump_h], t.trunk_r * 1.1,
                       t.trunk_r)
        return
    if t.state == 'fallen':
        _fallen(p, t, rng)
        return
    build = {'eucalypt': _eucalypt, 'pine': _pine, 'conifer': _conifer,
             'broadleaf': _broadleaf, 'snag': _snag, 'mtree': _mtree}[t.species]
    build(p, t, rng, density * t.foliage_keep)


def _eucalypt(p: Primitives, t: TreeSpec, rng: np.random.Generator, keep: float) -> None:
    pts, radii = _trunk(t, rng, t.height)
    p.add_segments(pts[:-1], pts[1:], radii[:-1], radii[1:])
    n = int(rng.integers(4, 9))
    f = np.sort(rng.uniform(0.45, 0.9, size=n))
    base = _along(pts, f)
    az = rng.uniform(0, 2 * np.pi, size=n)
    elev = np.radians(rng.uniform(25, 65, size=n))
    length = t.height * rng.uniform(0.18, 0.35, size=n) * t.crown_scale
    tip = base + _direction(az, elev) * length[:, None]
    r_b = t.trunk_r * rng.uniform(0.25, 0.45, size=n)
    p.add_segments(base, tip, r_b, r_b * 0.4)
    # Each limb forks into 2-3 twigs ending in a foliage clump (all limbs at once).
    k = rng.integers(2, 4, size=n)
    li = np.repeat(np.arange(n), k)
    m = len(li)
    taz = az[li] + rng.normal(0, 0.7, size=m)
    tel = np.clip(elev[li] + rng.normal(0, 0.35, size=m), 0.1, 1.4)
    ends = tip[li] + _direction(taz, tel) * (length[li] * rng.uniform(0.35, 0.6, size=m))[:, None]
    p.add_segments(tip[li], ends, r_b[li] * 0.4, 0.02)
    rad = t.crown_scale * rng.uniform(1.0, 2.4, size=(m, 1)) * np.array([[1.0, 1.0, 0.55]])
    scale = min(max(t.height / 25, 0.6), 1.5)
    counts = (rng.integers(10, 26, size=m) * scale).astype(int)
    c = np.repeat(ends, counts, 0)
    r = np.repeat(rad, counts, 0)
    d = _unit(rng.normal(size=(len(c), 3)))
    pts = c + d * rng.uniform(0, 1, size=(len(c), 1)) ** 0.6 * r
    _cards(p, rng, pts, 0.4 * t.leaf_scale, keep)
    # A few epicormic shoots on the trunk.
    m = int(rng.integers(0, 6))
    if m:
        c = _along(pts, rng.uniform(0.15, 0.6, size=m)) + rng.normal(0, 0.3, size=(m, 3))
        _cards(p, rng, c, 0.3 * t.leaf_scale, keep)


def _pine(p: Primitives, t: TreeSpec, rng: np.random.Generator, keep: float) -> None:
    pts, radii = _trunk(t, rng, t.height, segments=4)
    p.add_segments(pts[:-1], pts[1:], radii[:-1], radii[1:])
    crown_base = rng.uniform(0.45, 0.65)
    spacing = rng.uniform(0.55, 0.85) / t.height
    whorls = np.arange(0.12, 0.98, spacing)
    # Dead whorls below the live crown survive as stubs half of the time.
    live = whorls >= crown_base
    whorls = whorls[live | (rng.uniform(size=len(whorls)) < 0.5)]
    live = whorls >= crown_base
    if len(whorls) == 0:
        return
    k = rng.integers(3, 6, size=len(whorls))
    wi = np.repeat(np.arange(len(whorls)), k)
    slot = np.arange(len(wi)) - np.repeat(np.cumsum(k) - k, k)
    az = (rng.uniform(0, 2 * np.pi, size=len(whorls))[wi] + slot * 2 * np.pi / k[wi]
          + rng.normal(0, 0.3, size=len(wi)))
    f = whorls[wi]
    alive = live[wi]
    rel = np.clip((f - crown_base) / (1.0 - crown_base), 0.0, 1.0)
    l_max = t.height * rng.uniform(0.13, 0.18) * t.crown_scale
    ln = np.where(alive, l_max * (1.0 - rel) ** 0.8 * rng.uniform(0.7, 1.1, size=len(wi)) + 0.3,
                  rng.uniform(0.2, 0.7, size=len(wi)))
    elev = np.radians(np.where(alive, rng.uniform(-10, 25, size=len(wi)),
                               rng.uniform(-15, 10, size=len(wi))))
    base = _along(pts, f)
    ends = base + _direction(az, elev) * ln[:, None]
    p.add_segments(base, ends, 0.03, 0.01)
    # Needle clumps along the live branches, one per ~0.8 m.
    n_cards = np.where(alive, np.maximum(1, (ln / 0.8).astype(int)), 0)
    bi = np.repeat(np.arange(len(wi)), n_cards)
    if len(bi):
        q = rng.uniform(0.3, 1.0, size=len(bi))[:, None]
        c = base[bi] + (ends[bi] - base[bi]) * q + rng.normal(0, 0.2, (len(bi), 3))
        _cards(p, rng, c, 0.45 * t.leaf_scale, keep)


def _conifer(p: Primitives, t: TreeSpec, rng: np.random.Generator, keep: float) -> None:
    pts, radii = _trunk(t, rng, t.height, segments=4)
    p.add_segments(pts[:-1], pts[1:], radii[:-1], radii[1:])
    base_f = rng.uniform(0.03, 0.2)
    r_max = t.height * rng.uniform(0.16, 0.24) * t.crown_scale
    n = int(250 * min(t.height / 15, 2.0))
    f = rng.uniform(base_f, 1.0, size=n) ** 0.8
    c = _along(pts, f)
    rad = r_max * (1.0 - (f - base_f) / (1.0 - base_f)) * rng.uniform(0.3, 1.0, size=n) ** 0.5
    az = rng.uniform(0, 2 * np.pi, size=n)
    c = c + np.stack([rad * np.cos(az), rad * np.sin(az), -0.3 * rad], -1)
    _cards(p, rng, c, 0.35 * t.leaf_scale, keep)
    k = max(4, n // 12)
    sel = rng.choice(n, size=k, replace=False)
    p.add_segments(_along(pts, f[sel]), c[sel], 0.03, 0.01)


def _broadleaf(p: Primitives, t: TreeSpec, rng: np.random.Generator, keep: float) -> None:
    fork = rng.uniform(0.3, 0.55)
    pts, radii = _trunk(t, rng, t.height * fork, segments=3)
    p.add_segments(pts[:-1], pts[1:], radii[:-1], radii[1:])
    top = pts[-1]
    crown_h = t.height * (1 - fork)
    k = int(rng.integers(2, 5))
    az = rng.uniform(0, 2 * np.pi) + np.arange(k) * 2 * np.pi / k
    elev = np.radians(rng.uniform(45, 75, size=k))
    ends = top + _direction(az, elev) * (crown_h * rng.uniform(0.5, 0.8, size=k))[:, None]
    p.add_segments(np.repeat(top[None], k, 0), ends, radii[-1] * 0.7, radii[-1] * 0.25)
    shape = rng.choice(['ellipsoid', 'sphere', 'flat'])
    hr = crown_h * {'ellipsoid': 0.45, 'sphere': 0.55, 'flat': 0.7}[shape] * t.crown_scale
    vr = crown_h * {'ellipsoid': 0.45, 'sphere': 0.5, 'flat': 0.3}[shape] * t.crown_scale
    centre = top + np.array([0, 0, crown_h * 0.55])
    n = int(rng.integers(180, 320) * min(max(t.height / 14, 0.5), 1.6))
    pts = _ellipsoid(rng, n, centre, np.array([hr, hr, vr]), 0.35)
    _cards(p, rng, pts, 0.4 * t.leaf_scale, keep)
    # Secondary branches from the leaders into the crown.
    m = 3 * k
    b0 = np.repeat(top[None], m, 0) + (np.repeat(ends - top, 3, 0) * rng.uniform(
        0.3, 0.9, size=(m, 1)))
    b1 = b0 + _direction(rng.uniform(0, 2 * np.pi, m), np.radians(rng.uniform(0, 50, m))) * \
        (hr * rng.uniform(0.4, 0.8, size=(m, 1)))
    p.add_segments(b0, b1, 0.05, 0.015)


def _snag(p: Primitives, t: TreeSpec, rng: np.random.Generator, keep: float) -> None:
    h = t.height * rng.uniform(0.35, 0.9)
    pts, radii = _trunk(t, rng, h, segments=4)
    radii = np.maximum(radii, t.trunk_r * 0.3)
    p.add_segments(pts[:-1], pts[1:], radii[:-1], radii[1:])
    n = int(rng.integers(1, 6))
    base = _along(pts, rng.uniform(0.4, 0.95, size=n))
    d = _direction(rng.uniform(0, 2 * np.pi, n), np.radians(rng.uniform(-20, 50, n)))
    p.add_segments(base, base + d * rng.uniform(0.5, 3.0, size=(n, 1)), t.trunk_r * 0.25, 0.03)


def _fallen(p: Primitives, t: TreeSpec, rng: np.random.Generator) -> None:
    """A fallen tree: the trunk lying on the ground towards its lean, plus a stump."""
    length = t.height * rng.uniform(0.5, 0.9)
    az = t.lean_az
    base = np.array([t.x, t.y, t.z + t.trunk_r * 0.6])
    tip = base + length * np.array([np.cos(az), np.sin(az), 0.0])
    p.add_segments(base, tip, t.trunk_r, t.trunk_r * 0.3)
    p.add_segments([t.x, t.y, t.z - 0.2], [t.x, t.y, t.z + 0.4], t.trunk_r * 1.1, t.trunk_r)
    n = int(rng.integers(2, 8))
    b = base + (tip - base) * rng.uniform(0.4, 1.0, size=(n, 1))
    d = _direction(rng.uniform(0, 2 * np.pi, n), np.radians(rng.uniform(10, 70, n)))
    p.add_segments(b, b + d * rng.uniform(0.5, 2.5, size=(n, 1)), 0.05, 0.015)


def add_shrubs(p: Primitives, rng: np.random.Generator, base: np.ndarray,
               heights: np.ndarray) -> None:
    """Undergrowth: ellipsoids of small cards on the ground at base (M, 3), heights (M,)."""
    if len(base) == 0:
        return
    counts = np.clip(heights * 25, 6, 60).astype(int)
    rad = np.column_stack([heights * rng.uniform(0.4, 0.9, size=len(heights))] * 2
                          + [heights / 2])
    centre = base + np.column_stack([np.zeros((len(base), 2)), heights / 2])
    c = np.repeat(centre, counts, 0)
    r = np.repeat(rad, counts, 0)
    d = _unit(rng.normal(size=(len(c), 3)))
    pts = c + d * rng.uniform(0, 1, size=(len(c), 1)) ** 0.7 * r
    sizes = np.repeat(0.22 + 0.05 * heights, counts) * rng.uniform(0.7, 1.3, size=len(c))
    p.add_cards(pts, sizes, rng)
    tall = heights > 1.0
    if tall.any():
        b = np.repeat(base[tall], 3, 0)
        h = np.repeat(heights[tall], 3)
        rr = np.repeat(rad[tall, 0], 3)
        top = b + np.column_stack([rng.normal(0, 1, (len(b), 2)) * rr[:, None] / 2, h * 0.9])
        p.add_segments(b, top, 0.02, 0.01)


def add_log(p: Primitives, rng: np.random.Generator, x: float, y: float, z0: float,
            z1_fn) -> None:
    """A dead log lying on the ground (z1_fn(xy) gives the ground at the far end)."""
    length = rng.uniform(1.5, 8.0)
    r = rng.uniform(0.08, 0.35)
    az = rng.uniform(0, 2 * np.pi)
    x1, y1 = x + length * np.cos(az), y + length * np.sin(az)
    z1 = float(z1_fn(np.array([[x1, y1]]))[0])
    p.add_segments([x, y, z0 + r * 0.7], [x1, y1, z1 + r * 0.7], r, r * 0.8, )


def add_rock(p: Primitives, rng: np.random.Generator, x: float, y: float, z: float) -> None:
    r = rng.uniform(0.2, 1.2) * np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.4, 0.8)])
    p.add_blobs([x, y, z + r[2] * 0.3], r, rng)


_MTREE_LIBRARY: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
MTREE_LIBRARY_SIZE = 6


def mtree_library() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A few modular-tree (``m_tree``) branched skeleton meshes, built once per process.

    Each entry: vertices (V, 3) float32 scaled to unit height (base at the origin, z up),
    triangles (F, 3) int64 (vertex-clustered to ~1/5 of the original), and candidate foliage
    points (K, 3) on the outer branches (unit-height frame). Seeds are fixed: deterministic.
    """
    if _MTREE_LIBRARY:
        return _MTREE_LIBRARY
    import m_tree
    import open3d as o3d

    for k in range(MTREE_LIBRARY_SIZE):
        trunk = m_tree.TrunkFunction()
        trunk.seed = 11 + 7 * k
        trunk.resolution = 1.0
        branch = m_tree.BranchFunction()
        branch.seed = 12 + 7 * k
        branch.resolution = 1.0
        trunk.add_child(branch)
        tree = m_tree.Tree()
        tree.set_trunk_function(trunk)
        tree.execute_functions()
        mesher = m_tree.ManifoldMesher()
        mesher.radial_n_points = 4
        mesher.smooth_iterations = 0
        mesh = mesher.mesh_tree(tree)
        v = np.asarray(mesh.get_vertices(), np.float64).reshape(-1, 3)
        quads = np.asarray(mesh.get_polygons(), np.int64).reshape(-1, 4)
        tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                       o3d.utility.Vector3iVector(tri.astype(np.int32)))
        o3 = o3.simplify_vertex_clustering(0.12)
        v = np.asarray(o3.vertices)
        f = np.asarray(o3.triangles, np.int64)
        v = v - np.array([0.0, 0.0, v[:, 2].min()])
        v = v / max(v[:, 2].max(), 1e-6)
        radial = np.linalg.norm(v[:, :2], axis=1)
        tips = v[(v[:, 2] > 0.35) & (radial > 0.08)]
        if len(tips) > 400:
            tips = tips[np.random.default_rng(k).choice(len(tips), 400, replace=False)]
        _MTREE_LIBRARY.append((v.astype(np.float32), f, tips.astype(np.float32)))
    return _MTREE_LIBRARY


def _mtree(p: Primitives, t: TreeSpec, rng: np.random.Generator, keep: float) -> None:
    """A modular-tree skeleton instance (random library entry, scale, yaw) + foliage cards."""
    lib = mtree_library()
    k = int(rng.integers(len(lib)))
    yaw = rng.uniform(0, 2 * np.pi)
    # m_tree crowns are ~0.9 of the height wide: squash horizontally a little at random.
    wide = rng.uniform(0.6, 1.0) * t.crown_scale
    p.add_instance(k, np.array([t.height * wide, t.height * wide, t.height]), yaw,
                   np.array([t.x, t.y, t.z - 0.2]))
    tips = lib[k][2]
    n = min(len(tips), int(rng.integers(120, 260)))
    sel = tips[rng.choice(len(tips), n, replace=False)]
    c, s = np.cos(yaw), np.sin(yaw)
    local = sel * np.array([t.height * wide, t.height * wide, t.height])
    world = np.column_stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1],
                             local[:, 2]]) + np.array([t.x, t.y, t.z - 0.2])
    _cards(p, rng, world + rng.normal(0, 0.4, size=world.shape), 0.4 * t.leaf_scale, keep)
