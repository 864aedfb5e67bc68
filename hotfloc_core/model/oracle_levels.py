"""Hand-built level pyramids with oracle features, to test and benchmark the registration head
without a trained backbone (``RegistrationHead.register(..., ideal=True)``).

``voxel_pyramid`` groups points in nested voxel grids and links each octant to its parent like the
octree does. Oracle fine features identify a point (or a world position) in both clouds; coarser
features are the L2-normalised mean of their points' features.
"""

from __future__ import annotations

import numpy as np
import torch

from hotfloc_core.types import LevelFeatures


def _segment_mean(values: np.ndarray, inverse: np.ndarray, k: int) -> np.ndarray:
    """Mean of rows of ``values`` (N, d) per segment id ``inverse`` (N,) in [0, k)."""
    count = np.bincount(inverse, minlength=k).astype(np.float64)[:, None]
    sums = np.stack([np.bincount(inverse, values[:, i], k) for i in range(values.shape[1])], 1)
    return sums / np.maximum(count, 1.0)


def voxel_pyramid(points: np.ndarray, voxel_sizes: list[float], feats: np.ndarray,
                  fine_is_points: bool = False) -> list[LevelFeatures]:
    """Nested voxel levels, fine -> coarse, over ``points`` (N, 3) metres (body frame).

    voxel_sizes: metres per voxel level, each an integer multiple of the previous one.
    feats: (N, d) per-point features; the finest level gets the voxel mean (or the points' own
    features when ``fine_is_points``, where level 0 is the points themselves and voxel_sizes
    define levels 1..). Coarser levels get the L2-normalised mean of their points' features.
    Returns LevelFeatures with float32 xyz/feats, int64 parent (-1 at the coarsest), batch 0.
    """
    pts = np.asarray(points, dtype=np.float64)
    f = np.asarray(feats, dtype=np.float64)
    origin = pts.min(0) - 1e-6
    inverses = [np.arange(len(pts))] if fine_is_points else []
    for size in voxel_sizes:
        keys = np.floor((pts - origin) / size).astype(np.int64)
        inverses.append(np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1))
    out = []
    for s, inv in enumerate(inverses):
        k = int(inv.max()) + 1
        xyz = _segment_mean(pts, inv, k)
        lf = _segment_mean(f, inv, k)
        if s > 0:
            lf = lf / np.maximum(np.linalg.norm(lf, axis=1, keepdims=True), 1e-12)
        parent = np.full(k, -1, dtype=np.int64)
        if s + 1 < len(inverses):
            parent[inv] = inverses[s + 1]
        out.append(LevelFeatures(
            torch.as_tensor(xyz, dtype=torch.float32), torch.as_tensor(lf, dtype=torch.float32),
            torch.as_tensor(parent), torch.zeros(k, dtype=torch.long)))
    return out


def random_fourier_features(xyz_world: np.ndarray, dim: int, length_scale_m: float,
                            seed: int = 0, scale: float = 1.0) -> np.ndarray:
    """Oracle features of world positions: (N, 3) -> (N, dim) with
    f(x).f(y) ~= scale^2 exp(-|x - y|^2 / (2 l^2)); the same seed gives the same features in both
    clouds, so nearby world points match."""
    rng = np.random.default_rng(seed)
    B = rng.normal(scale=1.0 / length_scale_m, size=(3, dim // 2))
    proj = np.asarray(xyz_world, dtype=np.float64) @ B
    return scale * np.concatenate([np.cos(proj), np.sin(proj)], 1) / np.sqrt(dim // 2)


def toy_forest(rng: np.random.Generator, num_trees: int = 40, size_m: float = 40.0,
               ground_points: int = 800) -> np.ndarray:
    """(N, 3) float64 world points of a toy forest: trunk rings, crowns, rough ground."""
    parts = []
    for _ in range(num_trees):
        c = rng.uniform(-size_m / 2, size_m / 2, 2)
        h = rng.uniform(5.0, 15.0)
        z, a = rng.uniform(0.0, h, 40), rng.uniform(0.0, 2 * np.pi, 40)
        parts.append(np.stack([c[0] + 0.3 * np.cos(a), c[1] + 0.3 * np.sin(a), z], 1))
        parts.append(rng.normal(size=(30, 3)) * [2.0, 2.0, 1.5] + [c[0], c[1], h])
    g = rng.uniform(-size_m / 2, size_m / 2, (ground_points, 2))
    parts.append(np.c_[g, rng.normal(0.0, 0.2, ground_points)])
    return np.concatenate(parts)


def oracle_pair(seed: int, noise_m: float = 0.02, crop: float = 0.3, feat_dim: int = 32,
                feat_scale: float = 4.0, voxel_sizes: tuple[float, float] = (3.0, 9.0),
                max_angle_rad: float = np.pi
                ) -> tuple[list[LevelFeatures], list[LevelFeatures], np.ndarray]:
    """A (query, candidate) pair of a toy forest with identity oracle features.

    Both clouds see the same world points (query drops the ``crop`` fraction with the largest
    world x, the candidate the fraction with the smallest), each in its own random body frame,
    with independent Gaussian noise ``noise_m``. Every world point has a random feature of norm
    ``feat_scale`` shared by both clouds; the fine level is the points themselves.
    Returns (query_levels, cand_levels, T_cand_query (4, 4) float64).
    """
    from hotfloc_core.geometry import apply, invert, make_transform, random_rotation

    rng = np.random.default_rng(seed)
    world = toy_forest(rng)
    ids = rng.normal(size=(len(world), feat_dim))
    ids *= feat_scale / np.linalg.norm(ids, axis=1, keepdims=True)
    x = world[:, 0]
    sel_q, sel_c = x < np.quantile(x, 1.0 - crop), x > np.quantile(x, crop)
    T_wq = make_transform(random_rotation(rng, max_angle_rad), rng.uniform(-10, 10, 3))
    T_wc = make_transform(random_rotation(rng, max_angle_rad), rng.uniform(-10, 10, 3))
    q = apply(invert(T_wq), world[sel_q]) + rng.normal(0.0, noise_m, (int(sel_q.sum()), 3))
    c = apply(invert(T_wc), world[sel_c]) + rng.normal(0.0, noise_m, (int(sel_c.sum()), 3))
    levels_q = voxel_pyramid(q, list(voxel_sizes), ids[sel_q], fine_is_points=True)
    levels_c = voxel_pyramid(c, list(voxel_sizes), ids[sel_c], fine_is_points=True)
    return levels_q, levels_c, invert(T_wc) @ T_wq
