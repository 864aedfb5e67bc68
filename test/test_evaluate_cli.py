"""CLI edges of evaluate/demo/bench and the --via-ros scoring path (no network needed)."""

from __future__ import annotations

import numpy as np
import pytest

from hotfloc_core.errors import InputError
from hotfloc_core.eval.metrics import compute_metrics
from hotfloc_core.eval.runner import run_from_poses
from hotfloc_core.geometry import make_transform
from hotfloc_core.types import Submap
from hotfloc_ros.cli import main
from hotfloc_ros.commands.evaluate import manifest_sources, parse_peers, parse_radii


class TinyDB:
    def __init__(self):
        self.T = [make_transform(np.eye(3), [10.0 * i, 0, 0]) for i in range(3)]

    def __len__(self):
        return 3

    def pose(self, i):
        return self.T[i]


def test_demo_without_weights_fails_clearly(tmp_path, capsys):
    rc = main(['demo', '--out', str(tmp_path / 'd'), '--weights', str(tmp_path / 'none.st')])
    assert rc == 1
    err = capsys.readouterr().err
    assert 'no trained weights' in err and 'untrained' in err
    assert not (tmp_path / 'd' / 'sim').exists()   # failed before simulating anything


def test_bench_unknown_name_lists_available(capsys):
    assert main(['bench', 'no_such_bench']) == 1
    err = capsys.readouterr().err
    assert 'available:' in err and 'pipeline' in err


def test_parse_options():
    assert parse_radii('3, 10,2.5', [1.0]) == [3.0, 10.0, 2.5]
    assert parse_radii(None, [3, 10]) == [3.0, 10.0]
    for bad in ('3,x', '0', '-1'):
        with pytest.raises(InputError):
            parse_radii(bad, [1.0])
    assert parse_peers('all') == ['scan_context', 'fpfh_ransac', 'kiss_matcher']
    assert parse_peers('kiss_matcher') == ['kiss_matcher'] and parse_peers(None) == []
    with pytest.raises(InputError):
        parse_peers('ransac')

    class M:
        manifest = {'source': ['/a', '/b']}
    assert manifest_sources(M()) == ['/a', '/b'] and manifest_sources(object()) == []


def test_via_ros_poses_are_scored_by_stamp():
    db = TinyDB()
    gt = [make_transform(np.eye(3), [x, 0, 0]) for x in (0.0, 10.5, 20.0)]
    queries = [(Submap(np.zeros((1, 3), np.float32), 100 + i), T) for i, T in enumerate(gt)]
    poses = [(102, make_transform(np.eye(3), [26.0, 0, 0]), [2, 1]),   # out of order, 6 m off
             (100, gt[0], [0, 1]), (101, None, [1])]
    run = run_from_poses(db, queries, poses, 'msgv')
    m = compute_metrics(run.records['msgv'], run.db_xy, [3.0])
    assert m['num_queries'] == 3
    assert m['recall_at_1'] == {'3': 1.0}
    assert m['success_rate_all'] == pytest.approx(1 / 3)
    assert m['rte_m'] == pytest.approx(3.0)         # (0 + 6) / 2 estimates
    assert m['accepted_rate'] == pytest.approx(2 / 3)


def test_map_clouds_match_by_stamp_and_pose(tmp_path):
    from hotfloc_core.eval.ground_truth import load_map_clouds
    from hotfloc_core.io.folders import write_folder_dataset

    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(50, 3)).astype(np.float32) + i for i in range(3)]
    poses = [make_transform(np.eye(3), [10.0 * i, 0, 0]) for i in (2, 0, 1)]
    write_folder_dataset(tmp_path / 'src', clouds, poses, [7, 7, 7])   # one shared stamp

    class DB(TinyDB):
        def stamp(self, i):
            return 7

    got = load_map_clouds(tmp_path / 'src', DB(), lambda p: p)
    assert sorted(got) == [0, 1, 2]
    for entry, src in ((2, 0), (0, 1), (1, 2)):   # entry i sits at x = 10 i
        np.testing.assert_array_equal(got[entry], clouds[src])
    with pytest.raises(InputError):
        class Other(DB):
            def stamp(self, i):
                return 8
        load_map_clouds(tmp_path / 'src', Other(), lambda p: p)


@pytest.mark.slow
def test_demo_runs_end_to_end_on_a_tiny_world(tmp_path, capsys):
    """`hotfloc demo` with a seeded random network (the shipped weights may not exist)."""
    import json

    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import HOTFLoc, save_network

    torch.manual_seed(0)
    weights = tmp_path / 'random.safetensors'
    save_network(HOTFLoc.from_config(HotflocConfig().model).eval(), weights)
    out = tmp_path / 'demo'
    assert main(['demo', '--out', str(out), '--preset', 'tiny', '--submaps', '6', '--weights',
                 str(weights), '--reranker', 'msgv']) == 0
    assert '| msgv |' in capsys.readouterr().out
    data = json.loads((out / 'metrics.json').read_text())
    assert data['results']['msgv']['num_queries'] > 0
    assert (out / 'report' / 'report.md').exists() and (out / 'map' / 'manifest.json').exists()
