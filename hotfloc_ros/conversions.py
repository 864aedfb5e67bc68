"""ROS messages <-> core types (PointCloud2, poses, covariance, stamps, odometry).

Frames: poses are 4x4 float64 ``T_target_source``; a Pose message in frame F holding the body
pose is ``T_F_body``. Covariance is 6x6 row-major over (x, y, z, rot x, rot y, rot z) exactly as
``PoseWithCovariance.covariance`` (REP 103), so it is copied without reordering.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped
from sensor_msgs.msg import PointCloud2, PointField

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform, matrix_to_quat, quat_to_matrix
from hotfloc_core.types import Candidate, LocalisationResult, Submap

# robot_localization bumps zero variances to this; we never publish less.
MIN_VARIANCE = 1e-6
# Published when the localiser gives no covariance: 1 m and ~5.7 deg standard deviation.
FALLBACK_VARIANCE = (1.0, 1.0, 1.0, 0.01, 0.01, 0.01)


def clean_frame_id(frame_id: str) -> str:
    """Strip a leading '/' (tf2 rejects it; AMCL strips it too)."""
    return frame_id.lstrip('/')


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> builtin_interfaces/Time."""
    ns = int(ns)
    if ns < 0:
        raise InputError(f'negative stamp {ns} ns')
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def pointcloud2_to_submap(msg: PointCloud2) -> Submap:
    """PointCloud2 (x, y, z in ``header.frame_id``) -> Submap; raises InputError when unusable.

    Decoding (field layout, dtypes, endianness, padding, organised clouds) is the core's
    ``hotfloc_core.io.pointcloud2.decode_pointcloud2``; non-finite points are kept here and
    removed by the preprocessor.
    """
    from hotfloc_core.io.pointcloud2 import decode_pointcloud2

    decoded = decode_pointcloud2(msg)
    stamp_ns = stamp_to_ns(msg.header.stamp)
    frame_id = clean_frame_id(msg.header.frame_id) or 'base_link'
    if isinstance(decoded, Submap):
        return Submap(np.asarray(decoded.points, dtype=np.float32), stamp_ns, frame_id)
    points = decoded[0] if isinstance(decoded, tuple) else decoded
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f'decoded cloud has shape {points.shape}, expected (N, 3)')
    return Submap(np.ascontiguousarray(points[:, :3], dtype=np.float32), stamp_ns, frame_id)


def points_to_pointcloud2(points: np.ndarray, stamp_ns: int, frame_id: str) -> PointCloud2:
    """(N, 3) float32 metres -> dense little-endian PointCloud2 with fields x, y, z."""
    pts = np.ascontiguousarray(points, dtype='<f4').reshape(-1, 3)
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = 1, int(pts.shape[0])
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate('xyz')]
    msg.is_bigendian = False
    msg.point_step = 12
    msg.row_step = 12 * msg.width
    msg.is_dense = bool(np.isfinite(pts).all())
    msg.data = pts.tobytes()
    return msg


def matrix_to_pose(T: np.ndarray) -> Pose:
    """(4, 4) float64 T_frame_body -> geometry_msgs/Pose."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError('pose is not a finite 4x4 matrix')
    q = matrix_to_quat(T[:3, :3])
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = (float(v) for v in q)
    return pose


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64."""
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                  pose.orientation.w])
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise InputError('pose orientation is not a valid quaternion')
    t = np.array([pose.position.x, pose.position.y, pose.position.z])
    return make_transform(quat_to_matrix(q), t)


def odometry_to_matrix(msg) -> tuple[int, np.ndarray]:
    """nav_msgs/Odometry -> (stamp ns, (4, 4) T_odom_child)."""
    return stamp_to_ns(msg.header.stamp), pose_to_matrix(msg.pose.pose)


def matrix_to_odometry(T_odom_body: np.ndarray, stamp_ns: int, frame_id: str = 'odom',
                       child_frame_id: str = 'base_link'):
    """(4, 4) T_odom_body at ``stamp_ns`` -> nav_msgs/Odometry (pose only; the inverse of
    ``odometry_to_matrix``)."""
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.stamp = ns_to_stamp(int(stamp_ns))
    msg.header.frame_id, msg.child_frame_id = frame_id, child_frame_id
    msg.pose.pose = matrix_to_pose(T_odom_body)
    return msg


def covariance_to_msg(cov: np.ndarray | None) -> list[float]:
    """6x6 covariance -> 36 floats for PoseWithCovariance: symmetric, finite, variances >= 1e-6.

    ``None`` or a non-finite matrix gives the conservative FALLBACK_VARIANCE diagonal, so a
    consumer (robot_localization) never sees an all-zero or NaN covariance.
    """
    if cov is None:
        c = np.diag(FALLBACK_VARIANCE)
    else:
        c = np.asarray(cov, dtype=np.float64).reshape(6, 6)
        if not np.isfinite(c).all():
            c = np.diag(FALLBACK_VARIANCE)
    c = 0.5 * (c + c.T)
    d = np.clip(np.diag(c), MIN_VARIANCE, None)
    np.fill_diagonal(c, d)
    return [float(v) for v in c.reshape(-1)]


def result_to_pose_msg(result: LocalisationResult, map_frame: str) -> PoseWithCovarianceStamped:
    """Accepted LocalisationResult -> PoseWithCovarianceStamped in ``map_frame``, submap stamp."""
    if result.T_map_query is None:
        raise InputError('result has no pose')
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(result.stamp_ns)
    msg.header.frame_id = clean_frame_id(map_frame)
    msg.pose.pose = matrix_to_pose(result.T_map_query)
    msg.pose.covariance = covariance_to_msg(result.covariance)
    return msg


def candidates_to_pose_array(candidates: list[Candidate], stamp_ns: int,
                             map_frame: str) -> PoseArray:
    """Re-ranked candidates -> PoseArray of their map poses (same order as diagnostics)."""
    msg = PoseArray()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = clean_frame_id(map_frame)
    msg.poses = [matrix_to_pose(c.T_map_cand) for c in candidates]
    return msg
