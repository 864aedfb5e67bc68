"""Map faults: every corruption of a map on disk gives a clear one-line MapDatabaseError naming
the file (and the damaged entries, from the per-entry checksums); ``skip_damaged`` uses the map
without those entries and search never returns them."""

import json
import shutil

import numpy as np
import pytest
import torch
from map_fakes import FINGERPRINT, LEVEL_DIMS, fake_encode, random_cloud, random_pose

from hotfloc_core.database import MapDatabase
from hotfloc_core.database_format import ENTRY_SUMS, NPY_HEADER_BYTES, manifest_digest
from hotfloc_core.database_writer import MapDatabaseWriter
from hotfloc_core.errors import MapDatabaseError

POLAR = (2, 3, 4)
ARRAYS = ['global_desc', 'poses', 'stamps', 'polar_map'] + [
    f'level{s}_{kind}' for s in range(3) for kind in ('feats', 'xyz', 'parent', 'offsets')]


@pytest.fixture()
def map_dir(tmp_path):
    rng = np.random.default_rng(0)
    enc = fake_encode([torch.from_numpy(random_cloud(rng, 300)) for _ in range(3)])
    with MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'faults') as w:
        for b in range(3):
            w.add(enc.cloud(b), enc.global_desc[b], random_pose(rng), b,
                  polar_map=rng.normal(size=POLAR).astype(np.float32))
    return tmp_path / 'map'


def _flip_in_entry(path, name, entry, byte=None, mask=0x10):
    """Flip one bit inside the bytes that ``entry`` owns in array ``name``; for an offsets
    array that is element entry + 1 (the end of ``entry``, the start of ``entry + 1``)."""
    f = path / f'{name}.npy'
    arr = np.load(f, mmap_mode='r')
    row_bytes = arr.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
    if name.endswith('_offsets'):
        row = entry + 1
    elif name.startswith('level'):
        off = np.load(path / f'{name.split("_")[0]}_offsets.npy')
        row = (int(off[entry]) + int(off[entry + 1])) // 2
    else:
        row = entry
    pos = int(arr.offset) + row * row_bytes + (row_bytes // 2 if byte is None else byte)
    del arr
    raw = bytearray(f.read_bytes())
    raw[pos] ^= mask
    f.write_bytes(bytes(raw))


def _edit_manifest(path, change, fix_checksum=True):
    m = json.loads((path / 'manifest.json').read_text())
    change(m)
    if fix_checksum:
        m['manifest_sha256'] = manifest_digest(m)
    (path / 'manifest.json').write_text(json.dumps(m))


def test_clean_map_opens_and_verifies(map_dir):
    assert len(MapDatabase.open(map_dir, FINGERPRINT, verify=True)) == 3


def test_other_fingerprint(map_dir):
    with pytest.raises(MapDatabaseError, match='built with model .*rebuild'):
        MapDatabase.open(map_dir, expected_fingerprint='0123abcd')


@pytest.mark.parametrize('name', ['global_desc', 'poses', 'polar_map', 'level0_feats',
                                  'level2_offsets', 'level1_parent'])
def test_truncated_array(map_dir, name):
    f = map_dir / f'{name}.npy'
    f.write_bytes(f.read_bytes()[:-5])
    with pytest.raises(MapDatabaseError, match=f'{name}.npy: .* bytes, expected .* '
                                               r'\(truncated; cut at entry 2\)') as e:
        MapDatabase.open(map_dir, skip_damaged=True)   # not skippable: the length is wrong
    assert '\n' not in str(e.value)


def test_truncated_in_the_middle_names_the_entry(map_dir):
    f = map_dir / 'level1_xyz.npy'
    off = np.load(map_dir / 'level1_offsets.npy')
    cut = NPY_HEADER_BYTES + 12 * (int(off[1]) + 1)    # one row into entry 1
    f.write_bytes(f.read_bytes()[:cut])
    with pytest.raises(MapDatabaseError, match=r'level1_xyz.npy: .*cut at entry 1\)'):
        MapDatabase.open(map_dir)


@pytest.mark.parametrize('name', ARRAYS)
def test_flipped_byte_names_file_and_entry_and_can_be_skipped(map_dir, name):
    before = MapDatabase.open(map_dir, verify=True)
    query = np.array(before.global_descriptors[1])
    assert before.search(query, 1)[0][0] == 1
    _flip_in_entry(map_dir, name, 1, byte=0, mask=0x01)
    # Offsets: element 2 bounds entries 1 and 2 (+-1 keeps it monotone: only sums see it).
    damaged = (1, 2) if name.endswith('_offsets') else (1,)
    MapDatabase.open(map_dir)  # the cheap open checks shapes only
    with pytest.raises(MapDatabaseError) as e:
        MapDatabase.open(map_dir, verify=True)
    msg = str(e.value)
    words = 'entry 1' if len(damaged) == 1 else 'entries 1, 2'
    assert f'checksum mismatch in {name}.npy ({words})' in msg and '\n' not in msg
    assert '--skip-damaged' in msg
    assert MapDatabase.inspect(map_dir).damage.files == {f'{name}.npy': damaged}
    db = MapDatabase.open(map_dir, skip_damaged=True)
    assert db.dropped_entries == set(damaged) and db.searchable == 3 - len(damaged)
    idx, _ = db.search(query, 10)
    assert set(idx.tolist()) == {0, 1, 2} - set(damaged)
    idx, _ = db.search(np.stack([query, query]), 10)
    assert idx.shape == (2, 3 - len(damaged)) and not set(idx.ravel()) & set(damaged)
    with pytest.raises(MapDatabaseError, match='entry 1 was dropped'):
        db.levels(1)
    with pytest.raises(MapDatabaseError, match='entry 1 was dropped'):
        db.polar_maps([0, 1])
    assert len(db.levels(0)) == 3 and db.polar_maps([0]).shape == (1, *POLAR)


def test_inconsistent_offsets_name_the_entries_and_can_be_skipped(map_dir):
    _flip_in_entry(map_dir, 'level0_offsets', 1, byte=4, mask=0x01)   # +2**32 rows
    with pytest.raises(MapDatabaseError, match=r'level0_offsets.npy is inconsistent at '
                                               r'entries 1, 2 \(corrupt map'):
        MapDatabase.open(map_dir)
    db = MapDatabase.open(map_dir, skip_damaged=True)
    assert db.dropped_entries == {1, 2}
    assert db.search(np.array(db.global_descriptors[2]), 3)[0].tolist() == [0]


def test_damage_in_several_entries_and_files(map_dir):
    _flip_in_entry(map_dir, 'poses', 0)
    _flip_in_entry(map_dir, 'level2_feats', 2)
    _flip_in_entry(map_dir, 'level2_feats', 1)
    damage = MapDatabase.inspect(map_dir).damage
    assert damage.files == {'poses.npy': (0,), 'level2_feats.npy': (1, 2)}
    assert damage.entries == {0, 1, 2} and damage.located
    with pytest.raises(MapDatabaseError, match='every entry is damaged'):
        MapDatabase.open(map_dir, skip_damaged=True)


def test_level_damage_behind_damaged_bounds_is_attributed(map_dir):
    """Bytes flipped in both the offsets and the level rows of entry 1: entry 1's rows cannot
    be re-hashed (bounds damaged), the others match, so the damage is entry 1's."""
    _flip_in_entry(map_dir, 'level1_offsets', 0, byte=0, mask=0x01)   # bounds of 0 and 1
    _flip_in_entry(map_dir, 'level1_feats', 1)
    damage = MapDatabase.inspect(map_dir).damage
    assert damage.files == {'level1_offsets.npy': (0, 1), 'level1_feats.npy': (0, 1)}
    assert MapDatabase.open(map_dir, skip_damaged=True).dropped_entries == {0, 1}


def test_damaged_entry_sums_cannot_name_entries(map_dir):
    _flip_in_entry(map_dir, 'stamps', 1)
    f = map_dir / ENTRY_SUMS
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0x01
    f.write_bytes(bytes(raw))
    with pytest.raises(MapDatabaseError, match='entry_sums.npy.*stamps.npy.*per-entry '
                                               'checksums are damaged'):
        MapDatabase.open(map_dir, verify=True)
    with pytest.raises(MapDatabaseError, match='cannot skip'):
        MapDatabase.open(map_dir, skip_damaged=True)


def test_map_without_entry_sums_opens_and_falls_back_to_whole_files(map_dir):
    _edit_manifest(map_dir, lambda m: m.pop('entry_sums'))
    (map_dir / ENTRY_SUMS).unlink()
    db = MapDatabase.open(map_dir, verify=True)
    assert len(db) == 3 and not db.summary()['entry_checksums']
    _flip_in_entry(map_dir, 'level0_xyz', 1)
    with pytest.raises(MapDatabaseError, match=r'checksum mismatch in level0_xyz.npy \(this '
                                               'map has no per-entry checksums'):
        MapDatabase.open(map_dir, verify=True)
    with pytest.raises(MapDatabaseError, match='cannot skip'):
        MapDatabase.open(map_dir, skip_damaged=True)


def test_flipped_header_byte(map_dir):
    f = map_dir / 'poses.npy'
    raw = bytearray(f.read_bytes())
    raw[raw.index(b'(3, 4, 4)') + 1] = ord('7')
    f.write_bytes(bytes(raw))
    with pytest.raises(MapDatabaseError, match='poses.npy'):
        MapDatabase.open(map_dir)


def test_missing_manifest_and_missing_array(map_dir):
    (map_dir / ENTRY_SUMS).unlink()
    with pytest.raises(MapDatabaseError, match='entry_sums.npy: array file missing'):
        MapDatabase.open(map_dir)
    (map_dir / 'level1_feats.npy').unlink()
    with pytest.raises(MapDatabaseError, match='level1_feats.npy: array file missing'):
        MapDatabase.open(map_dir)
    (map_dir / 'manifest.json').unlink()
    with pytest.raises(MapDatabaseError, match='manifest.json is missing'):
        MapDatabase.open(map_dir)


def test_edited_manifest(map_dir):
    _edit_manifest(map_dir, lambda m: m.update(entries=2), fix_checksum=False)
    with pytest.raises(MapDatabaseError, match='manifest checksum mismatch'):
        MapDatabase.open(map_dir)


def test_consistently_edited_manifest_still_caught(map_dir):
    _edit_manifest(map_dir, lambda m: m.update(entries=2))
    with pytest.raises(MapDatabaseError, match=r'manifest.json: .* listed as .*\(corrupt'):
        MapDatabase.open(map_dir)


def _shrink(m):
    """The manifest edited consistently to 2 entries (every listed shape follows)."""
    m['entries'] = 2
    for name, meta in m['arrays'].items():
        if not name.startswith('level'):
            meta['shape'][0] = 2
        elif name.endswith('_offsets'):
            meta['shape'][0] = 3


@pytest.mark.parametrize('change, match', [
    (lambda m: m['arrays']['poses'].update(shape=[4, 4, 4]),
     r'manifest.json: poses.npy listed as <f8 \[4, 4, 4\], but .* \[3, 4, 4\]'),
    (lambda m: m['level_points'].__setitem__(1, m['level_points'][1] + 1),
     'level1_.*listed as'),
    (_shrink, r'level0_offsets.npy: int64 \(4,\), manifest says int64 \(3,\)'),
])
def test_manifest_disagrees_with_array_length(map_dir, change, match):
    _edit_manifest(map_dir, change)
    with pytest.raises(MapDatabaseError, match=match) as e:
        MapDatabase.open(map_dir, skip_damaged=True)
    assert '\n' not in str(e.value)


@pytest.mark.parametrize('change, match', [
    (lambda m: m.update(schema_version=99), 'schema version 99'),
    (lambda m: m.update(format='other'), 'not a hotfloc map'),
    (lambda m: m.pop('level_dims'), 'level_dims'),
    (lambda m: m['arrays'].pop('stamps'), 'manifest lists arrays'),
])
def test_manifest_schema_faults(map_dir, change, match):
    _edit_manifest(map_dir, change)
    with pytest.raises(MapDatabaseError, match=match):
        MapDatabase.open(map_dir)


def test_garbage_manifest_and_not_a_directory(map_dir, tmp_path):
    (map_dir / 'manifest.json').write_bytes(b'\xff\x00{')
    with pytest.raises(MapDatabaseError, match='unreadable manifest'):
        MapDatabase.open(map_dir)
    with pytest.raises(MapDatabaseError, match='hotfloc build-map'):
        MapDatabase.open(tmp_path / 'nowhere')


def test_inconsistent_offsets(map_dir):
    f = map_dir / 'level0_offsets.npy'
    arr = np.load(f)
    arr[1], arr[2] = arr[2], arr[1]
    raw = f.read_bytes()[:NPY_HEADER_BYTES] + arr.astype('<i8').tobytes()
    f.write_bytes(raw)
    with pytest.raises(MapDatabaseError, match='level0_offsets.npy is inconsistent at entr'):
        MapDatabase.open(map_dir)


def test_info_verify_lists_damaged_entries(map_dir, capsys):
    from hotfloc_ros.cli import main

    assert main(['info', str(map_dir), '--verify']) == 0
    assert 'checksums    verified' in capsys.readouterr().out
    _flip_in_entry(map_dir, 'level1_xyz', 2)
    _flip_in_entry(map_dir, 'polar_map', 0)
    assert main(['info', str(map_dir), '--verify']) == 1
    out, err = capsys.readouterr()
    assert '  damaged    level1_xyz.npy: entries 2' in out
    assert '  damaged    polar_map.npy: entries 0' in out and '2 of 3 entries damaged' in out
    err = err.strip().splitlines()
    assert len(err) == 1 and 'level1_xyz.npy (entry 2)' in err[0] and map_dir.name in err[0]
    assert main(['info', str(map_dir), '--verify', '--json']) == 1
    report = json.loads(capsys.readouterr().out)
    assert report['damaged_entries'] == [0, 2]
    assert report['damaged'] == {'level1_xyz.npy': [2], 'polar_map.npy': [0]}
    assert main(['info', str(map_dir)]) == 0     # without --verify: cheap checks only


def test_map_deleted_while_open_keeps_serving(map_dir):
    db = MapDatabase.open(map_dir)
    ref = [lv.feats.clone() for lv in db.levels(2)]
    query = np.array(db.global_descriptors[1])
    shutil.rmtree(map_dir)
    assert db.search(query, 1)[0][0] == 1
    for got, want in zip(db.levels(2), ref):
        assert torch.equal(got.feats, want)
    with pytest.raises(MapDatabaseError):
        MapDatabase.open(map_dir)


@pytest.fixture(scope='module')
def net_map(tmp_path_factory):
    """A 4-entry map built by a seeded random network from views of one synthetic forest,
    plus a folder dataset of queries (the map views themselves)."""
    from net_maps import write_net_map

    from hotfloc_core.geometry import apply, invert, make_transform, rotation_z
    from hotfloc_core.io.folders import write_folder_dataset

    root = tmp_path_factory.mktemp('netmap')
    rng = np.random.default_rng(3)
    g = rng.uniform(-40, 40, size=(4000, 2))
    trunks = [np.c_[c[0] + 0.4 * np.cos(a), c[1] + 0.4 * np.sin(a), rng.uniform(0, 9, 80)]
              for c, a in ((rng.uniform(-40, 40, 2), rng.uniform(0, 6.3, 80))
                           for _ in range(50))]
    world = np.vstack([np.c_[g, 0.05 * rng.normal(size=len(g))], *trunks])
    poses = [make_transform(rotation_z(0.4 * i), [-15.0 + 10.0 * i, 0.0, 0.0])
             for i in range(4)]
    views = []
    for T in poses:
        body = apply(invert(T), world)
        views.append(body[np.linalg.norm(body[:, :2], axis=1) < 18].astype(np.float32))
    write_folder_dataset(root / 'queries', views, poses, [100 + i for i in range(4)])
    cfg, cfg_path, weights = write_net_map(
        root, [(v, T, 100 + i) for i, (v, T) in enumerate(zip(views, poses))], 500, 'net')
    return root, cfg, cfg_path, weights


def test_skip_damaged_in_localiser_and_evaluate(net_map, tmp_path, capsys, caplog):
    """The query is map entry 2's own cloud; entry 2 damaged: refused by default, and with
    skip_damaged never a candidate (the Localiser) and evaluate runs with a warning."""
    from hotfloc_core.io import open_source
    from hotfloc_core.localiser import Localiser
    from hotfloc_ros.cli import main

    root, cfg, cfg_path, weights = net_map
    bad = tmp_path / 'map'
    shutil.copytree(root / 'map', bad)
    submap = [s for s, _ in open_source(root / 'queries')][2]
    good = Localiser.from_config(cfg, root / 'map', weights, rerankers=('none',))
    assert 2 in [c.index for c in good.localise(submap, 'none').candidates]
    _flip_in_entry(bad, 'level0_feats', 2)
    with pytest.raises(MapDatabaseError, match=r'level0_feats.npy \(entry 2\)'):
        Localiser.from_config(cfg, bad, weights, rerankers=('none',))
    loc = Localiser.from_config(cfg, bad, weights, rerankers=('none',), skip_damaged=True)
    result = loc.localise(submap, 'none')
    assert [c.index for c in result.candidates] and \
        2 not in [c.index for c in result.candidates] and result.matched_index != 2
    args = ['evaluate', str(root / 'queries'), '--map', str(bad), '--weights', str(weights),
            '--config', str(cfg_path), '--reranker', 'none', '--every', '2', '--no-progress']
    capsys.readouterr()
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'level0_feats.npy (entry 2)' in err[0]
    caplog.clear()
    assert main(args + ['--skip-damaged']) == 0
    assert any('1 of 4 entries dropped as damaged' in r.getMessage() and
               r.levelname == 'WARNING' for r in caplog.records)


def test_node_reload_with_skip_damaged_entries(net_map, tmp_path):
    """In-process node (real rclpy): with skip_damaged_entries the damaged map loads with the
    drop named in the answer and the entry is never a candidate; without it the reload is
    refused and the previous map kept."""
    import rclpy
    from rclpy.parameter import Parameter
    from ros_harness import unique_domain_id

    from hotfloc_core.io import open_source
    from hotfloc_ros import diagnostics as diag
    from hotfloc_ros.localiser_node import LocaliserNode

    root, cfg, cfg_path, weights = net_map
    bad = tmp_path / 'map'
    shutil.copytree(root / 'map', bad)
    _flip_in_entry(bad, 'poses', 2)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=unique_domain_id())
    node = LocaliserNode(context=ctx, parameter_overrides=[
        Parameter('weights', value=str(weights)), Parameter('skip_damaged_entries', value=True),
        Parameter('preprocess.max_points', value=500)])
    try:
        def reload():
            return node._on_reload_map(None, type('R', (), {})())

        node.set_parameters([Parameter('map_path', value=str(bad))])
        res = reload()
        assert res.success, res.message
        assert '1 damaged entry dropped: checksum mismatch in poses.npy (entry 2)' in res.message
        status = node.heartbeat_status()     # a degraded map stays visible on /diagnostics
        assert status.level == diag.WARN and 'poses.npy (entry 2)' in status.message
        submap = [s for s, _ in open_source(root / 'queries')][2]
        cands = node._localiser.localise(submap, 'none').candidates
        assert cands and 2 not in [c.index for c in cands]
        node.set_parameters([Parameter('skip_damaged_entries', value=False)])
        res = reload()
        assert not res.success and 'poses.npy (entry 2)' in res.message
        assert 'keeping the previous map' in res.message
        assert node._localiser.database.dropped_entries == {2}
    finally:
        node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
