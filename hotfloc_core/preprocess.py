"""Cleaning and downsampling of one submap before encoding (body frame, metres).

Steps: drop non-finite points, keep ranges in [min_range_m, crop_radius_m], voxel grid (one
centroid per occupied voxel), then a deterministic random cap to ``max_points``.
"""

from __future__ import annotations

import logging

import numpy as np

from hotfloc_core.errors import ConfigError, InputError

log = logging.getLogger(__name__)

# Key boxes up to this many voxels are grouped through a dense occupancy table (fast, ~9 bytes
# per cell touched sparsely); larger ones through np.unique.
DENSE_VOXEL_CELLS = 2 ** 25


class Preprocessor:
    """Callable ``(N, 3) points -> (M, 3) float32`` cleaned, voxelised, capped cloud.

    Deterministic: the same input always gives the same output (the cap uses a fixed seed).
    """

    def __init__(self, min_range_m: float = 0.0, crop_radius_m: float = 30.0,
                 voxel_size_m: float = 0.4, max_points: int = 20000, min_points: int = 64,
                 max_input_points: int = 5_000_000, seed: int = 0) -> None:
        if voxel_size_m <= 0:
            raise ConfigError(f'preprocess.voxel_size_m must be > 0, got {voxel_size_m}')
        if crop_radius_m <= min_range_m:
            raise ConfigError(f'preprocess.crop_radius_m ({crop_radius_m}) must exceed '
                              f'min_range_m ({min_range_m})')
        self.min_range_m = float(min_range_m)
        self.crop_radius_m = float(crop_radius_m)
        self.voxel_size_m = float(voxel_size_m)
        self.max_points = int(max_points)
        self.min_points = int(min_points)
        self.max_input_points = int(max_input_points)
        self.seed = int(seed)

    @classmethod
    def from_config(cls, cfg) -> Preprocessor:
        """From a ``PreprocessConfig`` section."""
        return cls(min_range_m=cfg.min_range_m, crop_radius_m=cfg.crop_radius_m,
                   voxel_size_m=cfg.voxel_size_m, max_points=cfg.max_points,
                   min_points=cfg.min_points, max_input_points=cfg.max_input_points)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points (any float/int dtype, metres, body frame) -> (M, 3) float32."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f'expected an (N, 3) point array, got shape {pts.shape}')
        if pts.shape[0] > self.max_input_points:
            raise InputError(f'{pts.shape[0]} points arrived, more than max_input_points '
                             f'({self.max_input_points}); raise preprocess.max_input_points')
        pts = pts.astype(np.float64, copy=False)
        n_in = pts.shape[0]
        # 1.-2. Finite filter and range crop (body-frame Euclidean range), one pass.
        # Per-column tests: ``isfinite(pts).all(axis=1)`` is a slow small-axis reduction.
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        with np.errstate(invalid='ignore', over='ignore'):
            r2 = x * x + y * y + z * z
            keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & \
                (r2 >= self.min_range_m ** 2) & (r2 <= self.crop_radius_m ** 2)
        pts = pts.take(np.flatnonzero(keep), axis=0)     # ~8x faster than pts[keep] here
        # 3. Voxel grid: centroid per occupied voxel, ordered by voxel key.
        pts = voxel_centroids(pts, self.voxel_size_m)
        # 4. Deterministic cap.
        if pts.shape[0] > self.max_points:
            rng = np.random.default_rng(self.seed)
            keep = np.sort(rng.choice(pts.shape[0], self.max_points, replace=False))
            pts = pts[keep]
        if pts.shape[0] < self.min_points:
            raise InputError(f'only {pts.shape[0]} points remain after preprocessing '
                             f'({n_in} in; finite, range {self.min_range_m}-'
                             f'{self.crop_radius_m} m, voxel {self.voxel_size_m} m); '
                             f'need at least min_points={self.min_points}')
        return np.ascontiguousarray(pts, dtype=np.float32)


def voxel_centroids(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """(N, 3) float64 points -> (V, 3) float64 centroid of each occupied voxel, sorted by key."""
    if points.shape[0] == 0:
        return points.reshape(0, 3)
    # Per column: reductions over axis 0 of an (N, 3) array are slow strided loops.
    cols = [np.floor(points[:, a] / voxel_size_m).astype(np.int64) for a in range(3)]
    for c in cols:
        c -= c.min()
    dims = np.array([c.max() + 1 for c in cols], dtype=np.int64)
    cells = float(dims[0]) * float(dims[1]) * float(dims[2])
    if cells < 2.0 ** 62:
        linear = (cols[0] * dims[1] + cols[1]) * dims[2] + cols[2]
    if cells <= DENSE_VOXEL_CELLS:
        # Occupancy table over the key box: the same sorted order and grouping as np.unique
        # without its sort (a 30 m crop at 0.4 m is ~3.4 M cells).
        occupied = np.zeros(int(cells), dtype=bool)
        occupied[linear] = True
        ids = np.flatnonzero(occupied)
        table = np.empty(int(cells), dtype=np.int64)
        table[ids] = np.arange(len(ids))
        inverse = table[linear]
        counts = np.bincount(inverse, minlength=len(ids))
    elif cells < 2.0 ** 62:
        _, inverse, counts = np.unique(linear, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(np.stack(cols, axis=1), axis=0, return_inverse=True,
                                       return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.shape[0], 3))
    for axis in range(3):
        sums[:, axis] = np.bincount(inverse, weights=points[:, axis], minlength=counts.shape[0])
    return sums / counts[:, None]
