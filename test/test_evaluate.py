"""`hotfloc evaluate` end to end with a seeded random network on a tiny hand-made forest.

Checks the JSON contract (DESIGN.md section 3), the report files, and that a query gives the same
ranking and pose through evaluate as through the Localiser API.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from net_maps import write_net_map

from hotfloc_core.geometry import apply, invert, make_transform, rotation_z
from hotfloc_core.io import open_source
from hotfloc_core.io.folders import write_folder_dataset
from hotfloc_core.localiser import Localiser, estimate_pose
from hotfloc_ros.cli import main

METRIC_KEYS = {'recall_at_1', 'recall_at_5', 'success_rate_succ', 'success_rate_all', 'rte_m',
               'rre_deg', 'runtime_ms', 'num_queries'}
TOP_KEYS = {'map', 'queries', 'weights', 'config', 'hotfloc_version', 'results'}


def forest(rng: np.random.Generator, n_trees: int = 60, half: float = 45.0) -> np.ndarray:
    g = rng.uniform(-half, half, size=(6000, 2))
    ground = np.c_[g, 0.3 * np.sin(g[:, 0] / 5) + 0.02 * rng.normal(size=len(g))]
    trunks = []
    for _ in range(n_trees):
        c = rng.uniform(-half, half, 2)
        r, h = rng.uniform(0.2, 0.8), rng.uniform(4, 15)
        a, z = rng.uniform(0, 2 * np.pi, 120), rng.uniform(0, h, 120)
        trunks.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), z])
    return np.vstack([ground, *trunks])


def view(world: np.ndarray, T_map_body: np.ndarray, radius: float = 20.0) -> np.ndarray:
    body = apply(invert(T_map_body), world)
    return body[np.linalg.norm(body[:, :2], axis=1) < radius].astype(np.float32)


@pytest.fixture(scope='module')
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp('eval')
    rng = np.random.default_rng(0)
    world = forest(rng)
    map_poses = [make_transform(rotation_z(0.3 * i), [-20.0 + 10.0 * i, 0.0, 0.0])
                 for i in range(5)]
    query_poses = [T @ make_transform(rotation_z(0.5), [1.0, -1.0, 0.0])
                   for T in map_poses[1:4]]
    write_folder_dataset(root / 'map_src', [view(world, T) for T in map_poses], map_poses,
                         [1000 + i for i in range(5)])
    write_folder_dataset(root / 'queries', [view(world, T) for T in query_poses], query_poses,
                         [5000 + i for i in range(3)])
    cfg, cfg_path, weights = write_net_map(
        root, [(s.points, T, s.stamp_ns) for s, T in open_source(root / 'map_src')], 600,
        str(root / 'map_src'))
    return root, cfg, cfg_path, weights


def test_evaluate_all_json_contract_report_and_api_parity(setup, capsys):
    root, cfg, cfg_path, weights = setup
    out = root / 'metrics.json'
    rc = main(['evaluate', str(root / 'queries'), '--map', str(root / 'map'), '--weights',
               str(weights), '--config', str(cfg_path), '--reranker', 'all', '--radii',
               '3,10,30', '--json', str(out), '--report', str(root / 'report'),
               '--limit', '2', '--no-progress'])
    assert rc == 0
    table = capsys.readouterr().out
    assert '| msgv |' in table and '| none |' in table and '| sgv |' in table
    data = json.loads(out.read_text())
    assert TOP_KEYS <= set(data)
    assert set(data['results']) == {'none', 'sgv', 'polar', 'msgv'}
    for m in data['results'].values():
        assert METRIC_KEYS <= set(m)
        assert set(m['recall_at_1']) == set(m['recall_at_5']) == {'3', '10', '30'}
        assert m['num_queries'] == 2
        assert set(m['runtime_ms']) >= {'encode', 'retrieve', 'rerank', 'register', 'total'}
        assert all(set(v) == {'mean', 'std'} for v in m['runtime_ms'].values())
        succ = m['success_rate_succ'] if m['success_rate_succ'] is not None else 1.0
        assert 0.0 <= m['success_rate_all'] <= succ + 1e-12 <= 1.0 + 1e-12
        for r in ('3', '10', '30'):
            assert m['recall_at_1'][r] <= m['recall_at_5'][r]
        pub = m['published']
        assert pub['localised'] + pub['wrong'] + pub['silent'] == pytest.approx(1.0)
        assert pub['silent'] == pytest.approx(1.0 - m['accepted_rate'])
        # re-gating the settled registrations at the shipped accept.min_inliers reproduces the
        # localiser's own accept decision
        op = m['pr_curve']['operating_point']
        assert op['threshold'] == cfg.accept.min_inliers
        assert op['recall'] == pytest.approx(pub['localised'])
        assert op['wrong'] == pytest.approx(pub['wrong'])
    assert 'What the node publishes' in table
    # one shared encoding: identical encode timings across the re-rankers, per query
    enc = {m: [q['runtime_ms']['encode'] for q in data['per_query'][m]] for m in data['results']}
    assert len({tuple(v) for v in enc.values()}) == 1
    # the per-query stage times are what the summary's means are taken over
    for m, rows in data['per_query'].items():
        totals = [q['runtime_ms']['total'] for q in rows]
        assert np.mean(totals) == pytest.approx(data['results'][m]['runtime_ms']['total']['mean'])
        assert all(q['runtime_ms']['total'] >= q['runtime_ms']['register'] for q in rows)
    # with k = 4 of 5 map entries every query finds its place in the top-5 at 10 m
    assert data['results']['none']['recall_at_5']['10'] == 1.0
    assert data['config']['retrieval']['top_k'] == 4
    for name in ('report.md', 'metrics.json', 'trajectory.png', 'recall_at_n.png',
                 'error_cdf.png', 'runtime.png', 'precision_recall.png'):
        assert (root / 'report' / name).stat().st_size > 100
    report_md = (root / 'report' / 'report.md').read_text()
    assert '## Results' in report_md
    # latency percentiles from the per-query times
    totals = [q['runtime_ms']['total'] for q in data['per_query']['msgv']]
    row = next(line for line in report_md.splitlines()
               if line.startswith(f'| msgv | {len(totals)} | '))
    assert row.split(' | ')[2] == f'{np.percentile(totals, 50):.0f}'
    assert row.split(' | ')[4] == f'{max(totals):.0f}'
    regs = np.mean([q['settled']['registrations'] for q in data['per_query']['msgv']])
    assert row.split(' | ')[7] == f'{regs:.2f}'

    # The same queries through the Localiser API give the same ranking and pose.
    loc = Localiser.from_config(cfg, root / 'map', weights)
    for name in ('msgv', 'none'):
        rows = data['per_query'][name]
        for row, (submap, _) in zip(rows, open_source(root / 'queries')):
            res = loc.localise(submap, reranker=name)
            assert row['stamp_ns'] == submap.stamp_ns
            assert row['top5'] == [c.index for c in res.candidates[:5]]
            est = estimate_pose(res, loc.database)
            np.testing.assert_allclose(np.reshape(row['T_map_est'], (4, 4)), est, atol=1e-6)
            assert row['accepted'] == res.accepted
            # the settled registration's numbers are the Localiser's, for tracing a pose
            settled, reg = row['settled'], res.registration
            assert settled['matched_index'] == res.matched_index
            assert settled['reason'] == res.reason and (res.accepted or res.reason)
            assert settled['odometry_confirmed'] == res.odometry_confirmed
            assert settled['registrations'] == res.work['registrations'] >= 1
            assert settled['icp_runs'] == res.work['icp_runs'] >= 0
            assert settled['inliers'] == reg.inlier_count
            assert settled['correspondences'] == reg.correspondences >= reg.inlier_count
            assert settled['inlier_ratio'] == pytest.approx(reg.inlier_ratio)


@pytest.mark.slow
def test_evaluate_with_peers(setup):
    root, cfg, cfg_path, weights = setup
    out = root / 'peers.json'
    assert main(['evaluate', str(root / 'queries'), '--map', str(root / 'map'), '--weights',
                 str(weights), '--config', str(cfg_path), '--reranker', 'msgv', '--peers',
                 '--json', str(out), '--no-progress']) == 0
    data = json.loads(out.read_text())
    peers = data['results']['peers']
    assert set(peers) == {'scan_context', 'fpfh_ransac', 'kiss_matcher'}
    for m in peers.values():
        assert METRIC_KEYS <= set(m) and m['num_queries'] == 3
        # every peer has an inlier count: a tuned gate scored on the test split, and a curve
        assert m['gated']['num_queries'] == 1 and 'inlier' in m['gated']['confidence']
        assert len(m['pr_curve']['threshold']) >= 1
    assert data['peer_gate']['tuning_queries'] == 2 and data['peer_gate']['reference'] == 'msgv'
    # the registration peers register exactly the pairs ranked by msgv
    ours = data['per_query']['msgv']
    for name in ('fpfh_ransac', 'kiss_matcher'):
        assert [r['top5'] for r in data['per_query'][name]] == [r['top5'] for r in ours]
    # Scan Context on this clean forest recognises every place within 10 m
    assert peers['scan_context']['recall_at_1']['10'] >= 0.6
    # and the classical registration of a correct pair succeeds on clean data
    assert peers['scan_context']['success_rate_succ'] > 0.5


def test_evaluate_errors_are_one_line(setup, capsys):
    root, cfg, cfg_path, weights = setup
    rc = main(['evaluate', str(root / 'nowhere'), '--map', str(root / 'map'), '--weights',
               str(weights)])
    assert rc == 1
    assert 'no such file' in capsys.readouterr().err
    rc = main(['evaluate', str(root / 'queries'), '--map', str(root / 'map'), '--weights',
               str(weights), '--radii', '3,x'])
    assert rc == 1


def test_corrupt_map_is_refused_unless_trusted(setup, tmp_path, capsys):
    """A flipped byte in the middle of an array: evaluate refuses the map naming the file;
    --no-verify (a map the user trusts) opens it anyway."""
    import shutil

    from hotfloc_core.database_format import NPY_HEADER_BYTES
    from hotfloc_core.errors import MapDatabaseError

    root, cfg, cfg_path, weights = setup
    bad = tmp_path / 'map'
    shutil.copytree(root / 'map', bad)
    f = bad / 'level2_xyz.npy'
    raw = bytearray(f.read_bytes())
    raw[NPY_HEADER_BYTES + (len(raw) - NPY_HEADER_BYTES) // 2] ^= 0x01
    f.write_bytes(bytes(raw))
    args = ['evaluate', str(root / 'queries'), '--map', str(bad), '--weights', str(weights),
            '--config', str(cfg_path), '--reranker', 'none', '--limit', '1', '--no-progress']
    capsys.readouterr()
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'checksum mismatch in level2_xyz.npy' in err[0]
    with pytest.raises(MapDatabaseError, match='level2_xyz.npy'):
        Localiser.from_config(cfg, bad, weights)
    assert main(args + ['--no-verify']) == 0


@pytest.mark.slow
@pytest.mark.ros
def test_via_ros_ranks_like_in_process(setup):
    """`--via-ros` replays through a live localiser node: same rankings as in-process."""
    root, cfg, cfg_path, weights = setup
    common = [str(root / 'queries'), '--map', str(root / 'map'), '--weights', str(weights),
              '--config', str(cfg_path), '--reranker', 'msgv', '--limit', '2', '--no-progress']
    assert main(['evaluate', *common, '--json', str(root / 'inproc.json')]) == 0
    assert main(['evaluate', *common, '--via-ros', '--json', str(root / 'ros.json')]) == 0
    ours = json.loads((root / 'inproc.json').read_text())['per_query']['msgv']
    ros = json.loads((root / 'ros.json').read_text())
    assert ros['via_ros'] is True
    got = ros['per_query']['msgv']
    assert [r['stamp_ns'] for r in got] == [r['stamp_ns'] for r in ours]
    assert [r['top5'] for r in got] == [r['top5'] for r in ours]
    # the node publishes only accepted poses; those must match the in-process ones
    for a, b in zip(got, ours):
        assert a['accepted'] == b['accepted']
        if a['accepted']:
            np.testing.assert_allclose(a['T_map_est'], b['T_map_est'], atol=1e-5)


def test_the_config_sets_the_registration_inference_settings_of_loaded_weights(setup):
    """model.registration's inference settings come from the config, not only from the
    weights file: changing them needs no retraining and no new map (same fingerprint)."""
    root, cfg, cfg_path, weights = setup
    stored = Localiser.from_config(cfg, root / 'map', weights).network.registration
    assert stored.patch_size == cfg.model.registration.patch_size
    changed = dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, registration=dataclasses.replace(
            cfg.model.registration, patch_size=16, sinkhorn_iterations=7, hypotheses='yaw')))
    loc = Localiser.from_config(changed, root / 'map', weights)   # the map still opens
    head = loc.network.registration
    assert (head.patch_size, head.optimal_transport.iterations, head.hypotheses) == \
        (16, 7, 'yaw')
    assert head.apply_inference_settings(changed.model.registration) == []
    # a file saved with another value keeps it under a config that leaves the key at its
    # default (a head trained with 128 correspondences keeps 128 under config/default.yaml)
    from hotfloc_core.model.network import load_network, save_network
    net = load_network(weights)
    net.registration.num_correspondences = 48
    net.model_cfg.registration.num_correspondences = 48
    own = root / 'own_settings.safetensors'
    save_network(net, own)
    assert net.fingerprint() == load_network(weights).fingerprint()   # no map depends on it
    kept = Localiser.from_config(cfg, root / 'map', own).network.registration
    assert kept.num_correspondences == 48 and kept.patch_size == stored.patch_size
    # and the registrations use them: every patch of the query is at most 16 wide
    submap, _ = next(iter(open_source(root / 'queries')))
    q = loc.encode(submap)
    assert head.prepare(q.levels)['patches'].index.shape[1] <= 16
