"""SE(3) helpers, quaternion <-> matrix conversion and pose error metrics (float64 numpy)."""

from __future__ import annotations

import numpy as np

from hotfloc_core.errors import InputError


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) float64 homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) T to (N, 3) points; keeps the input dtype."""
    return (points @ T[:3, :3].T.astype(points.dtype)) + T[:3, 3].astype(points.dtype)


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> (3, 3) rotation matrix. Normalises the input."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (x, y, z, w) with w >= 0."""
    m = np.asarray(R, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def rotation_z(yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation about z by ``yaw_rad``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator, max_angle_rad: float = np.pi) -> np.ndarray:
    """Random (3, 3) rotation: uniform axis, angle uniform in [0, max_angle_rad]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return axis_angle_to_matrix(axis * rng.uniform(0, max_angle_rad))


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) (axis * angle, radians) -> (3, 3) rotation (Rodrigues)."""
    theta = float(np.linalg.norm(rotvec))
    if theta < 1e-12:
        return np.eye(3)
    k = np.asarray(rotvec, dtype=np.float64) / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def rte_m(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative translation error, metres: ||t_gt - t_est||."""
    return float(np.linalg.norm(T_gt[:3, 3] - T_est[:3, 3]))


def rre_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Relative rotation error, degrees: arccos((tr(R_est^T R_gt) - 1) / 2)."""
    c = (np.trace(T_est[:3, :3].T @ T_gt[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """Interpolate between two poses: linear translation, slerp rotation; alpha in [0, 1]."""
    q0, q1 = matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3])
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + alpha * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)
    t = (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3]
    return make_transform(quat_to_matrix(q), t)


class PoseInterpolator:
    """T_map_body at any stamp from sorted pose samples (linear translation, slerp rotation).

    ``at(stamp_ns)`` returns None outside the sampled span or when the two bracketing samples
    are more than ``max_gap_s`` apart (an exact sample match is always returned).
    """

    def __init__(self, stamps_ns: np.ndarray, poses: np.ndarray, max_gap_s: float = 1.0) -> None:
        st = np.asarray(stamps_ns, dtype=np.int64)
        ps = np.asarray(poses, dtype=np.float64)
        if st.ndim != 1 or ps.shape != (st.shape[0], 4, 4):
            raise InputError(f'PoseInterpolator: stamps {st.shape} and poses {ps.shape} '
                             'do not match (M,) and (M, 4, 4)')
        order = np.argsort(st, kind='stable')
        self.stamps_ns = st[order]
        self.poses = ps[order]
        self.max_gap_ns = int(round(max_gap_s * 1e9))

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def at(self, stamp_ns: int) -> np.ndarray | None:
        st = self.stamps_ns
        if st.size == 0:
            return None
        i = int(np.searchsorted(st, stamp_ns, side='left'))
        if i < st.size and st[i] == stamp_ns:
            return self.poses[i].copy()
        if i == 0 or i == st.size:
            return None
        t0, t1 = int(st[i - 1]), int(st[i])
        if t1 - t0 > self.max_gap_ns:
            return None
        alpha = (int(stamp_ns) - t0) / (t1 - t0)
        return interpolate_pose(self.poses[i - 1], self.poses[i], alpha)
