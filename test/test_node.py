"""The colcon-installed localiser node localises PointCloud2 submaps from another process.

Real rclpy over DDS in a private ROS domain: the test process publishes simulated submaps and
records ``~/pose``, ``~/candidates`` and ``/diagnostics`` of the node process.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import yaml
from conftest import installed_env
from diagnostic_msgs.msg import DiagnosticStatus
from node_fixtures import NODE_OVERRIDES, make_test_map, write_shifted_map
from ros_harness import NodeProcess, Probe, ros_env, unique_domain_id
from sensor_msgs.msg import PointCloud2

from hotfloc_core.geometry import invert
from hotfloc_ros.conversions import ns_to_stamp, points_to_pointcloud2, pose_to_matrix
from hotfloc_ros.diagnostics import status_values

pytestmark = pytest.mark.ros
TIMEOUT_S = 180  # one localisation takes seconds; the shared CI CPU can be very slow


@pytest.fixture(scope='module')
def live(colcon_install, tmp_path_factory):
    out = tmp_path_factory.mktemp('node_map')
    tm = make_test_map(out)
    params = {'/**': {'ros__parameters': {
        **NODE_OVERRIDES, 'map_path': str(tm.map_path), 'weights': str(tm.weights),
        'map_frame': '/map'}}}
    params_file = out / 'params.yaml'
    params_file.write_text(yaml.safe_dump(params))
    domain = unique_domain_id()
    exe = colcon_install / 'hotfloc_ros' / 'lib' / 'hotfloc_ros' / 'localiser'
    proc = NodeProcess([str(exe), '--ros-args', '--params-file', str(params_file)],
                       ros_env(domain, installed_env(colcon_install)), out / 'localiser.log')
    probe = Probe(domain)
    try:
        ok = probe.wait_for(lambda: any(s.level == DiagnosticStatus.OK
                                        for s in probe.statuses('node')), TIMEOUT_S)
        assert ok, f'node never reported a loaded map:\n{proc.log_text()}'
        yield tm, proc, probe
    finally:
        probe.close()
        proc.stop()


def _cloud(tm, i: int, stamp_ns: int) -> PointCloud2:
    return points_to_pointcloud2(tm.submaps[i], stamp_ns, 'base_link')


def _pose_for(probe: Probe, stamp_ns: int):
    with probe.lock:
        return [m for _, m in probe.poses if m.header.stamp == ns_to_stamp(stamp_ns)]


def _status_for(probe: Probe, stamp_ns: int):
    return [s for s in probe.statuses() if status_values(s).get('stamp_ns') == str(stamp_ns)]


def _errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    d = invert(T_gt) @ T_est
    rre = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), float(rre)


def test_pose_within_tolerance_and_diagnostics_carry_candidates(live):
    tm, proc, probe = live
    i, stamp = 1, int(tm.stamps_ns[1])
    probe.cloud_pub.publish(_cloud(tm, i, stamp))
    assert probe.wait_for(lambda: _pose_for(probe, stamp), TIMEOUT_S), proc.log_text()
    msg = _pose_for(probe, stamp)[0]
    assert msg.header.frame_id == 'map'  # leading '/' stripped
    rte, rre = _errors(pose_to_matrix(msg.pose.pose), tm.T_map_body[i])
    assert rte < 2.0 and rre < 5.0, (rte, rre)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.isfinite(cov).all() and (np.diag(cov) > 0).all()
    np.testing.assert_allclose(cov, cov.T)

    assert probe.wait_for(lambda: _status_for(probe, stamp), 30)
    values = status_values(_status_for(probe, stamp)[0])
    ids = [int(v) for v in values['candidate_ids'].split(',')]
    assert ids[0] == i and sorted(ids) == list(range(len(tm.submaps)))
    assert len(values['retrieval_scores'].split(',')) == len(ids)
    assert int(values['inliers']) >= 12 and values['matched_index'] == str(i)
    for stage in ('decode', 'preprocess', 'encode', 'retrieve', 'register', 'total'):
        assert float(values[f'{stage}_ms']) >= 0.0
    with probe.lock:
        arrays = [a for a in probe.candidates if a.header.stamp == ns_to_stamp(stamp)]
    assert arrays and len(arrays[0].poses) == len(ids)
    first = pose_to_matrix(arrays[0].poses[0])
    np.testing.assert_allclose(first[:3, 3], tm.T_map_body[i][:3, 3], atol=1e-4)


def test_bad_cloud_is_an_error_and_the_next_cloud_localises(live):
    tm, proc, probe = live
    bad_stamp, good_stamp = int(tm.stamps_ns[0]) + 11, int(tm.stamps_ns[0]) + 12
    nan_cloud = np.full((300, 3), np.nan, np.float32)
    probe.cloud_pub.publish(points_to_pointcloud2(nan_cloud, bad_stamp, 'base_link'))
    assert probe.wait_for(lambda: _status_for(probe, bad_stamp), TIMEOUT_S), proc.log_text()
    status = _status_for(probe, bad_stamp)[0]
    assert status.level == DiagnosticStatus.ERROR and 'InputError' in status.message
    probe.cloud_pub.publish(_cloud(tm, 0, good_stamp))
    assert probe.wait_for(lambda: _pose_for(probe, good_stamp), TIMEOUT_S), proc.log_text()
    assert proc.alive()


def test_reload_to_a_bad_path_keeps_the_old_map(live, tmp_path):
    tm, proc, probe = live
    marker = tmp_path / 'pwned'
    for bad in (f'$(touch {marker})', str(tmp_path / 'missing_map'), '~/map'):
        assert probe.set_parameter('map_path', bad).successful
        res = probe.trigger(probe.reload, timeout=TIMEOUT_S)
        assert not res.success and repr(bad) in res.message
        assert 'keeping the previous map' in res.message
    assert not marker.exists()  # parameters are paths, never shell text
    n = len(probe.statuses('node'))
    assert probe.wait_for(lambda: len(probe.statuses('node')) > n, 10)
    beat = probe.statuses('node')[-1]
    assert beat.level == DiagnosticStatus.WARN and 'keeping the previous map' in beat.message
    stamp = int(tm.stamps_ns[3]) + 21
    probe.cloud_pub.publish(_cloud(tm, 3, stamp))
    assert probe.wait_for(lambda: _pose_for(probe, stamp), TIMEOUT_S), proc.log_text()
    T = pose_to_matrix(_pose_for(probe, stamp)[0].pose.pose)
    assert _errors(T, tm.T_map_body[3])[0] < 2.0  # still the original map
    assert probe.set_parameter('map_path', str(tm.map_path)).successful


def test_reload_map_while_clouds_arrive(live, tmp_path):
    tm, proc, probe = live
    shifted = write_shifted_map(tm, tmp_path / 'map_b', (100.0, 0.0, 0.0))
    stop = threading.Event()
    published: list[int] = []

    def publish_loop():
        k = 0
        while not stop.is_set():
            stamp = int(tm.stamps_ns[-1]) + 1_000_000 * (k + 1)
            probe.cloud_pub.publish(_cloud(tm, 2, stamp))
            published.append(stamp)
            k += 1
            time.sleep(0.2)

    thread = threading.Thread(target=publish_loop, daemon=True)
    thread.start()
    try:
        time.sleep(1.0)
        assert probe.set_parameter('map_path', str(shifted)).successful
        res = probe.trigger(probe.reload, timeout=TIMEOUT_S)
        assert res.success, res.message
        reloaded_at = time.monotonic()

        def shifted_pose():
            with probe.lock:
                late = [m for t, m in probe.poses if t > reloaded_at]
            return [m for m in late if m.pose.pose.position.x > tm.T_map_body[2][0, 3] + 50]

        assert probe.wait_for(shifted_pose, TIMEOUT_S), proc.log_text()
    finally:
        stop.set()
        thread.join()
    T = pose_to_matrix(shifted_pose()[0].pose.pose)
    expected = tm.T_map_body[2].copy()
    expected[0, 3] += 100.0
    assert _errors(T, expected)[0] < 2.0
    assert proc.alive()
    values = status_values(probe.statuses()[-1])
    # Whether old submaps were dropped depends on machine speed (the latest-slot unit tests
    # check dropping); here the counters must account for every submap processed.
    received, processed = int(values['received']), int(values['processed'])
    assert processed > 0
    assert processed + int(values['dropped_stale']) <= received
