"""Issue 11 through the live node: malformed PointCloud2 messages over DDS.

Every case gives a diagnostic for its stamp (ERROR with an InputError reason when unusable,
never a crash or a hang), and afterwards a valid big-endian float64 cloud still localises.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import installed_env
from diagnostic_msgs.msg import DiagnosticStatus
from node_fixtures import NODE_OVERRIDES, make_test_map
from ros_harness import NodeProcess, Probe, ros_env, unique_domain_id
from sensor_msgs.msg import PointCloud2, PointField

from hotfloc_core.geometry import invert
from hotfloc_ros.conversions import ns_to_stamp, pose_to_matrix
from hotfloc_ros.diagnostics import status_values

pytestmark = pytest.mark.ros
TIMEOUT_S = 180
F32, F64 = PointField.FLOAT32, PointField.FLOAT64


def raw_cloud(stamp_ns: int, fields: list[tuple[str, int, int]], point_step: int, data: bytes,
              width: int, height: int = 1, row_step: int | None = None,
              big_endian: bool = False) -> PointCloud2:
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = 'base_link'
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    msg.is_bigendian = big_endian
    msg.point_step = point_step
    msg.row_step = point_step * width if row_step is None else row_step
    msg.data = data
    return msg


def xyz32(stamp: int, pts: np.ndarray, **kw) -> PointCloud2:
    pts = np.ascontiguousarray(pts, '<f4').reshape(-1, 3)
    return raw_cloud(stamp, [('x', 0, F32), ('y', 4, F32), ('z', 8, F32)], 12, pts.tobytes(),
                     len(pts), **kw)


def bad_cases(rng: np.random.Generator) -> dict[str, callable]:
    pts = rng.uniform(-20, 20, size=(500, 3)).astype(np.float32)
    return {
        'no xyz fields': lambda s: raw_cloud(s, [('intensity', 0, F32)], 4, bytes(400), 100),
        'zero points': lambda s: xyz32(s, np.zeros((0, 3))),
        'one point': lambda s: xyz32(s, pts[:1]),
        'all NaN': lambda s: xyz32(s, np.full((500, 3), np.nan)),
        'infinities': lambda s: xyz32(s, np.where(rng.random((500, 3)) < 0.5, np.inf, -np.inf)),
        '10 km away': lambda s: xyz32(s, pts + 10_000.0),
        'row_step / data mismatch': lambda s: raw_cloud(
            s, [('x', 0, F32), ('y', 4, F32), ('z', 8, F32)], 12, pts.tobytes()[:-100], 500),
        'duplicate fields': lambda s: raw_cloud(
            s, [('x', 0, F32), ('x', 4, F32), ('z', 8, F32)], 12, pts.tobytes(), 500),
        'point_step smaller than fields': lambda s: raw_cloud(
            s, [('x', 0, F32), ('y', 4, F32), ('z', 8, F32)], 8, pts.tobytes(), 500),
    }


@pytest.fixture(scope='module')
def live(colcon_install, tmp_path_factory):
    out = tmp_path_factory.mktemp('node_faults')
    tm = make_test_map(out, num_submaps=3, seed=5)
    # Reliable cloud QoS here: a 24 MB best-effort sample is lost as soon as one of its UDP
    # fragments is (docs/reliability.md); the default best-effort path is test_node.py's.
    params = {'/**': {'ros__parameters': {**NODE_OVERRIDES, 'map_path': str(tm.map_path),
                                          'weights': str(tm.weights),
                                          'reliability': 'reliable'}}}
    (out / 'params.yaml').write_text(yaml.safe_dump(params))
    domain = unique_domain_id()
    exe = colcon_install / 'hotfloc_ros' / 'lib' / 'hotfloc_ros' / 'localiser'
    proc = NodeProcess([str(exe), '--ros-args', '--params-file', str(out / 'params.yaml')],
                       ros_env(domain, installed_env(colcon_install)), out / 'localiser.log')
    probe = Probe(domain)
    try:
        assert probe.wait_for(lambda: any(s.level == DiagnosticStatus.OK
                                          for s in probe.statuses('node')), TIMEOUT_S), \
            proc.log_text()
        yield tm, proc, probe
    finally:
        probe.close()
        proc.stop()


def _report(probe: Probe, stamp: int):
    found = [s for s in probe.statuses() if status_values(s).get('stamp_ns') == str(stamp)]
    return found[0] if found else None


def test_malformed_clouds_give_error_diagnostics_and_node_continues(live):
    tm, proc, probe = live
    stamp = 5_000_000_000
    for name, make in bad_cases(np.random.default_rng(0)).items():
        stamp += 1
        probe.cloud_pub.publish(make(stamp))
        assert probe.wait_for(lambda s=stamp: _report(probe, s), 60), \
            f'{name}: no diagnostic\n{proc.log_text()}'
        status = _report(probe, stamp)
        assert status.level == DiagnosticStatus.ERROR, (name, status.message)
        assert 'InputError' in status_values(status)['reason'], (name, status.message)
        assert proc.alive(), name
    # A valid cloud in an unusual layout (big-endian float64, padded) is still localised.
    i = 1
    pts = tm.submaps[i].astype('>f8')
    data = np.zeros((len(pts), 4), '>f8')
    data[:, :3] = pts
    stamp += 1
    msg = raw_cloud(stamp, [('x', 0, F64), ('y', 8, F64), ('z', 16, F64)], 32, data.tobytes(),
                    len(pts), big_endian=True)
    probe.cloud_pub.publish(msg)
    assert probe.wait_for(lambda: _report(probe, stamp), TIMEOUT_S), proc.log_text()

    def poses_for(s):
        with probe.lock:
            return [m for _, m in probe.poses if m.header.stamp == ns_to_stamp(s)]

    assert probe.wait_for(lambda: poses_for(stamp), 10), status_values(_report(probe, stamp))
    poses = poses_for(stamp)
    d = invert(tm.T_map_body[i]) @ pose_to_matrix(poses[0].pose.pose)
    assert np.linalg.norm(d[:3, 3]) < 2.0
    values = status_values(_report(probe, stamp))
    assert int(values['errors']) >= len(bad_cases(np.random.default_rng(0)))


def test_two_million_points_are_handled(live):
    """24 MB message: decoded, capped by the preprocessor, answered; the node stays up."""
    tm, proc, probe = live
    stamp = 6_000_000_001
    pts = np.random.default_rng(1).uniform(-25, 25, size=(2_000_000, 3)).astype(np.float32)
    pts[:, 2] *= 0.2
    probe.cloud_pub.publish(xyz32(stamp, pts))
    assert probe.wait_for(lambda: _report(probe, stamp), TIMEOUT_S), proc.log_text()
    status = _report(probe, stamp)
    assert status.level in (DiagnosticStatus.OK, DiagnosticStatus.WARN), status.message
    assert float(status_values(status)['decode_ms']) >= 0.0
    assert proc.alive()


def test_corrupt_map_on_reload_is_refused_and_the_old_map_kept(live):
    """One flipped byte in the middle of an array of the new map: reload_map names the file
    and keeps serving the previous map (verify_map is on by default)."""
    import shutil

    from hotfloc_core.database_format import NPY_HEADER_BYTES

    tm, proc, probe = live
    bad = tm.map_path.parent / 'corrupt_map'
    shutil.copytree(tm.map_path, bad)
    f = bad / 'level1_feats.npy'
    raw = bytearray(f.read_bytes())
    raw[NPY_HEADER_BYTES + (len(raw) - NPY_HEADER_BYTES) // 2] ^= 0x40
    f.write_bytes(bytes(raw))
    assert probe.set_parameter('map_path', str(bad)).successful
    try:
        res = probe.trigger(probe.reload, timeout=TIMEOUT_S)
        assert not res.success
        assert 'checksum mismatch in level1_feats.npy' in res.message
        assert 'keeping the previous map' in res.message
    finally:
        assert probe.set_parameter('map_path', str(tm.map_path)).successful
    assert proc.alive()


def test_map_deleted_while_open_keeps_serving_and_reload_reports(live):
    """rm -r of the open map: the node keeps localising from its mmaps; reload says why not."""
    import shutil

    tm, proc, probe = live
    shutil.rmtree(tm.map_path)
    res = probe.trigger(probe.reload, timeout=TIMEOUT_S)
    assert not res.success and 'keeping the previous map' in res.message
    stamp = 8_000_000_001
    probe.cloud_pub.publish(xyz32(stamp, tm.submaps[0]))

    def poses_for(s):
        with probe.lock:
            return [m for _, m in probe.poses if m.header.stamp == ns_to_stamp(s)]

    assert probe.wait_for(lambda: poses_for(stamp), TIMEOUT_S), proc.log_text()
    d = invert(tm.T_map_body[0]) @ pose_to_matrix(poses_for(stamp)[0].pose.pose)
    assert np.linalg.norm(d[:3, 3]) < 2.0
    assert proc.alive()
