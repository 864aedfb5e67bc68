"""Issue 11, map faults: every corruption of a map on disk gives a clear MapDatabaseError."""

import json
import shutil

import numpy as np
import pytest
import torch
from map_fakes import FINGERPRINT, LEVEL_DIMS, fake_encode, random_cloud, random_pose

from hotfloc_core.database import MapDatabase
from hotfloc_core.database_format import NPY_HEADER_BYTES, manifest_digest
from hotfloc_core.database_writer import MapDatabaseWriter
from hotfloc_core.errors import MapDatabaseError


@pytest.fixture()
def map_dir(tmp_path):
    rng = np.random.default_rng(0)
    enc = fake_encode([torch.from_numpy(random_cloud(rng, 300)) for _ in range(3)])
    with MapDatabaseWriter(tmp_path / 'map', FINGERPRINT, LEVEL_DIMS, 'faults') as w:
        for b in range(3):
            w.add(enc.cloud(b), enc.global_desc[b], random_pose(rng), b)
    return tmp_path / 'map'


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


@pytest.mark.parametrize('name', ['global_desc', 'poses', 'level0_feats', 'level2_offsets'])
def test_truncated_array(map_dir, name):
    f = map_dir / f'{name}.npy'
    f.write_bytes(f.read_bytes()[:-5])
    with pytest.raises(MapDatabaseError, match=f'{name}.npy'):
        MapDatabase.open(map_dir)


@pytest.mark.parametrize('name', ['global_desc', 'stamps', 'level1_xyz', 'level2_parent'])
def test_flipped_data_byte_caught_by_verify(map_dir, name):
    f = map_dir / f'{name}.npy'
    raw = bytearray(f.read_bytes())
    raw[NPY_HEADER_BYTES + (len(raw) - NPY_HEADER_BYTES) // 2] ^= 0x10
    f.write_bytes(bytes(raw))
    MapDatabase.open(map_dir)  # cheap open checks shapes only
    with pytest.raises(MapDatabaseError, match=f'checksum mismatch in {name}.npy'):
        MapDatabase.open(map_dir, verify=True)


def test_flipped_header_byte(map_dir):
    f = map_dir / 'poses.npy'
    raw = bytearray(f.read_bytes())
    raw[raw.index(b'(3, 4, 4)') + 1] = ord('7')
    f.write_bytes(bytes(raw))
    with pytest.raises(MapDatabaseError, match='poses.npy'):
        MapDatabase.open(map_dir)


def test_missing_manifest_and_missing_array(map_dir):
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
    with pytest.raises(MapDatabaseError, match='manifest says'):
        MapDatabase.open(map_dir)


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
    with pytest.raises(MapDatabaseError, match='level0_offsets is inconsistent'):
        MapDatabase.open(map_dir)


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
