"""Tracks (forest trails, street grids) and per-session trajectories along them.

The database session (index 0) drives forward over arclength [0, L]. Query sessions are shifted
by (1 - overlap) D along the same track, D the span of submap centres (odd sessions in the
opposite direction), with a slowly varying lateral offset, so a fraction ``overlap`` of their
submaps revisits the database.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hotfloc_core.geometry import axis_angle_to_matrix, make_transform, rotation_z
from hotfloc_core.sim.presets import TrajectorySpec
from hotfloc_core.sim.terrain import Terrain, Track


def session_length_m(spec: TrajectorySpec, num_submaps: int) -> float:
    """Travel of one session: submap centres every spacing, plus half a window at each end."""
    return max(num_submaps - 1, 0) * spec.submap_spacing_m + spec.window_m + 2.0


def track_length_m(spec: TrajectorySpec, num_submaps: int, num_sessions: int) -> float:
    length = session_length_m(spec, num_submaps)
    return length * ((2.0 - spec.overlap) if num_sessions > 1 else 1.0) + 4.0


def forest_track(rng: np.random.Generator, spec: TrajectorySpec, length: float,
                 db_length: float, step: float = 0.5) -> Track:
    """Smooth random trail kept within ``area_radius_m`` while it is database track, then
    steered away from the database part (so the non-overlapping query part is new ground)."""
    n = int(np.ceil(length / step)) + 1
    pts = np.zeros((n, 2))
    heading = rng.uniform(0, 2 * np.pi)
    kappa = 0.0
    pos = np.zeros(2)
    centroid = np.zeros(2)
    for i in range(1, n):
        s = i * step
        kappa = 0.97 * kappa + rng.normal(0.0, spec.turn_sigma * np.sqrt(step))
        kappa = float(np.clip(kappa, -0.12, 0.12))
        if s <= db_length:
            r = np.linalg.norm(pos)
            pull = np.arctan2(-pos[1], -pos[0]) if r > spec.area_radius_m else None
            centroid = centroid + (pos - centroid) / i
        else:
            away = pos - centroid
            pull = np.arctan2(away[1], away[0])
        if pull is not None:
            diff = (pull - heading + np.pi) % (2 * np.pi) - np.pi
            heading += 0.08 * diff * step
        heading += kappa * step
        pos = pos + step * np.array([np.cos(heading), np.sin(heading)])
        pts[i] = pos
    return Track(pts)


def street_network(rng: np.random.Generator, block_m: float, length: float,
                   step: float = 0.5) -> tuple[Track, list[Track]]:
    """Random walk on a rotated street grid (no U-turns, corners rounded) and the untravelled
    cross streets at each junction it passes (for the layout: buildings line them too)."""
    angle = rng.uniform(0, np.pi / 2)
    dirs = [np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]),
            np.array([0.0, -1.0])]
    node = np.zeros(2)
    d = int(rng.integers(4))
    corners = [node.copy()]
    cross = []
    travelled = 0.0
    while travelled < length + 10.0:
        node = node + dirs[d] * block_m
        corners.append(node.copy())
        travelled += block_m
        new_d = (d + int(rng.choice([0, 0, 1, 3]))) % 4
        for k in range(4):  # stubs of the other streets at this junction
            if k not in (new_d, (d + 2) % 4):
                cross.append(np.array([node, node + dirs[k] * block_m * 0.6]))
        d = new_d
    R = rotation_z(angle)[:2, :2]

    def dense(points: np.ndarray) -> np.ndarray:
        out = [points[0]]
        for a, b in zip(points[:-1], points[1:]):
            k = max(int(np.linalg.norm(b - a) / step), 1)
            out.extend(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
        return np.array(out)

    main = dense(np.array(corners))
    kernel = np.ones(15) / 15  # ~7 m corner radius
    main = np.column_stack([np.convolve(np.pad(main[:, i], 7, mode='edge'), kernel, 'valid')
                            for i in range(2)])
    main = main[:int((length + 10.0) / step) + 1]
    return Track(main @ R.T), [Track(dense(c) @ R.T) for c in cross]


@dataclass
class Trajectory:
    """Ground-truth motion of one session sampled at the odometry rate.

    stamps_ns: (T,) int64; T_map_body: (T, 4, 4) float64; travel_m: (T,) distance travelled.
    """

    stamps_ns: np.ndarray
    T_map_body: np.ndarray
    travel_m: np.ndarray


def session_span(spec: TrajectorySpec, num_submaps: int, session: int) -> tuple[float, float]:
    """Track arclength interval (start, end) of a session."""
    length = session_length_m(spec, num_submaps)
    if session == 0:
        return 0.0, length
    # Shift so the spans of submap centres overlap by ``overlap`` of their length.
    centres_span = max(num_submaps - 1, 0) * spec.submap_spacing_m
    start = (1.0 - spec.overlap) * centres_span
    return start, start + length


def make_trajectory(track: Track, terrain: Terrain, spec: TrajectorySpec, mount_height_m: float,
                    num_submaps: int, session: int, start_ns: int,
                    rng: np.random.Generator) -> Trajectory:
    s0, s1 = session_span(spec, num_submaps, session)
    length = s1 - s0
    dt = 1.0 / spec.odom_rate_hz
    period = rng.uniform(20.0, 60.0)
    phase = rng.uniform(0, 2 * np.pi)
    # Travel as a function of time: speed varies +-20 %.
    t_max = length / spec.speed_mps * 1.5 + 10
    t = np.arange(0.0, t_max, dt)
    v = spec.speed_mps * (1.0 + 0.2 * np.sin(2 * np.pi * t / period + phase))
    travel = np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
    keep = travel <= length
    t, travel = t[keep], travel[keep]
    reverse = session % 2 == 1
    s = s1 - travel if reverse else s0 + travel
    xy, tangent = track.at(s)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    lo, hi = spec.lateral_offset_m
    lam = rng.uniform(30.0, 80.0)
    ph = rng.uniform(0, 2 * np.pi)
    if session == 0:
        offset = 0.2 * np.sin(2 * np.pi * s / lam + ph)
    else:
        sign = rng.choice([-1.0, 1.0])
        offset = sign * (lo + (hi - lo) * (0.5 + 0.5 * np.sin(2 * np.pi * s / lam + ph)))
    xy = xy + offset[:, None] * normal
    # Heading from the actual motion (forward = direction of travel).
    d = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    z_ground = terrain.height(xy)
    # Terrain-following pitch/roll plus a smooth wobble (handheld or suspension).
    e = 0.5
    fwd = np.column_stack([np.cos(yaw), np.sin(yaw)])
    left = np.column_stack([-fwd[:, 1], fwd[:, 0]])
    pitch = -np.arctan((terrain.height(xy + e * fwd) - terrain.height(xy - e * fwd)) / (2 * e))
    roll = np.arctan((terrain.height(xy + e * left) - terrain.height(xy - e * left)) / (2 * e))
    wob = np.radians(spec.wobble_deg)
    for arr in (pitch, roll):
        f = rng.uniform(0.1, 0.5, size=2)
        p = rng.uniform(0, 2 * np.pi, size=2)
        arr += wob * 0.5 * (np.sin(2 * np.pi * f[0] * t + p[0])
                            + np.sin(2 * np.pi * f[1] * t + p[1]))
    T = np.empty((len(t), 4, 4))
    for i in range(len(t)):
        R = rotation_z(yaw[i]) @ axis_angle_to_matrix([0.0, pitch[i], 0.0]) \
            @ axis_angle_to_matrix([roll[i], 0.0, 0.0])
        T[i] = make_transform(R, [xy[i, 0], xy[i, 1], z_ground[i] + mount_height_m])
    stamps = start_ns + np.round(t * 1e9).astype(np.int64)
    return Trajectory(stamps, T, travel)


def drift_odometry(traj: Trajectory, spec: TrajectorySpec, rng: np.random.Generator
                   ) -> np.ndarray:
    """Drifting odometry T_odom_body (T, 4, 4): the ground-truth increments with a scale error,
    a yaw-rate bias, z drift and white noise, integrated from the identity."""
    scale = 1.0 + rng.normal(0.0, spec.drift_scale_std)
    yaw_bias = np.radians(rng.normal(0.0, spec.drift_yaw_deg_per_100m)) / 100.0
    z_bias = rng.normal(0.0, spec.drift_z_per_100m) / 100.0
    out = np.empty_like(traj.T_map_body)
    out[0] = np.eye(4)
    Tm = traj.T_map_body
    for i in range(1, len(Tm)):
        inc = np.linalg.solve(Tm[i - 1], Tm[i])
        dist = float(np.linalg.norm(inc[:3, 3]))
        noisy = inc.copy()
        noisy[:3, 3] *= scale
        noisy[2, 3] += z_bias * dist
        rot = np.array([0.0, 0.0, yaw_bias * dist]) + rng.normal(0.0, 2e-4, size=3) * dist
        noisy[:3, :3] = noisy[:3, :3] @ axis_angle_to_matrix(rot)
        out[i] = out[i - 1] @ noisy
    return out
