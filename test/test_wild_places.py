"""Wild-Places / CS-Wild-Places readers, published splits and the reproduce protocol, on
synthetic sequences written in the distributed formats (pcd binary and ascii with extra
fields, timestamp,x,y,z,qx,qy,qz,qw CSVs, both releases' folder names)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import apply, invert, make_transform
from hotfloc_core.io import open_source
from hotfloc_core.io import wild_places as wp
from hotfloc_core.io.pcd import read_pcd, write_pcd

T0 = 1623211342


def _yaw(theta: float, x: float, y: float, z: float = 0.0) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([x, y, z]))


def _world(rng, centre, extent=(260.0, 80.0), trees=500) -> np.ndarray:
    """Trees (vertical point columns) and a rough ground over a rectangle, map frame."""
    cx, cy = centre
    tx = rng.uniform(cx - extent[0] / 2, cx + extent[0] / 2, trees)
    ty = rng.uniform(cy - extent[1] / 2, cy + extent[1] / 2, trees)
    pts = [np.c_[np.repeat(tx, 12) + rng.normal(0, 0.15, trees * 12),
                 np.repeat(ty, 12) + rng.normal(0, 0.15, trees * 12),
                 rng.uniform(0, 8, trees * 12)]]
    gx = rng.uniform(cx - extent[0] / 2, cx + extent[0] / 2, 12000)
    gy = rng.uniform(cy - extent[1] / 2, cy + extent[1] / 2, 12000)
    pts.append(np.c_[gx, gy, 0.3 * np.sin(gx / 7) + rng.normal(0, 0.05, len(gx))])
    return np.concatenate(pts)


def _submap(world: np.ndarray, T: np.ndarray, radius: float = 18.0) -> np.ndarray:
    near = world[np.linalg.norm(world[:, :2] - T[:2, 3], axis=1) < radius]
    return apply(invert(T), near).astype(np.float32)


def write_sequence(seq_dir, world, poses, *, clouds='Clouds_downsampled',
                   csv_name='poses_aligned.csv', binary=True, t0=T0, csv_stamps=None, seed=0):
    """A sequence as distributed: <clouds>/<timestamp>.pcd (x y z intensity ring) + CSV."""
    rng = np.random.default_rng(seed)
    stamps = [f'{t0 + 2 * i}.{rng.integers(0, 10 ** 6):06d}' for i in range(len(poses))]
    for ts, T in zip(stamps, poses):
        pts = _submap(world, T)
        write_pcd(seq_dir / clouds / f'{ts}.pcd', pts, binary=binary,
                     extra={'intensity': rng.uniform(0, 255, len(pts)),
                            'ring': rng.integers(0, 16, len(pts))})
    wp.write_poses_csv(seq_dir / csv_name, csv_stamps(stamps) if csv_stamps else stamps, poses)
    return stamps


def _venman_track(n: int, y: float = 0.0, x0: float = -110.0, x1: float = 40.0, yaw=0.0):
    """Along y through the Venman test region P3 (x > -62) from outside it."""
    return [_yaw(yaw + 0.1 * i, x, y, 1.0) for i, x in enumerate(np.linspace(x0, x1, n))]


@pytest.fixture(scope='module')
def venman_root(tmp_path_factory):
    """ROOT/Venman/V-01..V-03 (newer naming), V-03 written as ascii pcd."""
    root = tmp_path_factory.mktemp('wild_places')
    world = _world(np.random.default_rng(0), (-35.0, 0.0))
    for k, name in enumerate(('V-01', 'V-02', 'V-03')):
        write_sequence(root / 'Venman' / name, world,
                       _venman_track(6, y=0.8 * k, yaw=0.4 * k), binary=name != 'V-03',
                       t0=T0 + 10 ** 6 * k, seed=k)
    return root


# --- PCD --------------------------------------------------------------------------------------

@pytest.mark.parametrize('binary', [True, False])
def test_pcd_round_trip_with_extra_fields(tmp_path, binary):
    pts = np.random.default_rng(1).normal(0, 20, (500, 3)).astype(np.float32)
    path = write_pcd(tmp_path / 'a.pcd', pts, binary=binary,
                        extra={'intensity': np.arange(500), 't': np.ones(500)})
    got = read_pcd(path)
    np.testing.assert_allclose(got, pts, atol=1e-5 if binary else 1e-5 * 50)
    from hotfloc_core.io.folders import load_cloud

    np.testing.assert_array_equal(load_cloud(path), got)


def test_pcd_double_fields_and_truncation(tmp_path):
    pts = np.random.default_rng(2).normal(0, 5, (40, 3))
    head = ('VERSION 0.7\nFIELDS intensity x y z\nSIZE 4 8 8 8\nTYPE F F F F\nCOUNT 1 1 1 1\n'
            'WIDTH 40\nHEIGHT 1\nPOINTS 40\nDATA binary\n')
    rec = np.zeros(40, dtype=[('i', '<f4'), ('x', '<f8'), ('y', '<f8'), ('z', '<f8')])
    rec['x'], rec['y'], rec['z'] = pts.T
    (tmp_path / 'd.pcd').write_bytes(head.encode() + rec.tobytes())
    np.testing.assert_allclose(read_pcd(tmp_path / 'd.pcd'), pts, atol=1e-5)
    (tmp_path / 't.pcd').write_bytes(head.encode() + rec.tobytes()[:-10])
    with pytest.raises(InputError, match='expected'):
        read_pcd(tmp_path / 't.pcd')
    (tmp_path / 'n.pcd').write_bytes(head.replace('x y z', 'a b c').encode() + rec.tobytes())
    with pytest.raises(InputError, match='lack x, y, z'):
        read_pcd(tmp_path / 'n.pcd')


# --- layouts ------------------------------------------------------------------------------------

def test_stamp_parsing_is_exact():
    assert wp.stamp_ns('1623211342.183964') == 1623211342_183964000
    assert wp.stamp_ns('1623211342') == 1623211342_000000000
    assert wp.stamp_ns('12.5') == 12_500000000
    assert wp.stamp_ns('tile_3') is None


def test_wild_places_sequence_read_and_detected(venman_root):
    seq = wp.read_sequence(venman_root / 'Venman' / 'V-01')
    assert seq.kind == 'wild-places' and seq.env == 'Venman' and len(seq) == 6
    assert seq.cloud_dir.name == 'Clouds_downsampled' and seq.matched_by == 'name'
    src = open_source(venman_root / 'Venman' / 'V-01')
    assert 'Wild-Places sequence Venman/V-01' in src.describe() and len(src) == 6
    got = list(src)
    np.testing.assert_allclose(got[2][1], _venman_track(6)[2], atol=1e-5)
    assert got[0][0].stamp_ns == seq.stamps_ns[0] and len(got[0][0].points) > 500
    # the ascii sequence reads the same way
    v3 = list(open_source(venman_root / 'Venman' / 'V-03'))
    assert len(v3) == 6 and len(v3[0][0].points) > 500
    # the environment folder: all three sequences, one map frame
    assert len(open_source(venman_root / 'Venman')) == 18


def test_first_release_naming_and_broken_timestamps(tmp_path):
    world = _world(np.random.default_rng(3), (0.0, 0.0))
    poses = _venman_track(4)
    # first release: ROOT/V-01 with Clouds/ + poses.csv; CSV stamps lost digits (value match)
    write_sequence(tmp_path / 'V-01', world, poses, clouds='Clouds', csv_name='poses.csv',
                   csv_stamps=lambda s: [v[:-1] for v in s])
    seq = wp.read_sequence(tmp_path / 'V-01')
    assert seq.matched_by == 'value' and seq.cloud_dir.name == 'Clouds'
    assert seq.env == 'Venman' and seq.poses_file.name == 'poses.csv'
    # stamps that name no file at all: matched by position, as fix_broken_timestamps.py does
    write_sequence(tmp_path / 'K-02', world, poses, clouds='Clouds', csv_name='poses.csv',
                   csv_stamps=lambda s: [f'{T0}.0'] * len(s))
    seq = wp.read_sequence(tmp_path / 'K-02')
    assert seq.matched_by == 'position' and seq.env == 'Karawatha'
    assert list(np.diff(seq.stamps_ns) > 0) == [True] * 3
    np.testing.assert_allclose(seq.poses[3], poses[3], atol=1e-5)
    layout = wp.open_layout(tmp_path)
    assert sorted(layout.envs()) == ['Karawatha', 'Venman']
    with pytest.raises(InputError, match='one environment'):
        open_source(tmp_path)


def test_partial_layouts_name_the_missing_file(tmp_path):
    world = _world(np.random.default_rng(4), (0.0, 0.0))
    write_sequence(tmp_path / 'V-01', world, _venman_track(3))
    (tmp_path / 'V-01' / 'poses_aligned.csv').unlink()
    with pytest.raises(InputError, match=r'missing poses_aligned_fixed.csv or poses_aligned.csv'
                                         r'.*Wild-Places sequence'):
        open_source(tmp_path / 'V-01')
    write_sequence(tmp_path / 'V-02', world, _venman_track(3))
    for f in (tmp_path / 'V-02' / 'Clouds_downsampled').iterdir():
        f.unlink()
    (tmp_path / 'V-02' / 'Clouds_downsampled').rmdir()
    with pytest.raises(InputError, match=r'missing Clouds_downsampled or Clouds/'):
        open_source(tmp_path / 'V-02')
    stamps = write_sequence(tmp_path / 'V-03', world, _venman_track(3))
    (tmp_path / 'V-03' / 'Clouds_downsampled' / f'{stamps[1]}.pcd').unlink()
    with pytest.raises(InputError, match=f'{stamps[1]}.pcd'):
        open_source(tmp_path / 'V-03')
    aerial = tmp_path / 'Samford' / '2023_aerial_tiles'
    write_pcd(aerial / 'clouds' / '0.pcd', np.ones((10, 3)))
    with pytest.raises(InputError, match=r'missing poses.csv.*CS-Wild-Places'):
        open_source(aerial)


def test_own_folder_datasets_are_not_taken_for_wild_places(tmp_path):
    from hotfloc_core.io.folders import write_folder_dataset

    rng = np.random.default_rng(5)
    write_folder_dataset(tmp_path / 'ds', [rng.normal(size=(50, 3))], [np.eye(4)], [0])
    assert not wp.is_wild_places(tmp_path / 'ds') and not wp.is_wild_places(tmp_path)
    assert open_source(tmp_path / 'ds').layout is None


# --- splits -----------------------------------------------------------------------------------

def test_wild_places_split_follows_the_published_regions():
    rng = np.random.default_rng(6)
    for env in ('Venman', 'Karawatha'):
        xy = rng.uniform(-600, 700, (4000, 2))
        got = wp.wild_places_split(env, xy)
        test = np.zeros(len(xy), bool)
        for poly in wp.WP_TEST_REGIONS[env]:
            test |= MplPath(np.asarray(poly, float)).contains_points(xy)
        d = np.linalg.norm(xy[:, None] - np.asarray(wp.WP_BUFFERS[env], float)[None], axis=2)
        buffer = (d < 30.0).any(axis=1) & ~test
        np.testing.assert_array_equal(got == 'test', test)
        np.testing.assert_array_equal(got == 'buffer', buffer)
        assert test.sum() > 100 and buffer.sum() > 10
    # hand-checked points: inside P3, a buffer centre outside P1, far away
    got = wp.wild_places_split('Venman', np.array([[0.0, 0.0], [-189.0, 12.0], [500, 500]]))
    assert list(got) == ['test', 'buffer', 'train']


def test_inter_sequence_pairs_and_training_split(venman_root):
    layout = wp.open_layout(venman_root)
    pairs = wp.inter_sequence_pairs(layout)
    names = [(p.database.name, p.query.name) for p in pairs]
    assert sorted(names) == sorted((a, b) for a in ('V-01', 'V-02', 'V-03')
                                   for b in ('V-01', 'V-02', 'V-03') if a != b)
    for p in pairs:
        assert len(p.db_index) == len(p.database)              # database = whole sequence
        xy = p.query.xy[p.query_index]
        assert (xy[:, 0] > -62).all()                          # P3 starts at x = -62
        rest = np.setdiff1d(np.arange(len(p.query)), p.query_index)
        assert (p.query.xy[rest, 0] < -62).all()
    train = wp.training_indices(layout)['Venman']
    assert [s.name for s, _ in train] == ['V-01', 'V-02']      # the first two sequences
    for s, idx in train:
        assert (wp.wild_places_split('Venman', s.xy[idx]) == 'train').all()
        assert len(idx) == (wp.wild_places_split('Venman', s.xy) == 'train').sum()


def _cs_root(tmp_path, rng):
    """CS-Wild-Places Venman split in UTM: two ground sequences, one aerial tile folder."""
    x0, y0 = 519800.0, 6943700.0       # inside the third Venman test region
    world = _world(rng, (x0 - 60, y0), extent=(300.0, 80.0))
    ground = [[_yaw(0.2 * i, x, y0 + 1.5 * k, 0.5) for i, x in
               enumerate(np.linspace(x0 - 150, x0 + 20, 5))] for k in range(2)]
    for k, poses in enumerate(ground):
        write_sequence(tmp_path / 'Venman' / f'2021_06_1{k}_V-0{k + 1}_ground_sample0.5s',
                       world, poses, clouds='clouds', csv_name='poses.csv', seed=k,
                       binary=k == 0)
    tiles = [make_transform(np.eye(3), np.array([x, y0, 0.0]))
             for x in np.linspace(x0 - 150, x0 + 20, 6)]
    write_sequence(tmp_path / 'Venman' / 'aerial_tiles', world, tiles, clouds='clouds',
                   csv_name='poses.csv', csv_stamps=None, seed=9)
    return tmp_path, x0, y0


def test_cs_wild_places_layout_and_split(tmp_path):
    root, x0, y0 = _cs_root(tmp_path, np.random.default_rng(7))
    layout = wp.open_layout(root)
    assert layout.kind == 'cs-wild-places'
    kinds = sorted(s.kind for s in layout.sequences)
    assert kinds == ['cs-aerial', 'cs-ground', 'cs-ground']
    assert 'CS-Wild-Places aerial Venman/aerial_tiles' in \
        open_source(root / 'Venman' / 'aerial_tiles').describe()
    seqs = layout.envs()['Venman']
    split = wp.cs_split(seqs, 'Venman')
    region = wp.CS_TEST_REGIONS['Venman']
    tests = []
    for s in seqs:
        inside = np.zeros(len(s), bool)
        for poly in region:
            inside |= MplPath(np.asarray(poly)).contains_points(s.xy)
        if s.kind == 'cs-aerial':
            assert not (split[s.name] == 'test').any()         # aerial is never a query
        else:
            np.testing.assert_array_equal(split[s.name] == 'test', inside)
            tests.append(s.xy[inside])
    q = np.concatenate(tests)
    assert len(q) >= 2
    for s in seqs:
        d = np.linalg.norm(s.xy[:, None] - q[None], axis=2).min(axis=1)
        want = np.where(split[s.name] == 'test', 'test',
                        np.where(d <= 30.0, 'buffer', 'train'))
        np.testing.assert_array_equal(split[s.name], want)
    pairs = wp.inter_sequence_pairs(layout)
    assert len(pairs) == 2 and all(p.database.kind == 'cs-aerial' for p in pairs)
    assert all(p.query.kind == 'cs-ground' for p in pairs)


def test_intra_sequence_rules():
    # a loop driven twice, 20 min apart: revisits exist only on the second lap
    n = 80
    t = np.r_[np.arange(n) * 10.0, 1200 + np.arange(n) * 10.0]
    ang = np.r_[np.linspace(0, 2 * np.pi, n, endpoint=False)] * np.ones(2)[:, None]
    xy = np.c_[100 * np.cos(ang.ravel()), 100 * np.sin(ang.ravel())]
    perfect = wp.intra_sequence_recall(xy.astype(np.float32), xy, t)
    # brute force of the rules
    revisits = 0
    for q in range(len(t)):
        if t[q] - t[0] < 600:
            continue
        tt = int(np.flatnonzero(t > t[q] - 600)[0]) + 1
        if (np.linalg.norm(xy[:tt] - xy[q], axis=1) < 3).any() and tt > 25:
            revisits += 1
    assert perfect['num_revisits'] == revisits == n
    assert perfect['recall_at_1'] == 1.0
    noise = np.random.default_rng(8).normal(size=(len(t), 16)).astype(np.float32)
    assert wp.intra_sequence_recall(noise, xy, t)['recall_at_1'] < 0.3


# --- pipeline ---------------------------------------------------------------------------------

def test_training_folders_feed_the_trainer(venman_root, tmp_path):
    from hotfloc_core.train.datasets import find_sessions, read_folder_session

    worlds = wp.write_training_folders(venman_root, tmp_path / 'cache', 'train')
    assert len(worlds) == 1
    sessions = find_sessions(worlds[0])
    assert [s.name for _, s in sessions] == ['V-01', 'V-02'] and len({w for w, _ in sessions}) == 1
    layout = wp.open_layout(venman_root)
    for (_, sdir), (seq, idx) in zip(sessions, wp.training_indices(layout)['Venman']):
        files, stamps, poses = read_folder_session(sdir)
        assert files == [seq.files[i].resolve() for i in idx]
        np.testing.assert_array_equal(stamps, seq.stamps_ns[idx])
        np.testing.assert_allclose(poses, seq.poses[idx], atol=1e-6)
    val = wp.write_training_folders(venman_root, tmp_path / 'cache', 'test')
    assert [s.name for _, s in find_sessions(val[0])] == ['V-01', 'V-02']


def test_build_map_and_evaluate_round_trip(venman_root, tmp_path, capsys):
    from hotfloc_ros.cli import main

    out = tmp_path / 'map'
    assert main(['build-map', str(venman_root / 'Venman' / 'V-01'), '-o', str(out),
                 '--no-progress']) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['entries'] == 6 and 'Wild-Places sequence Venman/V-01' in summary['source']
    js = tmp_path / 'eval.json'
    assert main(['evaluate', str(venman_root / 'Venman' / 'V-02'), '--map', str(out),
                 '--reranker', 'none', '--json', str(js), '--no-progress', '--limit', '3']) == 0
    payload = json.loads(js.read_text())
    assert payload['num_inputs'] == 3 and len(payload['per_query']['none']) == 3


def test_reproduce_wild_places_tiny(venman_root, tmp_path, capsys):
    from hotfloc_ros.cli import main

    out = tmp_path / 'rep'
    assert main(['reproduce', 'wild-places', str(venman_root), '-o', str(out), '--reranker',
                 'none', '--limit', '2', '--no-progress']) == 0
    text = capsys.readouterr().out
    assert '| hotfloc (ours) | --- |' in text and '| HOTFLoc++ (paper) | --- | 79.9 | 96.9' in text
    summary = json.loads((out / 'summary.json').read_text())
    assert len(summary['pairs']) == 6 and summary['splits']['Venman']['pairs'] == 6
    for p in summary['pairs']:
        pair = json.loads(open(p['json']).read())
        assert pair['protocol']['recall_radii_m'] == [3.0]
        assert pair['protocol_pair']['database'] == p['database']
    assert sorted((out / 'maps' / 'Venman').iterdir())[0].name == 'V-01'


def test_reproduce_rejects_the_other_dataset(venman_root, tmp_path):
    from hotfloc_ros.cli import main

    assert main(['reproduce', 'cs-wild-places', str(venman_root), '-o',
                 str(tmp_path / 'x'), '--no-progress']) == 1


def test_train_config_paths_become_the_published_splits(venman_root, tmp_path):
    from hotfloc_core.config import load_config
    from hotfloc_ros.commands.train import wild_places_data

    cfg = load_config('config/train_wild_places.yaml', {'train': {
        'data': [str(venman_root)], 'val_data': [str(venman_root)],
        'cache_dir': str(tmp_path / 'cache'), 'polar': {'fusion_data': [str(venman_root)]}}})
    got = wild_places_data(cfg)
    assert got.train.data != cfg.train.data and len(got.train.data) == 1
    assert '-train-' in got.train.data[0] and '-test-' in got.train.val_data[0]
    assert got.train.polar.fusion_data == got.train.val_data
    unchanged = load_config('config/train_cpu_small.yaml')
    assert wild_places_data(unchanged) is unchanged


def test_reproduce_cs_wild_places_tiny(tmp_path, capsys):
    from hotfloc_ros.cli import main

    root, _, _ = _cs_root(tmp_path / 'cs', np.random.default_rng(7))
    out = tmp_path / 'rep'
    assert main(['reproduce', 'cs-wild-places', str(root), '-o', str(out), '--reranker',
                 'none', '--no-progress']) == 0
    text = capsys.readouterr().out
    assert '### Venman (baseline set)' in text and 'R1 (10 m)' in text
    assert '| HOTFLoc++ (paper) | --- | 38.4 | 68.1 | 65.2 | 82.1 |' in text
    summary = json.loads((out / 'summary.json').read_text())
    assert [p['database'] for p in summary['pairs']] == ['aerial_tiles'] * 2
    for p in summary['pairs']:
        pair = json.loads(open(p['json']).read())
        assert pair['protocol']['recall_radii_m'] == [10.0, 30.0]
        assert 'ground' in pair['protocol_pair']['query']


@pytest.mark.slow
def test_train_recipe_runs_on_wild_places_folders(tmp_path, capsys):
    """config/train_wild_places.yaml, shrunk: polar stage, fusion fit and both joint stages read
    a Wild-Places root through `hotfloc train` (about 30 s on one thread)."""
    import yaml

    from hotfloc_ros.cli import main

    root = tmp_path / 'root'
    world = _world(np.random.default_rng(0), (-35.0, 0.0))
    for k, name in enumerate(('V-01', 'V-02', 'V-03')):
        write_sequence(root / 'Venman' / name, world, _venman_track(8, y=0.8 * k, yaw=0.4 * k),
                       t0=T0 + 10 ** 6 * k, seed=k)
    cfg = yaml.safe_load(open('config/train_wild_places.yaml'))
    tr = cfg['train']
    tr.update(data=[str(root)], val_data=[str(root)], cache_dir=str(tmp_path / 'cache'),
              out_dir=str(tmp_path / 'run'), device='cpu', num_threads=1, val_queries=4)
    tr['polar'].update(fusion_data=[str(root)], steps=2, val_every=1, anchors_per_world=4)
    for stage in ('stage1', 'stage2'):
        tr[stage].update(epochs=1, steps_per_epoch=1, batch_pairs=4)
    (tmp_path / 'cfg.yaml').write_text(yaml.safe_dump(cfg))
    assert main(['train', str(tmp_path / 'cfg.yaml'), '--max-minutes', '5']) == 0
    out = capsys.readouterr().out
    assert 'train split' in out and 'global step 2' in out
