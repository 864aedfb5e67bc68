"""Test stand-ins for the map tests: a small deterministic encoder and synthetic clouds.

``fake_encode`` is NOT a model: it makes a valid ``Encoding`` (voxel centroids at 3 scales,
features that are fixed functions of the centroids, parents by voxel nesting, a unit global
descriptor) so the database and build-map code can be tested without the network.
"""

from __future__ import annotations

import numpy as np
import torch

from hotfloc_core.types import Encoding, LevelFeatures

LEVEL_DIMS = [8, 16, 8]
VOXELS_M = [2.0, 4.0, 8.0]
DESC_DIM = 32
FINGERPRINT = 'fake-encoder-v1'


def _level(points: np.ndarray, voxel: float, dim: int, seed: int):
    keys = np.floor(points / voxel).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cent = np.zeros((uniq.shape[0], 3))
    np.add.at(cent, inv, points)
    cent /= np.bincount(inv, minlength=uniq.shape[0])[:, None]
    proj = np.random.default_rng(seed).normal(size=(3, dim))
    return cent.astype(np.float32), np.sin(cent @ proj).astype(np.float32), uniq


def fake_encode(clouds: list[torch.Tensor]) -> Encoding:
    """list of (N_i, 3) float32 clouds -> Encoding with LEVEL_DIMS levels and DESC_DIM desc."""
    per_level: list[list] = [[] for _ in LEVEL_DIMS]
    descs = []
    for b, cloud in enumerate(clouds):
        pts = cloud.detach().cpu().numpy().astype(np.float64)
        levels = [_level(pts, v, d, s) for s, (v, d) in enumerate(zip(VOXELS_M, LEVEL_DIMS))]
        offsets = [sum(len(x[0]) for x in per_level[s]) for s in range(len(LEVEL_DIMS))]
        for s, (cent, feats, keys) in enumerate(levels):
            if s + 1 < len(levels):
                coarse_keys = levels[s + 1][2]
                lookup = {tuple(k): i for i, k in enumerate(coarse_keys)}
                scale = int(VOXELS_M[s + 1] / VOXELS_M[s])
                parent = np.array([lookup[tuple(np.floor_divide(k, scale))] for k in keys])
                parent = parent + offsets[s + 1]
            else:
                parent = np.full(len(cent), -1)
            per_level[s].append((cent, feats, parent, np.full(len(cent), b)))
        hist = np.histogram(np.linalg.norm(pts, axis=1), bins=DESC_DIM // 2, range=(0, 40))[0]
        zh = np.histogram(pts[:, 2], bins=DESC_DIM // 2, range=(-5, 15))[0]
        d = np.concatenate([hist, zh]).astype(np.float64) + 1e-3
        descs.append(d / np.linalg.norm(d))
    out = []
    for parts in per_level:
        cat = [np.concatenate([p[j] for p in parts]) for j in range(4)]
        out.append(LevelFeatures(torch.from_numpy(cat[0]), torch.from_numpy(cat[1]),
                                 torch.from_numpy(cat[2].astype(np.int64)),
                                 torch.from_numpy(cat[3].astype(np.int64))))
    return Encoding(out, torch.from_numpy(np.stack(descs).astype(np.float32)))


def random_cloud(rng: np.random.Generator, n: int = 400, extent_m: float = 20.0) -> np.ndarray:
    """(n, 3) float32 points: a noisy ground plane plus a few vertical 'trunks'."""
    ground = np.c_[rng.uniform(-extent_m, extent_m, (n // 2, 2)), rng.normal(0, 0.1, n // 2)]
    centres = rng.uniform(-extent_m, extent_m, (8, 2))
    idx = rng.integers(0, 8, n - n // 2)
    trunks = np.c_[centres[idx] + rng.normal(0, 0.2, (len(idx), 2)),
                   rng.uniform(0, 10, len(idx))]
    return np.concatenate([ground, trunks]).astype(np.float32)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    from hotfloc_core.geometry import make_transform, random_rotation

    return make_transform(random_rotation(rng), rng.uniform(-100, 100, 3))


def write_bag(path, storage: str, clouds, cloud_stamps_ns, poses, pose_stamps_ns,
              pose_type: str = 'PoseStamped', pose_topic: str = '/gt_pose',
              cloud_topic: str = '/submap', extra_topics: bool = True, drop_z_at=()):
    """Write a tiny rosbag2 (storage 'mcap' or 'sqlite3') with rosbags: PointCloud2 clouds and
    poses of ``pose_type`` (PoseStamped, PoseWithCovarianceStamped, Odometry or TF with child
    frame base_link). ``extra_topics`` adds a /odom Odometry and a /status String topic; clouds
    whose index is in ``drop_z_at`` are written without their z field (unusable messages)."""
    from pathlib import Path

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from hotfloc_core.geometry import matrix_to_quat
    from hotfloc_core.io.pointcloud2 import encode_xyz

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    Time, Header = t['builtin_interfaces/msg/Time'], t['std_msgs/msg/Header']

    def header(ns, frame):
        return Header(Time(ns // 10**9, ns % 10**9), frame)

    def pose_msg(T):
        q = matrix_to_quat(T[:3, :3])
        return t['geometry_msgs/msg/Pose'](t['geometry_msgs/msg/Point'](*T[:3, 3]),
                                           t['geometry_msgs/msg/Quaternion'](*q))

    def cloud_msg(pts, ns, drop_z=False):
        e = encode_xyz(pts)
        fields = [t['sensor_msgs/msg/PointField'](n, o, d, c) for n, o, d, c in e['fields']
                  if not (drop_z and n == 'z')]
        return t['sensor_msgs/msg/PointCloud2'](header(ns, 'base_link'), 1, e['width'], fields,
                                                False, 12, e['row_step'], e['data'], True)

    def pose_of(kind, T, ns):
        cov = np.zeros(36)
        if kind == 'PoseStamped':
            return 'geometry_msgs/msg/PoseStamped', t['geometry_msgs/msg/PoseStamped'](
                header(ns, 'map'), pose_msg(T))
        pwc = t['geometry_msgs/msg/PoseWithCovariance'](pose_msg(T), cov)
        if kind == 'PoseWithCovarianceStamped':
            return 'geometry_msgs/msg/PoseWithCovarianceStamped', t[
                'geometry_msgs/msg/PoseWithCovarianceStamped'](header(ns, 'map'), pwc)
        if kind == 'Odometry':
            twist = t['geometry_msgs/msg/TwistWithCovariance'](t['geometry_msgs/msg/Twist'](
                t['geometry_msgs/msg/Vector3'](0, 0, 0), t['geometry_msgs/msg/Vector3'](0, 0, 0)),
                cov)
            return 'nav_msgs/msg/Odometry', t['nav_msgs/msg/Odometry'](
                header(ns, 'map'), 'base_link', pwc, twist)
        q = matrix_to_quat(T[:3, :3])
        tf = t['geometry_msgs/msg/TransformStamped'](header(ns, 'map'), 'base_link', t[
            'geometry_msgs/msg/Transform'](t['geometry_msgs/msg/Vector3'](*T[:3, 3]),
                                           t['geometry_msgs/msg/Quaternion'](*q)))
        other = t['geometry_msgs/msg/TransformStamped'](header(ns, 'base_link'), 'lidar', t[
            'geometry_msgs/msg/Transform'](t['geometry_msgs/msg/Vector3'](1, 2, 3),
                                           t['geometry_msgs/msg/Quaternion'](0, 0, 0, 1)))
        return 'tf2_msgs/msg/TFMessage', t['tf2_msgs/msg/TFMessage']([other, tf])

    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    msgs = []
    for i, (pts, ns) in enumerate(zip(clouds, cloud_stamps_ns)):
        msgs.append((cloud_topic, 'sensor_msgs/msg/PointCloud2',
                     cloud_msg(pts, ns, i in drop_z_at), ns))
    for T, ns in zip(poses, pose_stamps_ns):
        msgs.append((pose_topic, *pose_of(pose_type, T, ns), ns))
        if extra_topics:
            msgs.append(('/odom', *pose_of('Odometry', np.eye(4), ns), ns))
    if extra_topics:
        msgs.append(('/status', 'std_msgs/msg/String', t['std_msgs/msg/String']('hi'), 0))
    with Writer(Path(path), version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, msgtype, msg, ns in msgs:  # record order = list order (may be unsorted)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], max(ns, 0), ts.serialize_cdr(msg, msgtype))
    return Path(path)
