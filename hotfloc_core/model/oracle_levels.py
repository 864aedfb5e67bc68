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
