"""`hotfloc train` registration head stage (train.registration): head-only fine-tune."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from train_helpers import make_run, train_stopped_then_resumed

from hotfloc_core.config import HotflocConfig, model_config_from_dict
from hotfloc_core.errors import HotflocError
from hotfloc_core.model.network import HOTFLoc, load_network, read_metadata, save_network
from hotfloc_core.model.registration_finetune import random_pairs
from hotfloc_core.preprocess import Preprocessor
from hotfloc_core.train.datasets import SubmapSet
from hotfloc_ros.cli import main as cli_main

MODEL = {'backbone': {'channels': [8, 16, 8], 'num_heads': [2, 2, 2], 'num_blocks': [1, 1],
                      'patch_size': 8},
         'polar': {'rings': 16, 'sectors': 32, 'max_radius_m': 15.0, 'channels': [8, 16, 16],
                   'global_dim': 32, 'harmonics': 1},
         'local_context': {'hidden': 16, 'dim': 8}}


def _submaps(tmp_path, seed=40):
    pre = Preprocessor.from_config(HotflocConfig().preprocess)
    return SubmapSet.load([str(make_run(tmp_path / f'run{seed}', seed=seed))], pre,
                          str(tmp_path / 'cache'))


def test_random_pairs_are_cross_session_and_their_ground_truth_maps_query_onto_cand(tmp_path):
    data = _submaps(tmp_path)
    pairs = random_pairs(data, 5, 4.0, seed=1, shift_m=3.0)
    assert len(pairs) == 5
    again = random_pairs(data, 5, 4.0, seed=1, shift_m=3.0)
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(pairs, again))   # seeded
    for q, c, T in pairs:
        # the augmented query, moved by T, lands on the same world surface as the candidate:
        # most of its points have a candidate point within a voxel or two
        moved = q @ T[:3, :3].T + T[:3, 3]
        d = np.min(np.linalg.norm(moved[::20, None, :] - c[None, :, :], axis=2), axis=1)
        assert np.median(d) < 0.8
    with pytest.raises(HotflocError, match='no cross-session'):
        random_pairs(data, 2, 0.01, seed=1, shift_m=0.0)


def test_hotfloc_train_registration_stage_changes_the_head_only(tmp_path):
    """--max-minutes 0 exports nothing; --resume trains the head, keeps every other tensor
    and record of init_from, records the stage, and a second --resume reuses the result."""
    runs = [make_run(tmp_path / f'run{s}', seed=40 + s, n_per_session=8) for s in range(2)]
    torch.manual_seed(0)
    init = HOTFLoc.from_config(model_config_from_dict(MODEL))
    init_path = tmp_path / 'init.safetensors'
    save_network(init, init_path, {'polar_train': '{"steps": 1}', 'stray': 'dropped'})
    config = {
        'preprocess': {'crop_radius_m': 15.0, 'max_points': 2000},
        'model': MODEL,
        'train': {'data': [str(runs[0])], 'cache_dir': str(tmp_path / 'cache'),
                  'out_dir': str(tmp_path / 'out'), 'num_threads': 1,
                  'stage1': {'epochs': 0}, 'stage2': {'epochs': 0},
                  'registration': {'steps': 4, 'init_from': str(init_path), 'pairs': 3,
                                   'val_data': [str(runs[1])], 'val_pairs': 4}}}
    path, weights = train_stopped_then_resumed(tmp_path, config)
    net = load_network(weights)
    before, after = init.state_dict(), net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith('registration.') for k in changed)
    assert net.fingerprint() != init.fingerprint()      # the fingerprint covers the head
    meta = read_metadata(weights)
    assert meta['polar_train'] == '{"steps": 1}' and 'stray' not in meta
    record = json.loads(meta['registration_finetune'])
    assert record['steps'] == 4 and record['pairs'] == 3 and record['data'] == [str(runs[0])]
    assert len(record['loss_first_tenth']) == 2 and record['steps_per_s'] > 0
    assert 0 <= record['after']['reg_success_gt_pairs'] <= 1 and 'before' in record
    stamp = (tmp_path / 'out' / 'registration_final.safetensors').stat().st_mtime_ns
    assert cli_main(['train', str(path), '--resume', '--export', str(weights)]) == 0
    assert (tmp_path / 'out' / 'registration_final.safetensors').stat().st_mtime_ns == stamp
    assert HotflocConfig().train.registration.steps == 0   # the default tree runs no such stage


def test_registration_stage_trains_a_new_head_of_the_configured_shape(tmp_path):
    """train.registration.new_head: the start file's backbone and polar branch, a fresh head of
    model.registration's shape; the exported file loads with that shape."""
    run = make_run(tmp_path / 'run0', seed=40, n_per_session=8)
    torch.manual_seed(0)
    init = HOTFLoc.from_config(model_config_from_dict(MODEL))
    init_path = tmp_path / 'init.safetensors'
    save_network(init, init_path)
    small = {'hidden_dim': 16, 'num_heads': 2, 'blocks': ['self', 'cross'],
             'num_correspondences': 32}
    config = {
        'preprocess': {'crop_radius_m': 15.0, 'max_points': 2000},
        'model': {**MODEL, 'registration': small},
        'train': {'data': [str(run)], 'cache_dir': str(tmp_path / 'cache'),
                  'out_dir': str(tmp_path / 'out'), 'num_threads': 1,
                  'stage1': {'epochs': 0}, 'stage2': {'epochs': 0},
                  'registration': {'steps': 3, 'init_from': str(init_path), 'pairs': 3,
                                   'new_head': True}}}
    path, weights = train_stopped_then_resumed(tmp_path, config)
    net = load_network(weights)
    assert net.model_cfg.registration.hidden_dim == 16
    assert net.model_cfg.registration.blocks == ['self', 'cross']
    assert len(net.registration.transformer.layers) == 2
    before, after = init.state_dict(), net.state_dict()
    kept = [k for k in before if not k.startswith('registration.')]
    assert kept and all(torch.equal(before[k], after[k]) for k in kept)
    assert after['registration.transformer.in_proj.weight'].shape[0] == 16
