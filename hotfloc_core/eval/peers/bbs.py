"""Branch-and-bound scan matching (BBS): hdl_global_localization's default engine, in numpy.

hdl_global_localization (Koide et al.) localises a scan without an initial guess by matching a
2D slice of it against a 2D occupancy grid of the whole map: a multi-resolution
branch-and-bound search over (x, y, yaw) (Cartographer's fast correlative scan matcher, Hess et
al. 2016) that finds the pose maximising the fraction of slice points on occupied cells. This
peer does the same, with two changes that make it stronger in forests: the slice is taken by
height above the local ground (lowest point of each 2 m column) instead of absolute z, so
sloping terrain keeps the trunks in the band; and the 2D pose is lifted to 6-DoF by a
point-to-point ICP of the 3D clouds around it (z from the ground heights first), as hdl's
tracking would do next.

Frames: map clouds are (N, 3) body-frame points of each map entry with its T_map_entry; the
query is body-frame points. ``BbsMap.localise`` returns T_map_query (4, 4) float64 and the
BBS score in [0, 1] (the peer's confidence).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter
from scipy.spatial import cKDTree

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import apply
from hotfloc_core.model.icp import icp_point_to_point

BATCH = 256     # open nodes expanded per vectorised step of the branch and bound


@dataclass(frozen=True)
class BbsSettings:
    """resolution_m: grid cell (hdl: 0.5). band_m: slice heights above the local ground.
    max_range_m: slice points kept around the sensor. depth: pyramid levels above the finest
    (hdl map_pyramid_level 6). ground_cell_m: column size of the local ground estimate."""

    resolution_m: float = 0.5
    band_m: tuple[float, float] = (0.5, 3.0)
    max_range_m: float = 25.0
    depth: int = 6
    ground_cell_m: float = 2.0
    max_query_points: int = 200
    icp_radius_m: float = 1.0


def _ground(xy: np.ndarray, z: np.ndarray, cell: float) -> np.ndarray:
    """(N,) height of the lowest point of each point's ``cell``-sized column."""
    key = np.floor(xy / cell).astype(np.int64)
    key -= key.min(0)
    flat = key[:, 0] * (int(key[:, 1].max()) + 1) + key[:, 1]
    lowest = np.full(int(flat.max()) + 1, np.inf)
    np.minimum.at(lowest, flat, z)
    return lowest[flat]


def trunk_slice(points: np.ndarray, s: BbsSettings) -> np.ndarray:
    """(N, 3) body-frame points -> (M, 2) x/y of those in the height band above the local
    ground within ``max_range_m`` of the origin."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < s.max_range_m]
    if len(pts) == 0:
        return np.zeros((0, 2))
    h = pts[:, 2] - _ground(pts[:, :2], pts[:, 2], s.ground_cell_m)
    keep = (h >= s.band_m[0]) & (h <= s.band_m[1])
    return pts[keep, :2]


class BbsMap:
    """The whole map as a 2D likelihood grid with its branch-and-bound pyramid.

    clouds: {entry: (N, 3) body-frame points}; poses: {entry: T_map_entry (4, 4)}."""

    def __init__(self, clouds: dict[int, np.ndarray], poses: dict[int, np.ndarray],
                 settings: BbsSettings | None = None) -> None:
        s = self.settings = settings or BbsSettings()
        if not clouds:
            raise InputError('bbs: the map has no clouds')
        slices, full = [], []
        for i, pts in clouds.items():
            T = np.asarray(poses[i], dtype=np.float64)
            sl = trunk_slice(pts, s)
            slices.append(apply(T, np.c_[sl, np.zeros(len(sl))])[:, :2] if len(sl) else sl)
            p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
            full.append(apply(T, p[:: max(1, len(p) // 20000)]))
        xy = np.concatenate(slices)
        if len(xy) == 0:
            raise InputError('bbs: no map points in the trunk band')
        self.map_points = np.concatenate(full)            # (M, 3) map frame, thinned
        self.map_tree = cKDTree(self.map_points)
        self.map_xy_tree = cKDTree(self.map_points[:, :2])
        pad = s.max_range_m + 2 ** s.depth * s.resolution_m
        self.origin = xy.min(0) - pad                       # map x/y of cell (0, 0)
        shape = np.ceil((xy.max(0) + pad - self.origin) / s.resolution_m).astype(int) + 1
        cells = np.floor((xy - self.origin) / s.resolution_m).astype(np.int64)
        grid = np.zeros(shape, np.float32)
        grid[cells[:, 0], cells[:, 1]] = 1.0
        # level h: max over the 2^h x 2^h window starting at each cell (an upper bound of every
        # offset of that window, which is what makes the bound admissible)
        self.levels = [grid]
        for h in range(1, s.depth + 1):
            w = 2 ** h
            lv = maximum_filter(grid, size=w, origin=-(w // 2), mode='constant')
            self.levels.append(lv)

    def describe(self) -> str:
        """One line of settings for reports."""
        s = self.settings
        return (f'BBS (hdl_global_localization), {s.resolution_m:g} m grid, {s.depth} pyramid '
                f'levels, slice {s.band_m[0]:g}-{s.band_m[1]:g} m above the local ground within '
                f'{s.max_range_m:g} m, <= {s.max_query_points} slice cells, then ICP')

    def _score(self, level: int, rotated: np.ndarray, ks: np.ndarray,
               offsets: np.ndarray) -> np.ndarray:
        """(C,) mean grid value at ``level`` of the query cells rotated by yaw ``ks`` (C,)
        (``rotated``: (K, N, 2) int cells per yaw) shifted by the (C, 2) offsets."""
        g = self.levels[level]
        ix = rotated[ks, :, 0] + offsets[:, None, 0]
        iy = rotated[ks, :, 1] + offsets[:, None, 1]
        ok = (ix >= 0) & (iy >= 0) & (ix < g.shape[0]) & (iy < g.shape[1])
        vals = g[np.clip(ix, 0, g.shape[0] - 1), np.clip(iy, 0, g.shape[1] - 1)]
        return np.where(ok, vals, 0.0).mean(1)

    def search(self, query_xy: np.ndarray) -> tuple[float, float, float, float]:
        """Best (x, y, yaw, score) of the query slice (M, 2) over the whole map.

        Best-first branch and bound, expanded ``BATCH`` nodes at a time (vectorised scoring):
        a node (level h, yaw, offset) is bounded by the level-h max grid, so the first leaf
        whose score no open node's bound exceeds is the optimum of the finest grid."""
        s = self.settings
        if len(query_xy) < 10:
            raise InputError(f'bbs: {len(query_xy)} query points in the trunk band')
        cells = np.unique(np.floor(query_xy / s.resolution_m).astype(np.int64), axis=0)
        pts = (cells + 0.5) * s.resolution_m
        if len(pts) > s.max_query_points:
            pts = pts[np.random.default_rng(0).choice(len(pts), s.max_query_points, False)]
        r = max(float(np.hypot(pts[:, 0], pts[:, 1]).max()), s.resolution_m)
        step = math.acos(max(-1.0, 1.0 - s.resolution_m ** 2 / (2.0 * r * r)))
        yaws = np.arange(0.0, 2 * math.pi, step)
        c, sn = np.cos(yaws), np.sin(yaws)
        rot = np.stack([np.stack([c, sn], 1), np.stack([-sn, c], 1)], 1)   # (K, 2, 2) = R^T
        rotated = np.floor(np.einsum('nd,kde->kne', pts, rot) / s.resolution_m).astype(np.int64)
        # a query point's cell is its rotated cell + the offset (x, y): the query origin sits at
        # map x/y origin + offset * resolution; the grid is padded by max_range + one top
        # window, so these offsets cover every query position over the map's extent
        top = 2 ** s.depth
        shape = self.levels[0].shape
        grid_off = np.stack(np.meshgrid(np.arange(0, shape[0], top), np.arange(0, shape[1], top),
                                        indexing='ij'), -1).reshape(-1, 2)
        ks = np.repeat(np.arange(len(yaws)), len(grid_off))
        offs = np.tile(grid_off, (len(yaws), 1))
        sc = np.concatenate([self._score(s.depth, rotated, ks[i:i + 4096], offs[i:i + 4096])
                             for i in range(0, len(ks), 4096)])
        keep = sc > 0
        heap = [(-float(v), s.depth, int(k), int(o[0]), int(o[1]))
                for v, k, o in zip(sc[keep], ks[keep], offs[keep])]
        heapq.heapify(heap)
        best = (-1.0, 0, 0, 0)
        quad = np.array([[0, 0], [1, 0], [0, 1], [1, 1]])
        while heap and -heap[0][0] > best[0]:
            batch = []
            while heap and len(batch) < BATCH and -heap[0][0] > best[0]:
                batch.append(heapq.heappop(heap))
            for h in sorted({b[1] for b in batch}, reverse=True):
                nodes = np.array([b[2:] for b in batch if b[1] == h])     # (B, 3): k, x, y
                if h == 0:
                    vals = np.array([-b[0] for b in batch if b[1] == 0])
                    j = int(vals.argmax())
                    if vals[j] > best[0]:
                        best = (float(vals[j]), *map(int, nodes[j]))
                    continue
                half = 2 ** (h - 1)
                kk = np.repeat(nodes[:, 0], 4)
                oo = (nodes[:, None, 1:] + half * quad[None]).reshape(-1, 2)
                v = self._score(h - 1, rotated, kk, oo)
                for j in np.flatnonzero(v > best[0]):
                    heapq.heappush(heap, (-float(v[j]), h - 1, int(kk[j]), int(oo[j, 0]),
                                          int(oo[j, 1])))
        score, k, x, y = best
        tx, ty = self.origin + np.array([x, y]) * s.resolution_m
        return float(tx), float(ty), float(yaws[k]), float(score)

    def localise(self, query_points: np.ndarray) -> tuple[np.ndarray, float]:
        """(N, 3) body-frame query -> (T_map_query (4, 4) float64, BBS score)."""
        s = self.settings
        q = np.asarray(query_points, dtype=np.float64).reshape(-1, 3)
        tx, ty, yaw, score = self.search(trunk_slice(q, s))
        c, sn = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:2, :2] = [[c, -sn], [sn, c]]
        T[:2, 3] = tx, ty
        # z: the map's lowest points near the pose against the query's lowest near its origin
        near = self.map_xy_tree.query_ball_point([tx, ty], 6.0)
        qz = q[np.hypot(q[:, 0], q[:, 1]) < 6.0, 2]
        if near and len(qz):
            mz = self.map_points[near, 2]
            T[2, 3] = float(np.percentile(mz, 2) - np.percentile(qz, 2))
        sub = q[:: max(1, len(q) // 4000)]
        T = icp_point_to_point(sub, self.map_points, T, (2.0, s.icp_radius_m), 20,
                               dst_tree=self.map_tree).T_dst_src
        return T, score
