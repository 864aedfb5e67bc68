"""`scans` input mode: raw scans + odometry -> body-frame submaps (pure numpy, no ROS).

Scans are stored in the odometry frame using ``T_odom_body`` at each scan's stamp. Once the
travelled path length since the first stored scan reaches ``distance_m``, the accumulated
points are expressed in the body frame of the newest scan and returned as one Submap stamped
with that scan's stamp (so the published pose is the robot's pose "now"); then accumulation
restarts. Odometry lookup interpolates between the two odometry poses around the scan stamp.
"""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np

from hotfloc_core.geometry import apply, axis_angle_to_matrix, invert, make_transform
from hotfloc_core.types import Submap


def _rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> rotation vector (radians)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    if theta < 1e-9:
        return np.zeros(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.sin(theta)
    if s < 1e-6:  # theta ~ pi: axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        axis *= np.sign(w + (w == 0))
        return axis / np.linalg.norm(axis) * theta
    return w / (2.0 * s) * theta


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """Pose ``alpha`` in [0, 1] of the way from T_a to T_b (linear position, geodesic rotation)."""
    R_ab = T_a[:3, :3].T @ T_b[:3, :3]
    R = T_a[:3, :3] @ axis_angle_to_matrix(alpha * _rotvec(R_ab))
    t = (1.0 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3]
    return make_transform(R, t)


class OdometryBuffer:
    """Recent (stamp ns, T_odom_body) samples, looked up by time with interpolation."""

    def __init__(self, max_samples: int = 4000, max_gap_ns: int = 500_000_000) -> None:
        self._stamps: deque[int] = deque(maxlen=max_samples)
        self._poses: deque[np.ndarray] = deque(maxlen=max_samples)
        self.max_gap_ns = int(max_gap_ns)

    def add(self, stamp_ns: int, T_odom_body: np.ndarray) -> None:
        if self._stamps and stamp_ns <= self._stamps[-1]:
            return  # out of order or duplicate: keep the buffer sorted
        self._stamps.append(int(stamp_ns))
        self._poses.append(np.asarray(T_odom_body, dtype=np.float64))

    @property
    def latest_stamp(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def lookup(self, stamp_ns: int) -> np.ndarray | None:
        """T_odom_body at ``stamp_ns``; None when no sample lies within ``max_gap_ns``."""
        if not self._stamps:
            return None
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self._poses[i].copy()
        if 0 < i < len(stamps):
            t0, t1 = stamps[i - 1], stamps[i]
            if t1 - t0 <= 2 * self.max_gap_ns:
                return interpolate_pose(self._poses[i - 1], self._poses[i],
                                        (stamp_ns - t0) / (t1 - t0))
        nearest = [k for k in (i - 1, i) if 0 <= k < len(stamps)]
        j = min(nearest, key=lambda k: abs(stamps[k] - stamp_ns))
        if abs(stamps[j] - stamp_ns) <= self.max_gap_ns:
            return self._poses[j].copy()
        return None


class ScanAccumulator:
    """Accumulate scans over ``distance_m`` of travel into one body-frame submap.

    max_points: cap on stored points (oldest scans are thinned first by random subsampling
    with a seeded generator), so memory stays bounded whatever the scan rate.
    """

    def __init__(self, distance_m: float, max_points: int = 2_000_000, seed: int = 0) -> None:
        self.distance_m = float(distance_m)
        self.max_points = int(max_points)
        self._rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self._chunks: list[np.ndarray] = []  # (N_i, 3) float32 in the odom frame
        self._last_T: np.ndarray | None = None
        self._travelled = 0.0

    @property
    def travelled_m(self) -> float:
        return self._travelled

    @property
    def num_points(self) -> int:
        return int(sum(len(c) for c in self._chunks))

    def add(self, points_body: np.ndarray, T_odom_body: np.ndarray, stamp_ns: int,
            frame_id: str = 'base_link') -> Submap | None:
        """Add one scan ((N, 3) float32, body frame); returns a Submap when distance is reached."""
        T = np.asarray(T_odom_body, dtype=np.float64)
        pts = np.asarray(points_body, dtype=np.float32).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if self._last_T is not None:
            self._travelled += float(np.linalg.norm(T[:3, 3] - self._last_T[:3, 3]))
        self._last_T = T
        self._chunks.append(apply(T, pts).astype(np.float32))
        self._enforce_cap()
        if self._travelled < self.distance_m:
            return None
        cloud_odom = np.concatenate(self._chunks, axis=0)
        points = apply(invert(T), cloud_odom).astype(np.float32)
        self.reset()
        return Submap(points, int(stamp_ns), frame_id)

    def _enforce_cap(self) -> None:
        total = self.num_points
        while total > self.max_points and self._chunks:
            oldest = self._chunks[0]
            excess = total - self.max_points
            if excess >= len(oldest):
                self._chunks.pop(0)
                total -= len(oldest)
                continue
            keep = self._rng.choice(len(oldest), len(oldest) - excess, replace=False)
            self._chunks[0] = oldest[np.sort(keep)]
            total = self.max_points
