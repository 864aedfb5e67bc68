"""Offline `hotfloc evaluate` and `--via-ros` agree on what the node publishes: the same small
simulated session gives the same localised / wrong / silent counts (issue: report first what the
robot gets). The live test starts a real localiser node (rclpy, private ROS domain)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from node_fixtures import NODE_OVERRIDES, make_test_map

from hotfloc_core.config import HotflocConfig
from hotfloc_core.eval.metrics import QueryRecord, compute_metrics
from hotfloc_core.eval.runner import run_from_poses
from hotfloc_core.geometry import make_transform
from hotfloc_core.io.folders import write_folder_dataset
from hotfloc_core.types import Submap
from hotfloc_ros.cli import main


def _session(tmp_path):
    """Map of 4 simulated submaps; 5 queries built so that the node publishes 2 right poses,
    1 wrong one (a map submap whose ground truth is moved 2.5 m sideways) and stays silent on
    2 (a noise cloud, a thinned and jittered submap: a few inliers against the 70 gate)."""
    tm = make_test_map(tmp_path, num_submaps=4, seed=4)
    rng = np.random.default_rng(0)
    off = make_transform(np.eye(3), [0.0, 2.5, 0.0])
    noise = (rng.uniform(-20, 20, (3000, 3)) * [1, 1, 0.2]).astype(np.float32)
    thin = tm.submaps[3][::3]
    thin = (thin + rng.normal(0, 0.3, thin.shape)).astype(np.float32)
    clouds = [tm.submaps[0], tm.submaps[1], tm.submaps[2], noise, thin]
    gt = [tm.T_map_body[0], tm.T_map_body[1], tm.T_map_body[2] @ off, tm.T_map_body[3],
          tm.T_map_body[3]]
    queries = write_folder_dataset(tmp_path / 'queries', clouds, gt,
                                   [10**9 * (i + 1) for i in range(5)])
    cfg = tmp_path / 'cfg.yaml'
    cfg.write_text(yaml.safe_dump(NODE_OVERRIDES))
    return tm, queries, cfg


def _counts(m: dict) -> dict[str, int]:
    return {k: round(v * m['num_queries']) for k, v in m['published'].items()}


@pytest.mark.ros
def test_offline_and_via_ros_publish_the_same(tmp_path, capsys):
    tm, queries, cfg = _session(tmp_path)
    common = [str(queries), '--map', str(tm.map_path), '--weights', str(tm.weights),
              '--config', str(cfg), '--reranker', 'none', '--radii', '10', '--no-progress']
    assert main(['evaluate', *common, '--json', str(tmp_path / 'offline.json')]) == 0
    assert main(['evaluate', *common, '--via-ros', '--json', str(tmp_path / 'ros.json')]) == 0
    off = json.loads((tmp_path / 'offline.json').read_text())
    ros = json.loads((tmp_path / 'ros.json').read_text())
    assert ros['via_ros'] is True and off['via_ros'] is False
    a, b = _counts(off['results']['none']), _counts(ros['results']['none'])
    assert a == {'localised': 2, 'wrong': 1, 'silent': 2}     # the session is built for this
    # the offline curve re-gates the real registrations: at the shipped threshold it is the
    # localiser's decision, at the lowest recorded inlier count it publishes more
    curve = off['results']['none']['pr_curve']
    op = curve['operating_point']
    assert op['threshold'] == NODE_OVERRIDES.get('accept', {}).get(
        'min_inliers', HotflocConfig().accept.min_inliers)
    assert (op['recall'], op['wrong']) == (pytest.approx(0.4), pytest.approx(0.2))
    assert curve['threshold'][0] < op['threshold'] < curve['threshold'][-1]
    assert 'pr_curve' not in ros['results']['none']       # no rejected poses over DDS
    for k in a:
        assert abs(a[k] - b[k]) <= 1, (k, a, b)
    # query by query: the same accept decision, and the same pose where published
    for p, q in zip(off['per_query']['none'], ros['per_query']['none']):
        assert p['stamp_ns'] == q['stamp_ns'] and p['accepted'] == q['accepted']
        if p['accepted']:
            np.testing.assert_allclose(p['T_map_est'], q['T_map_est'], atol=1e-4)
    assert 'What the node publishes' in capsys.readouterr().out


def test_via_ros_scoring_of_the_published_poses_matches_offline():
    """Fast form (no node): the poses a node would publish for offline records (accepted ->
    pose, else none) score to the same published counts through the --via-ros scoring path."""
    rng = np.random.default_rng(3)
    db_xy = np.c_[np.arange(0.0, 100.0, 5.0), np.zeros(20)]

    class DB:
        def __len__(self):
            return len(db_xy)

        def pose(self, i):
            return make_transform(np.eye(3), [db_xy[i, 0], 0.0, 0.0])

    records, queries, poses = [], [], []
    for q in range(40):
        T_gt = make_transform(np.eye(3), [5.0 * (q % 20), 0.0, 0.0])
        est = T_gt if rng.random() < 0.6 else T_gt @ make_transform(np.eye(3), [6.0, 0, 0])
        accepted = bool(rng.random() < 0.7)
        records.append(QueryRecord(q, T_gt, np.array([q % 20]), est, accepted))
        queries.append((Submap(np.zeros((1, 3), np.float32), q), T_gt))
        poses.append((q, est if accepted else None, [q % 20]))
    offline = compute_metrics(records, db_xy, [3.0])
    run = run_from_poses(DB(), queries, poses[::-1], 'none')   # any order: matched by stamp
    via_ros = compute_metrics(run.records['none'], run.db_xy, [3.0])
    assert offline['published'] == via_ros['published']
    assert all(v > 0.1 for v in offline['published'].values())   # all three kinds present
