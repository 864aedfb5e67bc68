"""TF chains: map -> odom -> base_link -> sensor composed like tf2, from a tree and from a bag
whose clouds are in the sensor frame (static extrinsic on /tf_static)."""

import numpy as np
import pytest

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import invert, make_transform, rotation_z
from hotfloc_core.io import bags, open_source
from hotfloc_core.io.tf_tree import TfTree

S = 1_000_000_000
T_BASE_SENSOR = make_transform(rotation_z(0.3), [0.4, -0.1, 1.2])


def T_map_odom(t_s: float) -> np.ndarray:
    """Slow drift correction: fixed yaw, translation linear in time (interpolation is exact)."""
    return make_transform(rotation_z(0.7), [5.0 + 0.2 * t_s, -3.0, 0.1])


def T_odom_base(t_s: float) -> np.ndarray:
    return make_transform(rotation_z(-1.1), [2.0 * t_s, 0.5 * t_s, 0.0])


def _tree() -> TfTree:
    tree = TfTree(max_gap_s=1.5)
    for k in range(5):                                   # 1 Hz
        tree.add('map', 'odom', k * S, T_map_odom(k))
    for k in range(41):                                  # 10 Hz
        tree.add('odom', '/base_link', k * S // 10, T_odom_base(k / 10))
    tree.add('base_link', 'os_sensor', 0, T_BASE_SENSOR, static=True)
    tree.add('base_link', 'imu', 0, make_transform(np.eye(3), [0, 0, 0.3]), static=True)
    return tree


def test_lookup_composes_the_chain_through_the_common_ancestor():
    tree = _tree()
    t = int(2.35 * S)
    want = T_map_odom(2.35) @ T_odom_base(2.35) @ T_BASE_SENSOR
    np.testing.assert_allclose(tree.lookup('map', 'os_sensor', t), want, atol=1e-9)
    np.testing.assert_allclose(tree.lookup('os_sensor', 'map', t), invert(want), atol=1e-9)
    imu_sensor = tree.lookup('imu', 'os_sensor', t)       # siblings under base_link
    np.testing.assert_allclose(imu_sensor[:3, 3], T_BASE_SENSOR[:3, 3] - [0, 0, 0.3],
                               atol=1e-12)
    assert tree.root('os_sensor') == 'map'
    assert tree.lookup('map', 'os_sensor', 5 * S) is None           # after the last map->odom
    tree.add('world', 'other', 0, np.eye(4), static=True)
    with pytest.raises(InputError, match='not connected'):
        tree.lookup('map', 'other', t)


def _write_tf_bag(path, storage='mcap'):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from hotfloc_core.geometry import matrix_to_quat
    from hotfloc_core.io.pointcloud2 import encode_xyz

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    Time, Header = t['builtin_interfaces/msg/Time'], t['std_msgs/msg/Header']
    V3, Q = t['geometry_msgs/msg/Vector3'], t['geometry_msgs/msg/Quaternion']

    def tf(ns, parent, child, T):
        return t['geometry_msgs/msg/TransformStamped'](
            Header(Time(ns // S, ns % S), parent), child,
            t['geometry_msgs/msg/Transform'](V3(*T[:3, 3]), Q(*matrix_to_quat(T[:3, :3]))))

    rng = np.random.default_rng(0)
    clouds = [(int((0.55 + k) * S), rng.normal(0, 5, (50, 3)).astype(np.float32))
              for k in range(4)]
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c_tf = w.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=ts)
        c_static = w.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=ts)
        c_cloud = w.add_connection('/points', 'sensor_msgs/msg/PointCloud2', typestore=ts)
        msg = t['tf2_msgs/msg/TFMessage']([tf(0, 'base_link', 'os_sensor', T_BASE_SENSOR)])
        w.write(c_static, 0, ts.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'))
        for k in range(41):
            ns = k * S // 10
            edges = [tf(ns, 'odom', 'base_link', T_odom_base(k / 10))]
            if k % 10 == 0:
                edges.append(tf(ns, 'map', 'odom', T_map_odom(k // 10)))
            msg = t['tf2_msgs/msg/TFMessage'](edges)
            w.write(c_tf, ns, ts.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'))
        for ns, pts in clouds:
            e = encode_xyz(pts)
            fields = [t['sensor_msgs/msg/PointField'](n, o, d, c) for n, o, d, c in e['fields']]
            msg = t['sensor_msgs/msg/PointCloud2'](Header(Time(ns // S, ns % S), 'os_sensor'), 1,
                                                   e['width'], fields, False, 12, e['row_step'],
                                                   e['data'], True)
            w.write(c_cloud, ns, ts.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2'))
    return path, clouds


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_clouds_in_a_sensor_frame_get_the_composed_tf_pose(tmp_path, storage):
    bag, clouds = _write_tf_bag(tmp_path / 'tf_chain', storage)
    src = open_source(bag, pose_topic='/tf:base_link')
    got = list(src)
    assert len(got) == len(clouds) and src.skipped_no_pose == 0
    for (submap, T), (ns, pts) in zip(got, clouds):
        s = ns / S
        want = T_map_odom(s) @ T_odom_base(s) @ T_BASE_SENSOR
        assert submap.frame_id == 'os_sensor'
        np.testing.assert_allclose(T, want, atol=1e-6)
        np.testing.assert_array_equal(submap.points, pts)
    # an explicit target frame; the body pose alone (no sensor extrinsic) from read_poses
    stamps, poses = bags.read_poses(bag, '/tf:odom>base_link')
    np.testing.assert_allclose(poses[7], T_odom_base(stamps[7] / S), atol=1e-6)
    with pytest.raises(InputError, match="TF frame 'base_lnk' not found.*base_link"):
        bags.read_poses(bag, '/tf:base_lnk')
