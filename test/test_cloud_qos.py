"""reliability auto: a best-effort and a reliable cloud subscription, each cloud passed once.

Real rclpy / DDS in this process, two nodes on a private domain: a reliable publisher (the
rclpy default) matches both subscriptions and every cloud arrives once; a best-effort
publisher (sensor-data QoS) matches only the best-effort one, and again every cloud once.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from ros_harness import unique_domain_id
from sensor_msgs.msg import PointCloud2

from hotfloc_ros.conversions import points_to_pointcloud2
from hotfloc_ros.qos import DuplicateFilter, subscribe_clouds


def _cloud(i: int) -> PointCloud2:
    pts = np.random.default_rng(i).normal(0, 5, (200, 3)).astype(np.float32)
    return points_to_pointcloud2(pts, 1_000_000_000 * (i + 1), 'base_link')


def test_duplicate_filter_passes_each_stamp_once():
    f = DuplicateFilter(size=4)
    msgs = [_cloud(i) for i in range(6)]
    assert [f.first(m) for m in msgs] == [True] * 6
    assert [f.first(m) for m in msgs[-4:]] == [False] * 4 and f.duplicates == 4
    assert f.first(msgs[0])                  # forgotten beyond the window: passed again


@pytest.mark.parametrize('publisher', ['reliable', 'best_effort'])
def test_auto_gets_every_cloud_once_from_either_publisher(publisher):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=unique_domain_id())
    try:
        sub_node = rclpy.create_node('qos_sub', context=ctx)
        pub_node = rclpy.create_node('qos_pub', context=ctx)
        got = []
        dedupe = subscribe_clouds(sub_node, PointCloud2, '/cloud',
                                  lambda m: got.append(m.header.stamp.sec), 'auto')
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) \
            if publisher == 'reliable' else qos_profile_sensor_data
        pub = pub_node.create_publisher(PointCloud2, '/cloud', qos)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(sub_node)
        ex.add_node(pub_node)
        deadline = time.monotonic() + 10
        want = 2 if publisher == 'reliable' else 1       # subscriptions matched
        while pub.get_subscription_count() < want and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert pub.get_subscription_count() == want
        for _ in range(10):                               # let both readers see the writer
            ex.spin_once(timeout_sec=0.05)
        for i in range(5):
            pub.publish(_cloud(i))
            ex.spin_once(timeout_sec=0.05)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert sorted(got) == [1, 2, 3, 4, 5]
        if publisher == 'reliable':
            assert dedupe.duplicates >= 1
        else:
            assert dedupe.duplicates == 0
        ex.shutdown()
    finally:
        rclpy.shutdown(context=ctx)
