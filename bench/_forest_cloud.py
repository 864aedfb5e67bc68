"""Forest-like synthetic submaps for benchmarks (trunks, canopy blobs, ground, clutter)."""

from __future__ import annotations

import numpy as np


def forest_submap(num_points: int, radius_m: float = 30.0, seed: int = 0) -> np.ndarray:
    """(num_points, 3) float32 metres, body frame, inside a ``radius_m`` disc around the origin."""
    rng = np.random.default_rng(seed)
    n_ground, n_trunk = num_points // 4, num_points // 4
    n_canopy = num_points // 3
    n_clutter = num_points - n_ground - n_trunk - n_canopy
    r = radius_m * np.sqrt(rng.random(n_ground))
    a = rng.random(n_ground) * 2 * np.pi
    ground = np.stack([r * np.cos(a), r * np.sin(a),
                       0.3 * np.sin(r * np.cos(a) / 7) + rng.normal(0, 0.05, n_ground)], 1)
    trees = rng.uniform(-radius_m, radius_m, (60, 2))
    trees = trees[np.linalg.norm(trees, axis=1) < radius_m]
    tid = rng.integers(0, len(trees), n_trunk)
    ang = rng.random(n_trunk) * 2 * np.pi
    trunk = np.stack([trees[tid, 0] + 0.25 * np.cos(ang), trees[tid, 1] + 0.25 * np.sin(ang),
                      rng.random(n_trunk) * 12], 1)
    cid = rng.integers(0, len(trees), n_canopy)
    blob = rng.normal(0, 1, (n_canopy, 3)) * np.array([2.5, 2.5, 1.5])
    canopy = np.stack([trees[cid, 0], trees[cid, 1], np.full(n_canopy, 12.0)], 1) + blob
    clutter = np.concatenate([rng.uniform(-radius_m, radius_m, (n_clutter, 2)),
                              rng.uniform(0, 3, (n_clutter, 1))], 1)
    pts = np.concatenate([ground, trunk, canopy, clutter], 0)
    return pts[rng.permutation(len(pts))].astype(np.float32)
