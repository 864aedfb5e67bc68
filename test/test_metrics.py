"""Paper-protocol metrics on hand-made cases with known recalls and errors."""

from __future__ import annotations

import numpy as np
import pytest

from hotfloc_core.errors import InputError
from hotfloc_core.eval.metrics import (
    QueryRecord,
    compute_metrics,
    radius_key,
    recall_curve,
    runtime_summary,
)
from hotfloc_core.geometry import axis_angle_to_matrix, make_transform

# Map: 5 entries on the x axis, 10 m apart.
DB_XY = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [40.0, 0.0]])


def pose(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    return make_transform(axis_angle_to_matrix([0, 0, np.radians(yaw_deg)]), [x, y, 0.0])


def rec(x, ranked, est=None, accepted=False, **timings):
    return QueryRecord(0, pose(x), np.array(ranked), est, accepted, dict(timings))


def test_radius_keys_are_shortest_form():
    assert [radius_key(r) for r in (3, 10.0, 2.5, 30)] == ['3', '10', '2.5', '30']


def test_recall_and_success_known_values():
    records = [
        # top-1 correct (0 m), pose exact -> success, accepted
        rec(0.5, [0, 1, 2, 3, 4], pose(0.5), True),
        # top-1 wrong (20 m away), correct at rank 4; pose off by 3 m -> fail
        rec(10.0, [3, 4, 0, 1, 2], pose(13.0), False),
        # top-1 at 8 m (within 10 m, not 3 m), 2 m hit at rank 2; pose rotated 10 deg -> fail
        rec(28.0, [2, 3, 0, 4, 1], pose(28.0, yaw_deg=10.0), True),
        # top-1 correct, no estimate at all
        rec(40.0, [4, 3, 2, 1, 0], None, False),
    ]
    m = compute_metrics(records, DB_XY, [3.0, 10.0], pr_success_radius_m=3.0)
    assert m['num_queries'] == 4 and m['num_skipped'] == 0
    assert m['recall_at_1'] == {'3': 0.5, '10': 0.75}
    assert m['recall_at_5'] == {'3': 1.0, '10': 1.0}
    # PR successes within 3 m: queries 0 and 3; only query 0 registered -> 1/2
    assert m['success_rate_succ'] == pytest.approx(0.5)
    assert m['success_rate_all'] == pytest.approx(0.25)
    # RTE over the 3 estimates: 0, 3, 0 ; RRE: 0, 0, 10
    assert m['rte_m'] == pytest.approx(1.0)
    assert m['rre_deg'] == pytest.approx(10.0 / 3, rel=1e-6)
    assert m['num_estimates'] == 3
    assert m['accepted_rate'] == pytest.approx(0.5)
    assert m['accepted_precision'] == pytest.approx(0.5)   # accepted: q0 ok, q2 rotated
    assert m['recall_curve']['3'] == [0.5, 0.75, 0.75, 1.0, 1.0]
    assert m['recall_at_1_selected'] == {'3': None, '10': None}   # no matched indices


def test_recall_of_the_selected_entry_follows_matched_index():
    records = [rec(0.5, [3, 0], pose(0.5), True), rec(10.0, [1, 2], None, False),
               rec(28.0, [4, 3], pose(28.0), True), rec(40.0, [4, 3], None, False)]
    for r, matched in zip(records, [0, 2, 2, None]):   # 0.5 m, 10 m, 8 m, none
        r.matched_index = matched
    m = compute_metrics(records, DB_XY, [3.0, 10.0])
    assert m['recall_at_1_selected'] == {'3': 0.25, '10': 0.75}
    assert m['recall_at_1'] == {'3': 0.5, '10': 0.5}   # the ranking's own top-1


def test_recall_after_registration_takes_the_candidate_nearest_the_published_pose():
    records = [
        # ranked top-1 8 m off; the accepted pose (1 m off the truth) is nearest entry 1 -> hit
        rec(11.0, [2, 1, 0], pose(12.0), True),
        # the same, but not accepted: the ranked top-1 stands -> miss
        rec(11.0, [2, 1, 0], pose(12.0), False),
        # accepted but wrong (at 29 m): its nearest candidate, entry 3, is a miss
        rec(11.0, [1, 3], pose(29.0), True),
        # the right entry is not in the list: nearest of the candidates (entry 2) -> miss
        rec(0.0, [2, 3], pose(0.0), True),
    ]
    m = compute_metrics(records, DB_XY, [3.0, 10.0])
    assert m['recall_at_1_registered'] == {'3': 0.25, '10': 0.5}
    assert m['recall_at_1'] == {'3': 0.25, '10': 0.75}   # the ranked top-1s: 9, 9, 1, 20 m


def test_success_thresholds_are_strict_and_configurable():
    near = [rec(0.0, [0], pose(1.9, yaw_deg=4.9)), rec(0.0, [0], pose(2.1))]
    m = compute_metrics(near, DB_XY, [3.0])
    assert m['success_rate_all'] == pytest.approx(0.5)
    m = compute_metrics(near, DB_XY, [3.0], success_rte_m=2.5)
    assert m['success_rate_all'] == pytest.approx(1.0)
    m = compute_metrics(near, DB_XY, [3.0], success_rre_deg=4.0)
    assert m['success_rate_all'] == 0.0  # rotation fails the first, translation the second


def test_queries_far_from_map_are_skipped_and_distance_is_planar():
    records = [rec(0.0, [0], pose(0.0)), rec(100.0, [4], pose(100.0))]
    # a query 50 m above entry 0 is still at 0 m planar distance
    high = QueryRecord(0, make_transform(np.eye(3), [0.0, 0.0, 50.0]), np.array([0]), None)
    m = compute_metrics(records + [high], DB_XY, [3.0])
    assert m['num_queries'] == 2 and m['num_skipped'] == 1
    assert m['recall_at_1'] == {'3': 1.0}


def test_recall_curve_is_monotone():
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 20, size=(50, 20))
    c = recall_curve(d, 5.0)
    assert c.shape == (20,) and np.all(np.diff(c) >= 0)
    assert c[0] == pytest.approx((d[:, 0] <= 5).mean())


def test_runtime_summary_mean_std():
    records = [rec(0, [0], total=10.0, encode=4.0), rec(0, [0], total=20.0, encode=6.0)]
    s = runtime_summary(records)
    assert s['total'] == {'mean': 15.0, 'std': 5.0}
    assert s['encode']['mean'] == 5.0 and 'register' not in s


def test_empty_inputs_raise():
    with pytest.raises(InputError):
        compute_metrics([], DB_XY, [3.0])
    with pytest.raises(InputError):
        compute_metrics([rec(0, [0])], np.zeros((0, 2)), [3.0])


def test_rates_are_none_without_denominator_and_runtime_counts_every_query():
    far = [rec(100.0, [4], pose(100.0), total=5.0)]   # no map entry within 3 m: skipped
    m = compute_metrics(far, DB_XY, [3.0])
    assert m['num_queries'] == 0 and m['recall_at_1'] == {'3': None}
    assert m['success_rate_all'] is None and m['accepted_precision'] is None
    assert m['runtime_ms']['total']['mean'] == 5.0


def test_wrong_poses_table_lists_only_accepted_misses_of_ours():
    from hotfloc_core.eval.report import wrong_poses_table

    def row(accepted, success, settled):
        return {'stamp_ns': 7, 'top5': [1], 'T_map_est': None, 'accepted': accepted,
                'rte_m': 3.25, 'rre_deg': 9.4, 'success': success, **settled}

    reg = {'settled': {'matched_index': 4, 'reason': '', 'inliers': 132,
                       'correspondences': 1473, 'inlier_ratio': 0.09, 'fitness': 0.903,
                       'yaw_flatness': None, 'guided': False, 'refined': True}}
    payload = {'per_query': {
        'msgv': [row(True, True, reg), row(True, False, reg), row(False, False, reg)],
        'scan_context': [row(True, False, {})]}}     # peers carry no settled registration
    table = wrong_poses_table(payload)
    body = table.splitlines()[2:]
    assert len(body) == 1 and body[0].startswith('| msgv | 1 | 7 | 3.25 | 9.4 | 4 | 132 | 1473 ')
    assert '| - | no |' in body[0]                   # flatness not computed, not guided
    payload['per_query']['msgv'][1]['success'] = True
    assert wrong_poses_table(payload) is None
