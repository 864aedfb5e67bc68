"""Ground: smooth random hills + planar slope + ruts along the tracks + micro-roughness.

``Terrain.height(xy (N, 2)) -> (N,)`` metres in the map frame (z up); ``mesh(...)`` triangulates
a grid restricted to the cells near the tracks.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from hotfloc_core.sim.presets import WorldSpec


class Track:
    """Dense polyline of a track: points (N, 2), unit normals (N, 2), arclength (N,)."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.asarray(points, np.float64)
        d = np.diff(self.points, axis=0)
        seg = np.linalg.norm(d, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        norm = np.maximum(np.concatenate([seg, seg[-1:]]), 1e-9)[:, None]
        tangent = np.vstack([d, d[-1:]]) / norm
        self.tangent = tangent
        self.normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        self.tree = cKDTree(self.points)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (M, 2) and unit tangent (M, 2) at arclengths s (M,)."""
        s = np.clip(s, 0.0, self.length)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        tx = np.interp(s, self.s, self.tangent[:, 0])
        ty = np.interp(s, self.s, self.tangent[:, 1])
        t = np.column_stack([tx, ty])
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        return np.column_stack([x, y]), t

    def lateral(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) to the nearest track sample and signed lateral offset (N,)."""
        dist, idx = self.tree.query(xy)
        lat = np.einsum('ij,ij->i', xy - self.points[idx], self.normal[idx])
        return dist, lat


RIBBON_HALF_WIDTH_M = 3.0


def track_distance(tracks: list[Track], xy: np.ndarray) -> np.ndarray:
    """Distance (N,) from each xy (N, 2) to the nearest sample of any track, metres."""
    return np.min(np.stack([tr.tree.query(xy)[0] for tr in tracks]), axis=0)


class Terrain:
    def __init__(self, spec: WorldSpec, tracks: list[Track], rng: np.random.Generator) -> None:
        self.spec = spec
        self.tracks = tracks
        k = 6
        wl = spec.terrain_wavelength_m * np.exp(rng.uniform(-1.0, 0.3, size=k))
        ang = rng.uniform(0, 2 * np.pi, size=k)
        self.wave_vec = np.column_stack([np.cos(ang), np.sin(ang)]) * (2 * np.pi / wl)[:, None]
        self.wave_amp = spec.terrain_amplitude_m * rng.uniform(0.3, 1.0, size=k) * (wl / wl.max())
        self.wave_amp /= max(1.0, self.wave_amp.sum() / max(spec.terrain_amplitude_m, 1e-6))
        self.phase = rng.uniform(0, 2 * np.pi, size=k)
        sa = rng.uniform(0, 2 * np.pi)
        self.slope = spec.terrain_slope * np.array([np.cos(sa), np.sin(sa)])
        self.rough_seed = int(rng.integers(1 << 30))
        self.rut_half_gauge = float(rng.uniform(0.7, 0.95))

    def smooth_height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        z = xy @ self.slope
        z += np.sin(xy @ self.wave_vec.T + self.phase) @ self.wave_amp
        return z

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (N,) at map xy (N, 2), ruts included (no micro-roughness)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        z = self.smooth_height(xy)
        if self.spec.rut_depth_m > 0:
            for tr in self.tracks:
                dist, lat = tr.lateral(xy)
                near = dist < 3.0
                a = np.abs(lat[near])
                rut = np.exp(-((a - self.rut_half_gauge) / 0.22) ** 2)
                crown = 0.3 * np.exp(-(a / 0.35) ** 2)
                z[near] -= self.spec.rut_depth_m * (rut - crown)
        return z

    def mesh(self, bounds: np.ndarray, keep_within_m: float
             ) -> tuple[np.ndarray, np.ndarray]:
        """Grid mesh over bounds (xmin, ymin, xmax, ymax), cells within ``keep_within_m`` of a
        track; vertices (V, 3) float64, triangles (F, 3) int64."""
        res = self.spec.terrain_res_m
        xs = np.arange(bounds[0], bounds[2] + res, res)
        ys = np.arange(bounds[1], bounds[3] + res, res)
        gx, gy = np.meshgrid(xs, ys, indexing='xy')
        xy = np.column_stack([gx.ravel(), gy.ravel()])
        z = self.height(xy)
        rough = np.random.default_rng(self.rough_seed).normal(
            0.0, self.spec.terrain_roughness_m, size=len(z))
        verts = np.column_stack([xy, z + rough])
        nx = len(xs)
        ii, jj = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing='ij')
        a = (ii * nx + jj).ravel()
        centres = xy[a] + res / 2
        dist = track_distance(self.tracks, centres)
        ribbon = bool(self.spec.rut_depth_m > 0)
        half = RIBBON_HALF_WIDTH_M
        keep = dist < keep_within_m
        if ribbon:  # the fine ribbon carries the ruts: drop the coarse cells well inside it
            keep &= dist > half - res
        a = a[keep]
        faces = np.concatenate([np.column_stack([a, a + 1, a + nx + 1]),
                                np.column_stack([a, a + nx + 1, a + nx])])
        if not ribbon:
            return verts, faces
        parts_v, parts_f = [verts], [faces]
        offset = len(verts)
        for tr in self.tracks:
            v, f = self._ribbon(tr, half)
            parts_v.append(v)
            parts_f.append(f + offset)
            offset += len(v)
        return np.concatenate(parts_v), np.concatenate(parts_f)

    def _ribbon(self, track: Track, half: float, res: float = 0.2
                ) -> tuple[np.ndarray, np.ndarray]:
        """Fine grid strip (+-half m) along a track resolving the ruts."""
        s = np.arange(0.0, track.length, res)
        centre, tangent = track.at(s)
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        lat = np.arange(-half, half + 1e-6, res)
        xy = (centre[:, None] + lat[None, :, None] * normal[:, None]).reshape(-1, 2)
        rng = np.random.default_rng(self.rough_seed + 1)
        z = self.height(xy) + rng.normal(0.0, self.spec.terrain_roughness_m * 0.5, len(xy))
        m = len(lat)
        ii, jj = np.meshgrid(np.arange(len(s) - 1), np.arange(m - 1), indexing='ij')
        a = (ii * m + jj).ravel()
        faces = np.concatenate([np.column_stack([a, a + m, a + m + 1]),
                                np.column_stack([a, a + m + 1, a + 1])])
        return np.column_stack([xy, z]), faces
