import dataclasses

import numpy as np
import pytest
import torch
from map_fakes import (
    FINGERPRINT,
    LEVEL_DIMS,
    fake_encode,
    random_cloud,
    write_bag,
)

from hotfloc_core.config import HotflocConfig
from hotfloc_core.database import MapDatabase
from hotfloc_core.errors import MapDatabaseError
from hotfloc_core.geometry import make_transform, rotation_z
from hotfloc_core.io.folders import write_folder_dataset
from hotfloc_core.mapping import build_map
from hotfloc_core.preprocess import Preprocessor
from hotfloc_ros.cli import main as cli_main

S = 1_000_000_000


def _session(n=6, seed=0, step_m=2.0):
    rng = np.random.default_rng(seed)
    clouds = [random_cloud(rng, 600) for _ in range(n)]
    poses = [make_transform(rotation_z(0.2 * i), [step_m * i, 1.0, 0.0]) for i in range(n)]
    return clouds, poses, [i * S for i in range(n)]


def _cfg(**build):
    cfg = HotflocConfig()
    return dataclasses.replace(cfg, build=dataclasses.replace(cfg.build, **build))


def _pre():
    return Preprocessor(voxel_size_m=0.5, min_points=16, max_points=400)


def _build(src, out, cfg=None, **kw):
    return build_map(src, out, fake_encode, FINGERPRINT, LEVEL_DIMS, _pre(), cfg or _cfg(),
                     progress=False, **kw)


def test_folder_build_matches_direct_encoding(tmp_path):
    clouds, poses, stamps = _session()
    src = write_folder_dataset(tmp_path / 'ds', clouds, poses, stamps)
    summary = _build(src, tmp_path / 'map', _cfg(batch_size=4))
    assert summary['entries'] == 6 and summary['clouds_read'] == 6
    db = MapDatabase.open(tmp_path / 'map', FINGERPRINT, verify=True)
    assert db.manifest['source'] == [str(src.resolve())]
    ref = fake_encode([torch.from_numpy(_pre()(c)) for c in clouds])
    np.testing.assert_allclose(db.global_descriptors, ref.global_desc.numpy(), atol=1e-6)
    for i in range(6):
        np.testing.assert_allclose(db.pose(i), poses[i], atol=1e-9)
        assert db.stamp(i) == stamps[i]
        assert torch.equal(db.levels(i)[2].xyz, ref.cloud(i)[2].xyz)


def test_bag_storages_build_identical_maps(tmp_path):
    clouds, poses, stamps = _session(seed=1)
    maps = []
    for storage in ('mcap', 'sqlite3'):
        bag = write_bag(tmp_path / storage, storage, clouds, stamps, poses, stamps)
        _build(bag, tmp_path / f'map_{storage}')
        maps.append(MapDatabase.open(tmp_path / f'map_{storage}'))
    a, b = maps
    assert len(a) == len(b) == 6
    for name in a.manifest['arrays']:
        np.testing.assert_array_equal(a.array(name), b.array(name))


def test_keyframe_spacing_and_append(tmp_path):
    clouds, poses, stamps = _session(step_m=2.0)
    src = write_folder_dataset(tmp_path / 'ds', clouds, poses, stamps)
    s = _build(src, tmp_path / 'map', _cfg(keyframe_spacing_m=3.9))
    assert s['entries'] == 3 and s['skipped_spacing'] == 3
    np.testing.assert_allclose(MapDatabase.open(tmp_path / 'map').poses[:, 0, 3], [0, 4, 8])
    with pytest.raises(MapDatabaseError, match='--overwrite'):
        _build(src, tmp_path / 'map')
    s = _build(src, tmp_path / 'map', append=True)
    assert s['entries'] == 6 and s['entries_total'] == 9
    assert len(MapDatabase.open(tmp_path / 'map', verify=True)) == 9


def test_bad_clouds_are_skipped_not_fatal(tmp_path):
    clouds, poses, stamps = _session(n=4)
    clouds[1] = np.full((50, 3), np.nan, np.float32)
    src = write_folder_dataset(tmp_path / 'ds', clouds, poses, stamps)
    s = _build(src, tmp_path / 'map')
    assert s['entries'] == 3 and s['skipped_preprocess'] == 1
    all_bad = write_folder_dataset(tmp_path / 'bad', clouds[1:2], poses[:1], stamps[:1])
    with pytest.raises(MapDatabaseError, match='no usable clouds'):
        _build(all_bad, tmp_path / 'map2')
    assert not (tmp_path / 'map2').exists()


def test_cli_build_map_and_info(tmp_path, capsys):
    from hotfloc_core.model.network import HOTFLoc, save_network

    weights = tmp_path / 'w.safetensors'
    save_network(HOTFLoc.from_config(HotflocConfig().model), weights)
    clouds, poses, stamps = _session(n=3, seed=4)
    src = write_folder_dataset(tmp_path / 'ds', clouds, poses, stamps)
    out = tmp_path / 'map'
    argv = ['build-map', str(src), '-o', str(out), '--weights', str(weights), '--no-progress']
    assert cli_main(argv) == 0
    assert cli_main(argv) == 1
    assert '--overwrite' in capsys.readouterr().err
    assert cli_main(['info', str(out), '--verify', '--weights', str(weights)]) == 0
    text = capsys.readouterr().out
    assert 'entries      3' in text and 'verified' in text
    feats = out / 'level0_feats.npy'
    raw = bytearray(feats.read_bytes())
    raw[-3] ^= 0xFF
    feats.write_bytes(bytes(raw))
    assert cli_main(['info', str(out)]) == 0
    assert cli_main(['info', str(out), '--verify']) == 1
    assert 'checksum mismatch in level0_feats.npy' in capsys.readouterr().err
    assert cli_main(['info', '--dump-config']) == 0
    assert 'preprocess:' in capsys.readouterr().out
