"""Pose search by fine fitness around a registration: the defence against lattice aliases.

In a plantation (rows of near-identical trunks) the head's correspondences support an alias
10-20 deg and 2-3 m off as well as the true pose (as many inliers), and ICP from either stays
where it started. The true pose lines up far more of the clouds at a fine scale (2-4x the share
of query octants on an occupied candidate cell), so a brute-force grid over yaw (about the query
origin) and horizontal translation, scored by that share, finds it (docs/evaluation.md "What we
tried": 6 of 8 plantation aliases corrected, right poses kept).

Convention as in ``icp``: ``T`` = T_dst_src maps query (src) points into the candidate (dst)
frame; points (N, 3) float64 metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Occupancy cell of the fitness (metres); occupied cells are dilated by one cell, so a point
# scores when a candidate point lies within ~1-2 cells.
CELL_M = 0.5
# A pose replaces another only with this many times its fitness: aliases score 2-4x below the
# true pose, while in sparse forests small gains are noise (switching on any gain lost 6 of 39
# right poses of `mixed_2003`).
SWITCH_RATIO = 1.5
_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing='ij'), -1).reshape(-1, 3)


@dataclass(frozen=True)
class FitnessSearch:
    """Grid of yaw offsets (+-yaw_deg by yaw_step_deg) x horizontal offsets (+-xy_m by
    xy_step_m) around a pose, each scored on ``points`` query points."""

    yaw_deg: float = 24.0
    yaw_step_deg: float = 3.0
    xy_m: float = 4.0
    xy_step_m: float = 1.0
    points: int = 512


class OccupancyGrid:
    """Candidate points as a dense boolean grid of CELL_M cells, dilated by one cell.

    ``pad_xy`` empty cells surround the occupied box in x and y (2 in z), so that
    ``shifted_shares`` can move cell indices by up to (pad_xy - 2) // 2 cells without bounds
    checks: a clipped index lies so deep in the padding that no shift reaches an occupied cell.
    """

    def __init__(self, xyz: np.ndarray, cell_m: float = CELL_M, pad_xy: int = 2) -> None:
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        self.cell_m = float(cell_m)
        self.pad = np.array([max(2, pad_xy), max(2, pad_xy), 2])
        keys = np.floor(xyz / self.cell_m).astype(np.int64)
        lo = keys.min(0) if len(keys) else np.zeros(3, np.int64)
        hi = keys.max(0) if len(keys) else np.zeros(3, np.int64)
        self.origin = lo - self.pad
        self.dims = hi - lo + 1 + 2 * self.pad
        grid = np.zeros(tuple(int(d) for d in self.dims), dtype=bool)
        if len(keys):      # each occupied cell and its 26 neighbours (a 3x3x3 dilation)
            k = (keys - self.origin)[:, None, :] + _NEIGHBOURS[None]
            grid[k[..., 0].ravel(), k[..., 1].ravel(), k[..., 2].ravel()] = True
        self.grid = grid
        self.flat = self.grid.ravel()
        self.strides = np.array([self.dims[1] * self.dims[2], self.dims[2], 1], dtype=np.int64)

    def share(self, pts: np.ndarray) -> np.ndarray:
        """Share of points on occupied cells: pts (..., N, 3) -> (...) float64."""
        k = np.floor(pts / self.cell_m).astype(np.int64) - self.origin
        inside = ((k >= 0) & (k < self.dims)).all(-1)
        hit = np.zeros(inside.shape, dtype=bool)
        ki = k[inside]
        hit[inside] = self.grid[ki[:, 0], ki[:, 1], ki[:, 2]]
        return hit.mean(-1)

    def shifted_shares(self, pts: np.ndarray, shifts: np.ndarray) -> np.ndarray:
        """Shares (M,) of pts (N, 3) moved by M whole-cell horizontal shifts (M, 2) int64, each
        within +-(pad_xy - 2) // 2 cells (the same result as ``share`` of the moved points)."""
        k = np.floor(pts / self.cell_m).astype(np.int64) - self.origin
        reach = (int(self.pad[0]) - 2) // 2
        low = np.array([reach, reach, 0])
        k = np.clip(k, low, self.dims - 1 - low)
        base = k @ self.strides                                            # (N,)
        flat_shift = shifts[:, 0] * self.strides[0] + shifts[:, 1] * self.strides[1]
        return self.flat[base[None, :] + flat_shift[:, None]].mean(1)


def spread(xyz: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of the (N, 3) points, evenly spaced in stored order (all when n <= 0)."""
    if 0 < n < len(xyz):
        return xyz[np.linspace(0, len(xyz) - 1, n).astype(int)]
    return xyz


def _shift_cells(search: FitnessSearch, cell_m: float) -> tuple[int, int]:
    """(step, count): offsets are whole cells, step cells apart, count steps each way."""
    step = max(1, int(round(search.xy_step_m / cell_m))) if search.xy_step_m > 0 else 1
    count = int(round(search.xy_m / (step * cell_m))) if search.xy_m > 0 else 0
    return step, count


def _pad_xy(search: FitnessSearch, cell_m: float) -> int:
    """Padding cells an OccupancyGrid needs for ``search``'s offsets (``shifted_shares``)."""
    step, count = _shift_cells(search, cell_m)
    return 2 * step * count + 2


def search_grid(cand_xyz: np.ndarray, search: FitnessSearch) -> OccupancyGrid:
    """The candidate's OccupancyGrid, padded for ``search``'s offsets."""
    return OccupancyGrid(cand_xyz, CELL_M, pad_xy=_pad_xy(search, CELL_M))


def search_pose(T: np.ndarray, query_xyz: np.ndarray, grid: OccupancyGrid,
                search: FitnessSearch) -> tuple[np.ndarray, float]:
    """The grid pose around T (4, 4) with the highest share of query points on occupied cells,
    when that share is at least SWITCH_RATIO times T's own; else T.

    Yaw offsets rotate the query about its own origin; horizontal offsets are whole cells of
    ``grid`` (``xy_step_m`` rounded to cells), so ``grid`` must come from ``search_grid``. Ties
    keep the earlier pose (yaw 0 first, then +-step, ...; offsets by growing |x| + |y|).
    Returns (pose (4, 4) float64, its share in [0, 1]).
    """
    T = np.asarray(T, dtype=np.float64)
    pts = spread(np.asarray(query_xyz, dtype=np.float64), search.points)
    n_yaw = int(round(search.yaw_deg / search.yaw_step_deg)) if search.yaw_step_deg > 0 else 0
    yaws = [0.0] + [s * k * search.yaw_step_deg for k in range(1, n_yaw + 1) for s in (1, -1)]
    if _pad_xy(search, grid.cell_m) > int(grid.pad[0]):
        raise ValueError('search_pose: the grid is not padded for these offsets (search_grid)')
    step, count = _shift_cells(search, grid.cell_m)
    cells = np.arange(-count, count + 1) * step
    gx, gy = np.meshgrid(cells, cells, indexing='ij')
    shifts = np.stack([gx.ravel(), gy.ravel()], 1)                            # (M, 2) cells
    shifts = shifts[np.argsort(np.abs(shifts).sum(1), kind='stable')]
    own = float(grid.share(pts @ T[:3, :3].T + T[:3, 3]))
    best_T, best_s = T, own
    for yaw in yaws:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R = T[:3, :3] @ Rz
        shares = grid.shifted_shares(pts @ R.T + T[:3, 3], shifts)          # (M,)
        i = int(np.argmax(shares))
        if shares[i] > best_s:
            best_s = float(shares[i])
            best_T = np.eye(4)
            best_T[:3, :3] = R
            best_T[:3, 3] = T[:3, 3] + np.array([shifts[i, 0], shifts[i, 1], 0.0]) * grid.cell_m
    if best_s < SWITCH_RATIO * own:
        return T, own
    return best_T, best_s
