"""LocaliserNode in the test process (real rclpy, no map): rate limit, relocalise, live params."""

from __future__ import annotations

import rclpy
from rclpy.parameter import Parameter
from ros_harness import unique_domain_id

from hotfloc_ros.localiser_node import LocaliserNode


def _node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=unique_domain_id())
    return ctx, LocaliserNode(context=ctx)


def _close(ctx, node):
    node.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def test_rate_limit_uses_submap_stamps_and_relocalise_overrides_it():
    ctx, node = _node()
    try:
        assert not node._rate_limited(0, 0.0)
        node._last_stamp_ns = 1_000_000_000
        assert node._rate_limited(1_400_000_000, 2.0)  # 0.4 s later, limit 2 Hz
        assert not node._rate_limited(1_500_000_000, 2.0)  # 0.5 s later: allowed
        assert not node._rate_limited(900_000_000, 2.0)  # stamps went back (bag loop)
        node._on_relocalise(None, type('R', (), {})())
        assert not node._rate_limited(1_100_000_000, 2.0)  # forced once
        assert node._rate_limited(1_100_000_000, 2.0)
    finally:
        _close(ctx, node)


def test_parameter_changes_are_validated_and_queued_for_the_localiser():
    ctx, node = _node()
    try:
        res = node.set_parameters([Parameter('accept.min_inliers', value=25),
                                   Parameter('map_frame', value='world')])
        assert all(r.successful for r in res)
        assert node.cfg.accept.min_inliers == 25 and node.cfg.node.map_frame == 'world'
        assert node._pending == {'accept.min_inliers'}
        res = node.set_parameters([Parameter('preprocess.voxel_size_m', value=-1.0)])
        assert not res[0].successful and 'minimum' in res[0].reason
        assert node.cfg.preprocess.voxel_size_m == 0.4
        res = node.set_parameters([Parameter('input_mode', value='scans')])
        assert not res[0].successful  # read-only descriptor
        assert node.get_parameter('input_mode').value == 'submap'
    finally:
        _close(ctx, node)


def test_heartbeat_reports_missing_map_and_a_stuck_worker():
    import time
    from types import SimpleNamespace

    import numpy as np
    from diagnostic_msgs.msg import DiagnosticStatus

    from hotfloc_ros.diagnostics import status_values

    ctx, node = _node()
    try:
        end = time.monotonic() + 10.0  # the worker thread decides 'loading' -> 'not set'
        while 'loading' in node.heartbeat_status().message and time.monotonic() < end:
            time.sleep(0.01)
        beat = node.heartbeat_status()
        assert beat.level == DiagnosticStatus.ERROR and 'map_path is not set' in beat.message
        with node._lock:
            node._localiser, node._map_error = SimpleNamespace(database=[0, 1, 2]), ''
        assert node.heartbeat_status().level == DiagnosticStatus.OK
        assert status_values(node.heartbeat_status())['map_entries'] == '3'
        assert status_values(node.heartbeat_status())['reranker'] == node.cfg.reranker

        class Tiles(list):          # two entries axis-aligned with the map: aerial tiles
            poses = np.stack([np.eye(4), np.eye(4)])

        with node._lock:
            node._localiser = SimpleNamespace(database=Tiles([0, 1]), aerial_reranker='terrain')
        assert status_values(node.heartbeat_status())['reranker'] == \
            'terrain (map of aerial tiles)'
        node._busy_since = time.monotonic() - 45.0
        beat = node.heartbeat_status()
        assert beat.level == DiagnosticStatus.WARN and 'pipeline for 45 s' in beat.message
        assert float(status_values(beat)['worker_busy_s']) >= 45.0
    finally:
        node._busy_since = None
        node._localiser = None
        _close(ctx, node)


def test_pipelined_and_single_worker_publish_the_same_poses(tmp_path):
    """node.pipelined hands ranked submaps to a registering worker; every submap put while the
    workers are free is published, with the same pose as the one-worker node and the core."""
    import time

    import numpy as np
    from node_fixtures import make_test_map

    from hotfloc_core.localiser import Localiser
    from hotfloc_core.types import Submap

    tm = make_test_map(tmp_path, num_submaps=3)
    overrides = [Parameter('map_path', value=str(tm.map_path)),
                 Parameter('weights', value=str(tm.weights)),
                 Parameter('reranker', value='none'),
                 Parameter('accept.max_registrations', value=1),
                 Parameter('preprocess.max_points', value=1500)]
    poses = {}
    for pipelined in (True, False):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=unique_domain_id())
        node = LocaliserNode(context=ctx, parameter_overrides=overrides + [
            Parameter('pipelined', value=pipelined)])
        published = []
        node._publish = lambda result, frame, out=published: out.append(result)
        try:
            assert (node._back is not None) == pipelined
            end = time.monotonic() + 60.0
            while node._localiser is None and time.monotonic() < end:
                time.sleep(0.05)
            for i, pts in enumerate(tm.submaps):   # one at a time: nothing is dropped
                node._slot.put(Submap(pts, int(tm.stamps_ns[i])))
                while len(published) <= i and time.monotonic() < end:
                    time.sleep(0.02)
            assert [r.stamp_ns for r in published] == [int(s) for s in tm.stamps_ns]
            assert node.counters.errors == 0
            poses[pipelined] = [r.T_map_query for r in published]
            loc = node._localiser
        finally:
            _close(ctx, node)
    assert all(p is not None for p in poses[True])
    for a, b in zip(poses[True], poses[False]):
        np.testing.assert_allclose(a, b, atol=1e-9)
    # the node's rank + verify is the core's localise_encoded
    assert isinstance(loc, Localiser)
    query = loc.encode(Submap(tm.submaps[0], int(tm.stamps_ns[0])))
    whole = loc.localise_encoded(query)
    np.testing.assert_allclose(whole.T_map_query, poses[True][0], atol=1e-9)
