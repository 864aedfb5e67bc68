"""`hotfloc evaluate --via-ros` path: replay a folder dataset into a live node over DDS."""

from __future__ import annotations

import numpy as np
import pytest
from node_fixtures import make_test_map, node_config

from hotfloc_core.eval.runner import run_from_poses
from hotfloc_core.geometry import invert
from hotfloc_core.io import open_source
from hotfloc_core.io.folders import write_folder_dataset
from hotfloc_ros.replay_ros import replay_via_ros

pytestmark = pytest.mark.ros


def test_replay_via_ros_scores_every_query(tmp_path):
    tm = make_test_map(tmp_path, num_submaps=3, seed=4)
    queries = write_folder_dataset(tmp_path / 'queries', tm.submaps, list(tm.T_map_body),
                                   [int(s) for s in tm.stamps_ns])
    out = replay_via_ros(queries, tm.map_path, tm.weights, node_config(), timeout_s=180.0,
                         progress=False)
    assert [s for s, _, _ in out] == [int(s) for s in tm.stamps_ns]
    for i, ((_, T, ranked), T_gt) in enumerate(zip(out, tm.T_map_body)):
        assert T is not None, f'query {i} not localised'
        d = invert(T_gt) @ T
        assert np.linalg.norm(d[:3, 3]) < 2.0
        assert ranked[0] == i and sorted(ranked) == list(range(len(out)))
    from hotfloc_core.database import MapDatabase

    run = run_from_poses(MapDatabase.open(tm.map_path), open_source(queries), out, 'none')
    assert len(run.records['none']) == len(out)
    assert all(r.T_map_est is not None for r in run.records['none'])
