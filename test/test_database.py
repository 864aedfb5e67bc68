import json

import numpy as np
import pytest
import torch
from map_fakes import FINGERPRINT, LEVEL_DIMS, fake_encode, random_cloud, random_pose

from hotfloc_core.database import MapDatabase, is_aerial_map
from hotfloc_core.database_writer import MapDatabaseWriter
from hotfloc_core.errors import InputError, MapDatabaseError
from hotfloc_core.types import LevelFeatures


def _entries(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    enc = fake_encode([torch.from_numpy(random_cloud(rng, 300)) for _ in range(n)])
    return enc, [random_pose(rng) for _ in range(n)]


def _write(path, enc, poses, **kw):
    with MapDatabaseWriter(path, FINGERPRINT, LEVEL_DIMS, 'unit-test', **kw) as w:
        for b in range(enc.batch_size):
            w.add(enc.cloud(b), enc.global_desc[b], poses[b], 1000 + b)
    return path


def test_round_trip(tmp_path):
    enc, poses = _entries(4)
    db = MapDatabase.open(_write(tmp_path / 'map', enc, poses), FINGERPRINT, verify=True)
    assert len(db) == 4 and db.fingerprint == FINGERPRINT and db.level_dims == LEVEL_DIMS
    for b in range(4):
        np.testing.assert_array_equal(db.pose(b), poses[b])
        assert db.stamp(b) == 1000 + b
        for got, ref in zip(db.levels(b), enc.cloud(b)):
            assert got.feats.dtype == torch.float32 and got.xyz.dtype == torch.float32
            assert torch.equal(got.xyz, ref.xyz) and torch.equal(got.parent, ref.parent)
            assert torch.allclose(got.feats, ref.feats, atol=1e-3)
            assert int(got.batch.abs().sum()) == 0
    assert db.poses.shape == (4, 4, 4) and db.poses.dtype == np.float64
    m = db.manifest
    assert m['entries'] == 4 and m['source'] == ['unit-test'] and m['schema_version'] == 1
    assert set(a['sha256'] for a in m['arrays'].values()).__len__() > 1


def test_search_self_and_batched(tmp_path):
    enc, poses = _entries(6)
    db = MapDatabase.open(_write(tmp_path / 'map', enc, poses))
    idx, scores = db.search(enc.global_desc[3], k=3)
    assert idx.shape == (3,) and idx[0] == 3 and scores[0] == pytest.approx(1.0, abs=1e-5)
    assert np.all(np.diff(scores) <= 1e-6)
    idx, scores = db.search(enc.global_desc.numpy(), k=100)
    assert idx.shape == (6, 6)
    np.testing.assert_array_equal(idx[:, 0], np.arange(6))
    with pytest.raises(InputError):
        db.search(np.zeros(5, np.float32), 2)
    with pytest.raises(InputError):
        db.search(np.full(enc.global_desc.shape[1], np.nan), 2)


def _tiny(d, rng):
    xyz = torch.from_numpy(rng.normal(size=(2, 3)).astype(np.float32))
    return LevelFeatures(xyz, torch.zeros(2, d), torch.full((2,), -1), torch.zeros(2).long())


def test_ivf_index_above_threshold(tmp_path):
    rng = np.random.default_rng(5)
    desc = rng.normal(size=(1500, 16)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    with MapDatabaseWriter(tmp_path / 'm', 'fp', [4], 'ivf') as w:
        for d in desc:
            w.add([_tiny(4, rng)], d, np.eye(4), 0)
    db = MapDatabase.open(tmp_path / 'm', index='ivf', ivf_threshold=1000)
    assert db.index_kind.startswith('ivf')
    idx, _ = db.search(desc[:200], 1)
    assert (idx[:, 0] == np.arange(200)).mean() > 0.95
    assert MapDatabase.open(tmp_path / 'm', index='ivf', ivf_threshold=2000).index_kind == 'flat'


def test_append_keeps_old_entries(tmp_path):
    enc, poses = _entries(3, 1)
    _write(tmp_path / 'map', enc, poses)
    enc2, poses2 = _entries(2, 2)
    with MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'second', append=True) as w:
        for b in range(2):
            w.add(enc2.cloud(b), enc2.global_desc[b], poses2[b], 7)
    db = MapDatabase.open(tmp_path / 'map', verify=True)
    assert len(db) == 5 and db.manifest['source'] == ['unit-test', 'second']
    np.testing.assert_array_equal(db.pose(1), poses[1])
    np.testing.assert_array_equal(db.pose(4), poses2[1])
    assert torch.equal(db.levels(4)[0].xyz, enc2.cloud(1)[0].xyz)
    assert torch.equal(db.levels(2)[1].parent, enc.cloud(2)[1].parent)
    with pytest.raises(MapDatabaseError, match='rebuild'):
        MapDatabaseWriter(tmp_path / 'map', 'other', LEVEL_DIMS, 'x', append=True)


def test_existing_target_needs_overwrite(tmp_path):
    enc, poses = _entries(2)
    _write(tmp_path / 'map', enc, poses)
    with pytest.raises(MapDatabaseError, match='--overwrite'):
        MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'x')
    enc3, poses3 = _entries(3, 9)
    _write(tmp_path / 'map', enc3, poses3, overwrite=True)
    db = MapDatabase.open(tmp_path / 'map', verify=True)
    assert len(db) == 3
    np.testing.assert_array_equal(db.pose(0), poses3[0])
    assert [p.name for p in tmp_path.iterdir()] == ['map']


def test_overwrite_refuses_non_map_directory(tmp_path):
    (tmp_path / 'home').mkdir()
    (tmp_path / 'home' / 'thesis.txt').write_text('precious')
    with pytest.raises(MapDatabaseError, match='not a map'):
        MapDatabaseWriter(tmp_path / 'home', FINGERPRINT, LEVEL_DIMS, 'x', overwrite=True)
    assert (tmp_path / 'home' / 'thesis.txt').read_text() == 'precious'


def test_exception_in_with_block_leaves_nothing(tmp_path):
    enc, poses = _entries(2)
    with pytest.raises(RuntimeError):
        with MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'x') as w:
            w.add(enc.cloud(0), enc.global_desc[0], poses[0], 0)
            raise RuntimeError('encoder crashed')
    assert list(tmp_path.iterdir()) == []


def test_rejects_bad_entries(tmp_path):
    enc, poses = _entries(1)
    w = MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'x')
    with pytest.raises(MapDatabaseError, match='levels'):
        w.add(enc.cloud(0)[:2], enc.global_desc[0], poses[0], 0)
    bad = enc.cloud(0)
    bad[0] = LevelFeatures(bad[0].xyz, bad[0].feats, bad[0].parent + 10_000, bad[0].batch)
    with pytest.raises(MapDatabaseError, match='parent'):
        w.add(bad, enc.global_desc[0], poses[0], 0)
    with pytest.raises(MapDatabaseError, match='pose'):
        w.add(enc.cloud(0), enc.global_desc[0], np.full((4, 4), np.nan), 0)
    with pytest.raises(MapDatabaseError, match='no entries'):
        w.commit()
    assert list(tmp_path.iterdir()) == []


def test_manifest_is_plain_json(tmp_path):
    enc, poses = _entries(1)
    m = json.loads((_write(tmp_path / 'map', enc, poses) / 'manifest.json').read_text())
    assert m['arrays']['poses'] == {**m['arrays']['poses'], 'dtype': '<f8', 'shape': [1, 4, 4]}
    assert m['arrays']['level0_feats']['dtype'] == '<f2'
    arr = np.load(tmp_path / 'map' / 'level1_offsets.npy', allow_pickle=False)
    assert arr[0] == 0 and arr[-1] == m['level_points'][1]


def _recomputed_sums(db):
    """Per-entry checksums recomputed from the arrays, in the manifest's column order."""
    from hotfloc_core.database_format import entry_row_ranges, entry_sums_of, level_of

    cols = []
    for name in db.manifest['entry_sums']['columns']:
        s = level_of(name)
        off = None if s is None else db.array(f'level{s}_offsets')
        cols.append(entry_sums_of(db.array(name), entry_row_ranges(name, len(db), off)))
    return np.stack(cols, axis=1)


def test_writer_streams_per_entry_sums_that_match_the_data(tmp_path):
    from hotfloc_core.database_format import ENTRY_SUMS

    enc, poses = _entries(4, 3)
    db = MapDatabase.open(_write(tmp_path / 'map', enc, poses), verify=True)
    meta = db.manifest['entry_sums']
    assert meta['file'] == ENTRY_SUMS and meta['algorithm'] == 'sha256-64'
    assert sorted(meta['columns']) == sorted(db.manifest['arrays'])
    sums = np.load(tmp_path / 'map' / ENTRY_SUMS)
    assert sums.shape == (4, len(meta['columns'])) and sums.dtype == np.uint64
    np.testing.assert_array_equal(sums, _recomputed_sums(db))
    desc_col = sums[:, meta['columns'].index('global_desc')]
    assert len(set(desc_col.tolist())) == 4 and 0 not in desc_col   # one per entry
    assert db.check().ok and db.summary()['entry_checksums']


def test_append_recomputes_sums_also_for_maps_without_them(tmp_path):
    from hotfloc_core.database_format import ENTRY_SUMS, manifest_digest

    enc, poses = _entries(3, 1)
    _write(tmp_path / 'map', enc, poses)
    ref = np.load(tmp_path / 'map' / ENTRY_SUMS)
    # Make it an old map (no per-entry sums), then append: every entry gets its sums.
    m = json.loads((tmp_path / 'map' / 'manifest.json').read_text())
    m.pop('entry_sums')
    m['manifest_sha256'] = manifest_digest(m)
    (tmp_path / 'map' / 'manifest.json').write_text(json.dumps(m))
    (tmp_path / 'map' / ENTRY_SUMS).unlink()
    enc2, poses2 = _entries(2, 2)
    with MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'second', append=True) as w:
        for b in range(2):
            w.add(enc2.cloud(b), enc2.global_desc[b], poses2[b], 7)
    db = MapDatabase.open(tmp_path / 'map', verify=True)
    sums = np.load(tmp_path / 'map' / ENTRY_SUMS)
    assert sums.shape[0] == 5
    np.testing.assert_array_equal(sums[:3], ref)
    np.testing.assert_array_equal(sums, _recomputed_sums(db))


def test_a_map_of_axis_aligned_entries_reads_as_aerial_tiles(tmp_path):
    """ALS tiles (T_map_tile pure translations) are told from a robot's session by the stored
    poses alone; `hotfloc info` reports it."""
    enc, poses = _entries(3, 5)
    tiles = [np.eye(4) for _ in poses]
    for i, T in enumerate(tiles):
        T[:3, 3] = [50.0 * i, 0.0, 2.0]
    aerial = MapDatabase.open(_write(tmp_path / 'tiles', enc, tiles), FINGERPRINT)
    ground = MapDatabase.open(_write(tmp_path / 'session', enc, poses), FINGERPRINT)
    assert is_aerial_map(aerial) and aerial.summary()['aerial_tiles'] is True
    assert not is_aerial_map(ground) and ground.summary()['aerial_tiles'] is False
