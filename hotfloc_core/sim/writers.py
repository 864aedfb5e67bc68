"""Writers for simulator output: folder datasets, rosbag2 sessions (mcap / sqlite3), splits.json.

Folder dataset: ``DIR/submaps/NNNNNN.npy`` ((N, 3) float32 body frame) + ``DIR/poses.csv``
(``file,stamp_ns,x,y,z,qx,qy,qz,qw`` = T_map_body). Bags: ``/submap`` sensor_msgs/PointCloud2
(frame ``base_link``, float32 x, y, z), ``/gt_pose`` geometry_msgs/PoseStamped (frame ``map``),
``/odom`` nav_msgs/Odometry (frame ``odom``, child ``base_link``) at the odometry rate.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import matrix_to_quat

POSES_HEADER = 'file,stamp_ns,x,y,z,qx,qy,qz,qw'


def write_folder(out_dir: Path, clouds: list[np.ndarray], T_map_body: np.ndarray,
                 stamps_ns: np.ndarray) -> None:
    """Write a folder dataset (clouds (N_i, 3) float32 in their body frames)."""
    out_dir = Path(out_dir)
    (out_dir / 'submaps').mkdir(parents=True, exist_ok=True)
    lines = [POSES_HEADER]
    for i, (pts, T, st) in enumerate(zip(clouds, T_map_body, stamps_ns)):
        name = f'{i:06d}.npy'
        np.save(out_dir / 'submaps' / name, np.ascontiguousarray(pts, np.float32))
        q = matrix_to_quat(T[:3, :3])
        lines.append(f'submaps/{name},{int(st)},{T[0, 3]:.6f},{T[1, 3]:.6f},{T[2, 3]:.6f},'
                     f'{q[0]:.9f},{q[1]:.9f},{q[2]:.9f},{q[3]:.9f}')
    (out_dir / 'poses.csv').write_text('\n'.join(lines) + '\n')


def _time(ts, stamp_ns: int):
    Time = ts.types['builtin_interfaces/msg/Time']
    return Time(sec=int(stamp_ns // 10 ** 9), nanosec=int(stamp_ns % 10 ** 9))


def _header(ts, stamp_ns: int, frame: str):
    return ts.types['std_msgs/msg/Header'](stamp=_time(ts, stamp_ns), frame_id=frame)


def _pose(ts, T: np.ndarray):
    t = ts.types
    q = matrix_to_quat(T[:3, :3])
    return t['geometry_msgs/msg/Pose'](
        position=t['geometry_msgs/msg/Point'](x=float(T[0, 3]), y=float(T[1, 3]),
                                              z=float(T[2, 3])),
        orientation=t['geometry_msgs/msg/Quaternion'](x=float(q[0]), y=float(q[1]),
                                                      z=float(q[2]), w=float(q[3])))


def pointcloud2(ts, points: np.ndarray, stamp_ns: int, frame: str = 'base_link'):
    """sensor_msgs/PointCloud2 of (N, 3) float32 points (x, y, z; little endian, dense)."""
    t = ts.types
    PointField = t['sensor_msgs/msg/PointField']
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate('xyz')]
    pts = np.ascontiguousarray(points, '<f4')
    return t['sensor_msgs/msg/PointCloud2'](
        header=_header(ts, stamp_ns, frame), height=1, width=len(pts), fields=fields,
        is_bigendian=False, point_step=12, row_step=12 * len(pts),
        data=pts.view(np.uint8).reshape(-1), is_dense=True)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a (3, 3) rotation (angles below pi)."""
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return skew / 2.0
    return skew * (angle / (2.0 * np.sin(angle)))


def write_bag(path: Path, session, storage: str = 'mcap') -> None:
    """rosbag2 of one SessionData (see module doc for topics)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    plugins = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise InputError(f"storage '{storage}': expected mcap or sqlite3")
    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    path = Path(path)
    if path.exists():
        import shutil
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    traj = session.trajectory
    with Writer(path, version=9, storage_plugin=plugins[storage]) as writer:
        c_cloud = writer.add_connection('/submap', 'sensor_msgs/msg/PointCloud2', typestore=ts)
        c_gt = writer.add_connection('/gt_pose', 'geometry_msgs/msg/PoseStamped', typestore=ts)
        c_odom = writer.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=ts)
        events = [(int(s), 1, i) for i, s in enumerate(session.stamps_ns)]
        events += [(int(s), 0, i) for i, s in enumerate(traj.stamps_ns)]
        events.sort()
        cov = np.zeros(36)
        cov[[0, 7, 14]] = 0.01
        cov[[21, 28, 35]] = 0.001
        dt = np.diff(traj.stamps_ns, prepend=traj.stamps_ns[0] - 10 ** 8) * 1e-9
        for stamp, kind, i in events:
            if kind == 0:
                T = session.T_odom_body[i]
                prev = session.T_odom_body[max(i - 1, 0)]
                inc = np.linalg.solve(prev, T)
                v = inc[:3, 3] / max(dt[i], 1e-3)
                w = _rotvec(inc[:3, :3]) / max(dt[i], 1e-3)
                msg = t['nav_msgs/msg/Odometry'](
                    header=_header(ts, stamp, 'odom'), child_frame_id='base_link',
                    pose=t['geometry_msgs/msg/PoseWithCovariance'](pose=_pose(ts, T),
                                                                   covariance=cov),
                    twist=t['geometry_msgs/msg/TwistWithCovariance'](
                        twist=t['geometry_msgs/msg/Twist'](
                            linear=t['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]),
                                                                  z=float(v[2])),
                            angular=t['geometry_msgs/msg/Vector3'](x=float(w[0]), y=float(w[1]),
                                                                   z=float(w[2]))),
                        covariance=cov))
                writer.write(c_odom, stamp, ts.serialize_cdr(msg, 'nav_msgs/msg/Odometry'))
            else:
                cloud = pointcloud2(ts, session.submaps[i], stamp)
                writer.write(c_cloud, stamp,
                             ts.serialize_cdr(cloud, 'sensor_msgs/msg/PointCloud2'))
                gt = t['geometry_msgs/msg/PoseStamped'](
                    header=_header(ts, stamp, 'map'), pose=_pose(ts, session.T_map_body[i]))
                writer.write(c_gt, stamp, ts.serialize_cdr(gt, 'geometry_msgs/msg/PoseStamped'))


def positive_pairs(query_xyz: np.ndarray, db_xyz: np.ndarray, radius: float,
                   planar: bool = True) -> list[list[int]]:
    """For each query position, sorted indices of database positions within ``radius`` m
    (planar distance by default)."""
    k = 2 if planar else 3
    if len(db_xyz) == 0:
        return [[] for _ in query_xyz]
    tree = cKDTree(db_xyz[:, :k])
    return [sorted(int(j) for j in js) for js in tree.query_ball_point(query_xyz[:, :k], radius)]


def write_splits(path: Path, sessions: list, aerial=None, positive_radius_m: float = 3.0,
                 cross_radius_m: float = 30.0, train_sessions: list[str] | None = None) -> dict:
    """splits.json (schema in docs/data.md)."""
    names = [s.name for s in sessions]
    db = sessions[0]
    db_xyz = db.T_map_body[:, :3, 3]
    data = {
        'schema': 'hotfloc-sim-splits/1',
        'database': [names[0]],
        'query': names[1:],
        'train': train_sessions if train_sessions is not None else names,
        'aerial': 'aerial' if aerial is not None else None,
        'positive_radius_m': positive_radius_m,
        'cross_source_radius_m': cross_radius_m,
        'train_positive_radius_m': 3.0,
        'train_negative_radius_m': 20.0,
        'num_submaps': {s.name: len(s.submaps) for s in sessions},
        'positives': {},
        'aerial_positives': {},
    }
    for q in sessions[1:]:
        q_xyz = q.T_map_body[:, :3, 3]
        data['positives'][q.name] = {names[0]: positive_pairs(q_xyz, db_xyz, positive_radius_m)}
    if aerial is not None and len(aerial.T_map_tile):
        a_xyz = aerial.T_map_tile[:, :3, 3]
        for s in sessions:
            data['aerial_positives'][s.name] = positive_pairs(
                s.T_map_body[:, :3, 3], a_xyz, cross_radius_m)
    with_pos = [sum(1 for p in v[names[0]] if p) / max(len(v[names[0]]), 1)
                for v in data['positives'].values()]
    data['query_fraction_with_positive'] = dict(zip(names[1:], with_pos))
    Path(path).write_text(json.dumps(data, indent=1))
    return data
