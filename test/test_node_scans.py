"""`input_mode:=scans`: raw scans + nav_msgs/Odometry are accumulated into a submap and localised.

The scans are one map submap cut into pieces, each expressed in the body frame of a moving
odometry pose; once the travel reaches ``accumulate_distance_m`` the node's accumulated cloud in
the newest body frame is exactly that submap, so the pose must land on its ground truth.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import installed_env
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.msg import Odometry
from node_fixtures import NODE_OVERRIDES, make_test_map
from ros_harness import NodeProcess, Probe, ros_env, unique_domain_id

from hotfloc_core.geometry import apply, invert, make_transform, rotation_z
from hotfloc_ros.conversions import (
    matrix_to_pose,
    ns_to_stamp,
    points_to_pointcloud2,
    pose_to_matrix,
)

pytestmark = pytest.mark.ros
TIMEOUT_S = 180


def test_scans_and_odometry_accumulate_into_a_localised_submap(colcon_install, tmp_path):
    tm = make_test_map(tmp_path, num_submaps=3, seed=6)
    params = {'/**': {'ros__parameters': {
        **NODE_OVERRIDES, 'map_path': str(tm.map_path), 'weights': str(tm.weights),
        'input_mode': 'scans', 'accumulate_distance_m': 3.0, 'cloud_topic': 'scan',
        'odom_topic': 'odom'}}}
    (tmp_path / 'params.yaml').write_text(yaml.safe_dump(params))
    domain = unique_domain_id()
    exe = colcon_install / 'hotfloc_ros' / 'lib' / 'hotfloc_ros' / 'localiser'
    proc = NodeProcess([str(exe), '--ros-args', '--params-file', str(tmp_path / 'params.yaml')],
                       ros_env(domain, installed_env(colcon_install)), tmp_path / 'node.log')
    probe = Probe(domain, cloud_topic='scan')
    odom_pub = probe.node.create_publisher(Odometry, 'odom', 50)
    try:
        assert probe.wait_for(lambda: any(s.level == DiagnosticStatus.OK
                                          for s in probe.statuses('node')), TIMEOUT_S), \
            proc.log_text()
        assert probe.wait_for(lambda: probe.cloud_pub.get_subscription_count() > 0
                              and odom_pub.get_subscription_count() > 0, 30)
        i = 2
        submap = tm.submaps[i]
        rng = np.random.default_rng(0)
        parts = np.array_split(rng.permutation(len(submap)), 4)
        # Odometry: 1 m steps along x with a little yaw; the last pose is the submap's body.
        T_odom = [make_transform(rotation_z(0.05 * k), [1.0 * k, 0.0, 0.0]) for k in range(4)]
        base = 7_000_000_000
        for k, (idx, T) in enumerate(zip(parts, T_odom)):
            stamp = base + k * 100_000_000
            odom = Odometry()
            odom.header.stamp = ns_to_stamp(stamp)
            odom.header.frame_id, odom.child_frame_id = 'odom', 'base_link'
            odom.pose.pose = matrix_to_pose(T)
            odom_pub.publish(odom)
            # Points of this scan in its own body frame (they are in the last body frame).
            scan = apply(invert(T) @ T_odom[-1], submap[idx]).astype(np.float32)
            probe.cloud_pub.publish(points_to_pointcloud2(scan, stamp, 'base_link'))
        last = base + 3 * 100_000_000
        # One more odometry message after the last scan (the node waits for odometry to catch up).
        odom = Odometry()
        odom.header.stamp = ns_to_stamp(last + 50_000_000)
        odom.pose.pose = matrix_to_pose(T_odom[-1])
        odom_pub.publish(odom)

        def pose():
            with probe.lock:
                return [m for _, m in probe.poses if m.header.stamp == ns_to_stamp(last)]

        assert probe.wait_for(pose, TIMEOUT_S), proc.log_text()
        d = invert(tm.T_map_body[i]) @ pose_to_matrix(pose()[0].pose.pose)
        assert np.linalg.norm(d[:3, 3]) < 2.0
        assert proc.alive()
    finally:
        probe.close()
        proc.stop()
