"""One simulated session: trajectory, drifting odometry, LiDAR sweeps and Wild-Places submaps.

A submap accumulates the sweeps within ``window_m`` of travel around its centre, each placed with
the (drifting) odometry relative to the odometry pose at the centre, then is cropped to
``crop_radius_m`` and voxelised (``voxel_m``, centroid per voxel). Its body frame is the platform
pose at the window centre; its ground-truth pose is T_map_body at that stamp.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from hotfloc_core.geometry import axis_angle_to_matrix, invert, make_transform, rotation_z
from hotfloc_core.sim.lidar import SpinningLidar
from hotfloc_core.sim.paths import Trajectory, drift_odometry, make_trajectory
from hotfloc_core.sim.world import World, make_scene, session_layout, session_mesh

log = logging.getLogger(__name__)

EPOCH_NS = 1_704_067_200 * 1_000_000_000          # 2024-01-01T00:00:00Z
SESSION_GAP_NS = 91 * 86_400 * 1_000_000_000      # sessions are ~3 months apart


@dataclass
class SessionData:
    """Everything one session produced.

    submaps: K arrays (N_i, 3) float32, body frame, metres.
    T_map_body: (K, 4, 4) float64 ground truth at each submap stamp.
    stamps_ns: (K,) int64 submap stamps.
    trajectory: the odometry-rate ground truth; T_odom_body: (T, 4, 4) drifting odometry.
    """

    name: str
    index: int
    submaps: list[np.ndarray]
    T_map_body: np.ndarray
    stamps_ns: np.ndarray
    trajectory: Trajectory
    T_odom_body: np.ndarray
    num_triangles: int
    seconds: float


def voxelise(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid per occupied voxel; (N, 3) -> (M, 3) float32, order sorted by voxel key."""
    if len(points) == 0 or voxel <= 0:
        return np.asarray(points, np.float32)
    idx = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    key = (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3), np.float64)
    for i in range(3):
        out[:, i] = np.bincount(inv, weights=points[:, i], minlength=len(counts))
    return (out / counts[:, None]).astype(np.float32)


def sensor_extrinsic(tilt_deg: float, spin_rad: float = 0.0) -> np.ndarray:
    """T_body_sensor: the LiDAR at the body origin, pitched by ``tilt_deg`` (nose down > 0),
    the tilted head turned by ``spin_rad`` about the body z axis (spinning mount)."""
    R = rotation_z(spin_rad) @ axis_angle_to_matrix([0.0, np.radians(tilt_deg), 0.0])
    return make_transform(R, np.zeros(3))


def _scan_jitter(spec, rng: np.random.Generator) -> np.ndarray:
    """Small per-sweep pose error (like scan-to-map registration residuals in SLAM submaps)."""
    rot = rng.normal(0.0, np.radians(spec.scan_jitter_deg), size=3)
    return make_transform(axis_angle_to_matrix(rot), rng.normal(0.0, spec.scan_jitter_m, 3))


def session_scene(world: World, session: int) -> tuple[object, int]:
    """RaycastingScene of the world as it is in ``session`` and its triangle count."""
    verts, faces = session_mesh(world, session_layout(world, session))
    return make_scene(verts, faces), int(len(faces))


def simulate_session(world: World, session: int, num_submaps: int, progress: bool = False,
                     scene: tuple[object, int] | None = None) -> SessionData:
    """Simulate one session (``scene``: a prebuilt ``session_scene`` result to reuse)."""
    t0 = time.perf_counter()
    preset = world.preset
    spec = preset.trajectory_for(session)
    sensor = preset.sensor_for(session)
    rng = np.random.default_rng([world.seed, 1000 + session])
    scene, num_triangles = scene if scene is not None else session_scene(world, session)
    t_mesh = time.perf_counter() - t0
    start_ns = EPOCH_NS + session * SESSION_GAP_NS + int(rng.integers(0, 8 * 3600)) * 10 ** 9
    traj = make_trajectory(world.tracks[0], world.terrain, spec, sensor.mount_height_m,
                           num_submaps, session, start_ns, rng)
    odom = drift_odometry(traj, spec, rng)
    centres_m = spec.window_m / 2 + 1.0 + spec.submap_spacing_m * np.arange(num_submaps)
    centre_idx = np.minimum(np.searchsorted(traj.travel_m, centres_m), len(traj.travel_m) - 1)
    scan_bins = np.floor(traj.travel_m / spec.scan_spacing_m)
    scan_idx = np.flatnonzero(np.diff(np.concatenate([[-1.0], scan_bins])) > 0)
    lidar = SpinningLidar(sensor, world.seed)
    scans: dict[int, np.ndarray] = {}
    jitter: dict[int, np.ndarray] = {}
    half = spec.window_m / 2
    submaps = []
    iterator = range(num_submaps)
    if progress:
        from tqdm import tqdm
        iterator = tqdm(iterator, desc=f'session {session:02d}', unit='submap', leave=False)
    for j in iterator:
        c = centre_idx[j]
        sel = scan_idx[np.abs(traj.travel_m[scan_idx] - traj.travel_m[c]) <= half]
        T_c_odom = invert(odom[c])
        parts = []
        for i in sel:
            if i not in scans:
                # A spinning mount turns the tilted head by the golden angle between sweeps.
                spin = (2.399963 * int(i)) % (2 * np.pi) if sensor.mount_spin else 0.0
                T_body_sensor = sensor_extrinsic(sensor.mount_tilt_deg, spin)
                T_map_sensor = traj.T_map_body[i] @ T_body_sensor
                pts = lidar.scan(scene, T_map_sensor, np.random.default_rng(
                    [world.seed, 2000 + session, int(i)]))
                body = pts @ T_body_sensor[:3, :3].T.astype(np.float32)
                scans[i] = voxelise(body, spec.voxel_m / 4)
                jitter[i] = _scan_jitter(spec, np.random.default_rng(
                    [world.seed, 3000 + session, int(i)]))
            T = T_c_odom @ odom[i] @ jitter[i]
            parts.append(scans[i] @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32))
        for i in [k for k in scans if traj.travel_m[k] < traj.travel_m[c] - half]:
            del scans[i], jitter[i]
        pts = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
        pts = pts[np.linalg.norm(pts, axis=1) <= spec.crop_radius_m]
        submaps.append(voxelise(pts, spec.voxel_m))
    seconds = time.perf_counter() - t0
    log.info('session %02d: %d submaps, %d triangles, %.1f s (meshing %.1f s of it)', session,
             num_submaps, num_triangles, seconds, t_mesh)
    return SessionData(f'session_{session:02d}', session, submaps, traj.T_map_body[centre_idx],
                       traj.stamps_ns[centre_idx], traj, odom, num_triangles, seconds)
