"""rclpy imports and a PointCloud2 crosses a process boundary over real DDS."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytestmark = pytest.mark.ros

PUBLISHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    import rclpy
    from sensor_msgs.msg import PointCloud2, PointField
    rclpy.init()
    node = rclpy.create_node('roundtrip_pub')
    pub = node.create_publisher(PointCloud2, 'roundtrip_cloud', 10)
    pts = np.random.default_rng(7).normal(size=(500, 3)).astype(np.float32)
    msg = PointCloud2()
    msg.header.frame_id = 'base_link'
    msg.height, msg.width = 1, len(pts)
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate('xyz')]
    msg.point_step, msg.row_step, msg.is_dense = 12, 12 * len(pts), True
    msg.data = pts.tobytes()
    end = time.time() + 60
    while time.time() < end:
        pub.publish(msg)
        rclpy.spin_once(node, timeout_sec=0.1)
""")


def test_pointcloud2_between_processes():
    import rclpy
    from sensor_msgs.msg import PointCloud2

    env = dict(os.environ, ROS_DOMAIN_ID=str(40 + os.getpid() % 50))
    os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
    pub = subprocess.Popen([sys.executable, '-c', PUBLISHER], env=env)
    try:
        rclpy.init()
        node = rclpy.create_node('roundtrip_sub')
        got = []
        node.create_subscription(PointCloud2, 'roundtrip_cloud', got.append, 10)
        import time
        end = time.time() + 45
        while not got and time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.2)
        node.destroy_node()
        rclpy.shutdown()
    finally:
        pub.kill()
        pub.wait()
    assert got, 'no PointCloud2 arrived from the publisher process'
    msg = got[0]
    pts = np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(-1, 3)
    expected = np.random.default_rng(7).normal(size=(500, 3)).astype(np.float32)
    np.testing.assert_array_equal(pts, expected)
    assert msg.header.frame_id == 'base_link'
