"""The installed localiser process without a map: parameter rejection, bad clouds, reload faults.

Real rclpy over DDS in a private ROS domain; the node is the colcon-installed executable.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import installed_env
from diagnostic_msgs.msg import DiagnosticStatus
from ros_harness import NodeProcess, Probe, ros_env, unique_domain_id
from sensor_msgs.msg import PointCloud2, PointField

from hotfloc_ros.conversions import ns_to_stamp, points_to_pointcloud2
from hotfloc_ros.diagnostics import status_values

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def bare_node(colcon_install, tmp_path_factory):
    domain = unique_domain_id()
    exe = colcon_install / 'hotfloc_ros' / 'lib' / 'hotfloc_ros' / 'localiser'
    log = tmp_path_factory.mktemp('node') / 'localiser.log'
    proc = NodeProcess([str(exe), '--ros-args', '-p', 'publish_rate_limit:=0.0'],
                       ros_env(domain, installed_env(colcon_install)), log)
    probe = Probe(domain)
    try:
        assert probe.set_params.wait_for_service(timeout_sec=60), proc.log_text()
        yield proc, probe
    finally:
        probe.close()
        proc.stop()


def _bad_cloud(stamp_ns: int) -> PointCloud2:
    """A cloud with only x and y fields (no z): unusable."""
    pts = np.zeros((10, 2), np.float32)
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = 'base_link'
    msg.height, msg.width = 1, 10
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate('xy')]
    msg.point_step, msg.row_step = 8, 80
    msg.data = pts.tobytes()
    return msg


def test_invalid_parameter_rejected_with_reason(bare_node):
    proc, probe = bare_node
    res = probe.set_parameter('accept.min_inlier_ratio', 1.5)
    assert not res.successful
    assert 'accept.min_inlier_ratio' in res.reason and 'maximum' in res.reason
    res = probe.set_parameter('reranker', 'bogus')
    assert not res.successful and 'msgv' in res.reason
    res = probe.set_parameter('retrieval.top_k', 'twenty')
    assert not res.successful and 'integer' in res.reason
    res = probe.set_parameter('runtime.device', 'cuda')
    assert not res.successful and 'read-only' in res.reason.lower()
    res = probe.set_parameter('retrieval.top_k', 7)
    assert res.successful, res.reason
    res = probe.set_parameter('accept.min_inliers', 20)
    assert res.successful, res.reason
    assert proc.alive()


def test_bad_cloud_gives_error_diagnostic_and_node_survives(bare_node):
    proc, probe = bare_node
    stamps = [1_000_000_001, 1_000_000_002]
    probe.cloud_pub.publish(_bad_cloud(stamps[0]))

    def error_for(stamp):
        return [s for s in probe.statuses()
                if status_values(s).get('stamp_ns') == str(stamp)]

    assert probe.wait_for(lambda: error_for(stamps[0]), 30), proc.log_text()
    (status,) = error_for(stamps[0])[:1]
    assert status.level == DiagnosticStatus.ERROR
    assert 'z' in status_values(status)['reason']
    # A good cloud after the bad one is still processed (here: no map loaded -> ERROR says so).
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    probe.cloud_pub.publish(points_to_pointcloud2(pts, stamps[1], 'base_link'))
    assert probe.wait_for(lambda: error_for(stamps[1]), 30), proc.log_text()
    assert 'no map' in status_values(error_for(stamps[1])[0])['reason']
    assert proc.alive()


def test_reload_to_bad_path_reports_and_keeps_running(bare_node, tmp_path):
    proc, probe = bare_node
    missing = tmp_path / 'no_such_map'
    assert probe.set_parameter('map_path', str(missing)).successful
    res = probe.trigger(probe.reload, timeout=120)
    assert not res.success, proc.log_text()
    assert str(missing) in res.message
    # Heartbeat keeps flowing with the node status.
    n = len(probe.statuses('node'))
    assert probe.wait_for(lambda: len(probe.statuses('node')) > n, 10)
    assert probe.statuses('node')[-1].level == DiagnosticStatus.ERROR
    res = probe.trigger(probe.relocalise)
    assert res.success
    assert proc.alive()


def test_paths_in_parameters_are_not_expanded_or_executed(bare_node, tmp_path):
    proc, probe = bare_node
    marker = tmp_path / 'pwned'
    for path in (f'$(touch {marker})', f'`touch {marker}`', '~/map', '$HOME/map'):
        assert probe.set_parameter('map_path', path).successful
        res = probe.trigger(probe.reload, timeout=120)
        assert not res.success and repr(path) in res.message, res.message
    assert not marker.exists()
    assert proc.alive()


def test_invalid_startup_parameter_exits_with_the_reason(colcon_install, tmp_path):
    import subprocess

    exe = colcon_install / 'hotfloc_ros' / 'lib' / 'hotfloc_ros' / 'localiser'
    proc = subprocess.run([str(exe), '--ros-args', '-p', 'accept.min_inlier_ratio:=3.0'],
                          env=ros_env(unique_domain_id(), installed_env(colcon_install)),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert 'accept.min_inlier_ratio' in proc.stderr and 'maximum' in proc.stderr
