"""ROS message conversions, diagnostics and markers built from core results (no DDS)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from visualization_msgs.msg import Marker

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform, random_rotation
from hotfloc_core.types import Candidate, LocalisationResult, RegistrationResult
from hotfloc_ros import diagnostics as diag
from hotfloc_ros.conversions import (
    MIN_VARIANCE,
    candidates_to_pose_array,
    covariance_to_msg,
    matrix_to_pose,
    ns_to_stamp,
    pointcloud2_to_submap,
    points_to_pointcloud2,
    pose_to_matrix,
    result_to_pose_msg,
    stamp_to_ns,
)
from hotfloc_ros.markers import result_markers


def _result(accepted: bool, rng: np.random.Generator, k: int = 4) -> LocalisationResult:
    cands = [Candidate(i * 3, make_transform(random_rotation(rng), rng.normal(size=3) * 50),
                       1.0 - 0.1 * i, 0.9 - 0.2 * i, 1000 + i) for i in range(k)]
    reg = RegistrationResult(np.eye(4), 40, 0.4, 100, 0.4, np.diag([0.1, 0.2, 0.3, 1e-3, 2e-3, 0]))
    T = cands[0].T_map_cand if accepted else None
    return LocalisationResult(123_456_789_012, accepted, T, reg.covariance if accepted else None,
                              cands, reg, cands[0].index,
                              {'encode': 10.0, 'register': 5.5, 'total': 16.0},
                              '' if accepted else '#0 (map 0): inliers 4 < 12')


def test_stamp_round_trip_and_negative_rejected():
    for ns in (0, 1, 1_700_000_000_123_456_789):
        assert stamp_to_ns(ns_to_stamp(ns)) == ns
    with pytest.raises(InputError):
        ns_to_stamp(-1)


def test_pointcloud2_round_trip_keeps_points_stamp_and_frame():
    pts = np.random.default_rng(1).normal(size=(257, 3)).astype(np.float32)
    msg = points_to_pointcloud2(pts, 42_000_000_123, '/velodyne')
    sub = pointcloud2_to_submap(msg)
    np.testing.assert_array_equal(sub.points, pts)
    assert sub.stamp_ns == 42_000_000_123 and sub.frame_id == 'velodyne'
    assert sub.points.dtype == np.float32


def test_pose_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        T = make_transform(random_rotation(rng), rng.normal(size=3) * 100)
        np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(T)), T, atol=1e-9)
    with pytest.raises(InputError):
        matrix_to_pose(np.full((4, 4), np.nan))


def test_covariance_is_symmetric_positive_and_never_zero():
    c = np.asarray(covariance_to_msg(np.zeros((6, 6)))).reshape(6, 6)
    assert (np.diag(c) == MIN_VARIANCE).all()
    fallback = np.asarray(covariance_to_msg(None)).reshape(6, 6)
    assert (np.diag(fallback) >= 0.01).all()
    nan = np.full((6, 6), np.nan)
    np.testing.assert_array_equal(covariance_to_msg(nan), covariance_to_msg(None))
    a = np.arange(36.0).reshape(6, 6)
    out = np.asarray(covariance_to_msg(a)).reshape(6, 6)
    np.testing.assert_allclose(out, out.T)
    assert out[0, 1] == pytest.approx((a[0, 1] + a[1, 0]) / 2)  # row-major order kept


def test_result_to_pose_msg_frame_stamp_covariance():
    res = _result(True, np.random.default_rng(3))
    msg = result_to_pose_msg(res, '/map')
    assert msg.header.frame_id == 'map'
    assert stamp_to_ns(msg.header.stamp) == res.stamp_ns
    np.testing.assert_allclose(pose_to_matrix(msg.pose.pose), res.T_map_query, atol=1e-9)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert cov[1, 1] == pytest.approx(0.2) and cov[5, 5] == MIN_VARIANCE
    with pytest.raises(InputError):
        result_to_pose_msg(_result(False, np.random.default_rng(3)), 'map')


def test_candidates_keep_reranked_order():
    res = _result(True, np.random.default_rng(4))
    arr = candidates_to_pose_array(res.candidates, res.stamp_ns, 'map')
    assert len(arr.poses) == len(res.candidates)
    for pose, cand in zip(arr.poses, res.candidates):
        np.testing.assert_allclose(pose_to_matrix(pose), cand.T_map_cand, atol=1e-9)


def test_diagnostics_levels_and_values():
    counters = diag.NodeCounters(received=5, processed=3, dropped_stale=2)
    ok = diag.result_status(_result(True, np.random.default_rng(5)), counters, 'hw')
    assert ok.level == DiagnosticStatus.OK
    v = diag.status_values(ok)
    assert v['candidate_ids'] == '0,3,6,9'
    assert [float(x) for x in v['rerank_scores'].split(',')] == pytest.approx([0.9, 0.7, 0.5,
                                                                              0.3])
    assert v['inliers'] == '40' and v['register_ms'] == '5.50' and v['dropped'] == '2'
    assert v['refined'] == 'false' and v['odometry_confirmed'] == 'false'
    early = dataclasses.replace(_result(True, np.random.default_rng(5)), odometry_confirmed=True)
    assert diag.status_values(diag.result_status(early, counters, 'hw'))[
        'odometry_confirmed'] == 'true'
    warn = diag.result_status(_result(False, np.random.default_rng(5)), counters, 'hw')
    assert warn.level == DiagnosticStatus.WARN and 'inliers 4 < 12' in warn.message
    err = diag.error_status('InputError: no z field', 7, counters, 'hw')
    assert err.level == DiagnosticStatus.ERROR
    assert diag.status_values(err)['reason'] == 'InputError: no z field'
    # the listeners' reading of the same statuses (replay --via-ros, node benches)
    r_ok, r_err = diag.read_status(ok), diag.read_status(err)
    assert not r_ok.heartbeat and r_ok.stamp_ns == int(v['stamp_ns']) and r_ok.level == 0
    assert r_err.stamp_ns == 7 and r_err.level == 2 and r_err.error is None
    beat = diag.read_status(diag.heartbeat_status(DiagnosticStatus.ERROR, 'map corrupt',
                                                  counters, 'hw'))
    assert beat.heartbeat and not beat.ok and beat.error == 'map corrupt'
    assert beat.stamp_ns is None
    loading = diag.read_status(diag.heartbeat_status(DiagnosticStatus.ERROR, 'loading map',
                                                     counters, 'hw'))
    assert loading.error is None


def test_markers_colour_by_score_and_show_match():
    res = _result(True, np.random.default_rng(6))
    markers = result_markers(res, 'map').markers
    assert markers[0].action == Marker.DELETEALL
    spheres = [m for m in markers if m.ns == 'candidates']
    assert len(spheres) == len(res.candidates)
    assert spheres[0].color.g > spheres[-1].color.g  # best score greenest
    assert spheres[-1].color.r > spheres[0].color.r
    assert {m.ns for m in markers} == {'', 'candidates', 'candidate_labels', 'pose', 'match'}
    labels = [m for m in markers if m.ns == 'candidate_labels']
    assert labels[0].text == f'{res.candidates[0].index}: 0.900'
    rejected = result_markers(_result(False, np.random.default_rng(6)), 'map').markers
    assert {m.ns for m in rejected} == {'', 'candidates', 'candidate_labels'}
