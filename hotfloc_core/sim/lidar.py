"""Spinning multi-beam LiDAR and nadir ALS ray casting with open3d's RaycastingScene.

Sensor frame: x forward, y left, z up. ``SpinningLidar.scan(scene, T_map_sensor, rng)`` returns
hit points (N, 3) float32 in the sensor frame, with range noise and random dropout applied.
"""

from __future__ import annotations

import numpy as np

from hotfloc_core.sim.presets import AerialSpec, SensorSpec


class SpinningLidar:
    def __init__(self, spec: SensorSpec, seed: int) -> None:
        self.spec = spec
        rng = np.random.default_rng([seed, 900])
        lo, hi = spec.vfov_deg
        u = np.linspace(-1.0, 1.0, spec.beams)
        elev = (lo + hi) / 2 + (hi - lo) / 2 * np.sign(u) * np.abs(u) ** spec.beam_gamma
        # Per-unit calibration: small fixed beam-angle errors.
        elev = elev + rng.normal(0.0, 0.05 * (hi - lo) / max(spec.beams, 2), size=spec.beams)
        self.elev = np.radians(elev)

    def directions(self, rng: np.random.Generator) -> np.ndarray:
        """Unit ray directions (beams * azimuth_steps, 3) float32 in the sensor frame."""
        n_az = self.spec.azimuth_steps
        az = rng.uniform(0, 2 * np.pi / n_az) + np.arange(n_az) * (2 * np.pi / n_az)
        e, a = np.meshgrid(self.elev, az, indexing='ij')
        ce = np.cos(e)
        d = np.stack([ce * np.cos(a), ce * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
        return d.astype(np.float32)

    def scan(self, scene, T_map_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import open3d as o3d

        d = self.directions(rng)
        keep = rng.uniform(size=len(d)) >= self.spec.dropout
        d = d[keep]
        R = T_map_sensor[:3, :3].astype(np.float32)
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = T_map_sensor[:3, 3]
        rays[:, 3:] = d @ R.T
        t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)['t_hit'].numpy()
        t = t + rng.normal(0.0, self.spec.range_noise_m, size=len(t)).astype(np.float32)
        ok = np.isfinite(t) & (t > self.spec.min_range_m) & (t < self.spec.max_range_m)
        return (d[ok] * t[ok, None]).astype(np.float32)


def aerial_tile(scene, spec: AerialSpec, centre_xy: np.ndarray, ground_z: float,
                rng: np.random.Generator) -> np.ndarray:
    """Multi-return nadir ALS points (N, 3) float32 in the map frame over a square tile.

    Pulses hit uniform random ground targets; the scan angle (across track, along x) is uniform in
    +-max_scan_angle_deg. Each pulse records up to ``max_returns`` returns: after a hit the ray is
    continued just past the surface and later returns are kept with probability 0.7 each.
    """
    import open3d as o3d

    half = spec.tile_m / 2
    n = int(spec.pulses_per_m2 * spec.tile_m ** 2)
    target = np.column_stack([centre_xy + rng.uniform(-half, half, size=(n, 2)),
                              np.full(n, ground_z)])
    ang = np.radians(rng.uniform(-spec.max_scan_angle_deg, spec.max_scan_angle_deg, n))
    d = np.column_stack([np.sin(ang), np.zeros(n), -np.cos(ang)])
    origin = target - d * spec.altitude_m
    out = []
    alive = np.ones(n, bool)
    for k in range(spec.max_returns):
        rays = np.column_stack([origin, d]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)['t_hit'].numpy()
        hit = np.isfinite(t) & alive
        if k > 0:
            hit &= rng.uniform(size=n) < 0.7
        tn = np.where(hit, t, 0.0) + rng.normal(0.0, spec.range_noise_m, size=n)
        pts = origin + d * tn[:, None]
        out.append(pts[hit])
        alive = hit
        origin = origin + d * (np.where(hit, t, 0.0)[:, None] + 0.05 * hit[:, None])
        if not alive.any():
            break
    pts = np.concatenate(out) if out else np.zeros((0, 3))
    inside = np.all(np.abs(pts[:, :2] - centre_xy) <= half, axis=1)
    return pts[inside].astype(np.float32)
