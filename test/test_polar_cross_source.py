"""Cross-source training of the polar descriptor: aerial tiles as positives of ground submaps."""

from __future__ import annotations

import math

import numpy as np
import torch
from test_polar import _forest, _polar_cfg, _polar_net, _yaw

from hotfloc_core.model.polar import polar_bev
from hotfloc_core.train.polar_data import BevSet, cross_session_split, cross_source_split
from hotfloc_core.train.polar_trainer import PolarTrainer

torch.set_num_threads(1)


def _aerial_view(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A toy ALS tile of a body-frame forest: the ground and, per 1 m column, only its top
    points (a canopy surface seen from above), thinned."""
    cells = np.floor(points[:, :2]).astype(np.int64)
    key = cells[:, 0] * 100_003 + cells[:, 1]
    order = np.lexsort((-points[:, 2], key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    top = points[order][first]
    ground = points[points[:, 2] < -1.6]
    out = np.concatenate([top, ground])
    return out[rng.random(len(out)) < 0.6]


def _toy_cross_set(n_worlds: int, seed: int) -> BevSet:
    """Worlds of 2 ground sessions along a line (a place every 8 m, session 1 offset 1 m, random
    yaw) and aerial tiles every 24 m along it (axis-aligned), all from one toy forest."""
    rng = np.random.default_rng(seed)
    bevs, poses, world, session, aerial = [], [], [], [], []
    for w in range(n_worlds):
        forest = _forest(100 * seed + w, n_trees=400, radius=80.0)
        places = [(s, -36.0 + 8.0 * k + s, False) for s in range(2) for k in range(10)]
        places += [(2, x, True) for x in (-36.0, -12.0, 12.0, 36.0)]
        for s, x, air in places:
            T = np.eye(4)
            T[0, 3] = x
            local = forest - T[:3, 3].astype(np.float32)
            if air:
                local = _aerial_view(local, rng)
            else:
                yaw = float(rng.uniform(-math.pi, math.pi))
                local = _yaw(local, yaw)
                T[:3, :3] = np.array([[math.cos(-yaw), -math.sin(-yaw), 0],
                                      [math.sin(-yaw), math.cos(-yaw), 0], [0, 0, 1]])
            bevs.append(polar_bev(torch.from_numpy(local), 16, 32, 30.0))
            poses.append(T)
            world.append(w)
            session.append(3 * w + s)
            aerial.append(air)
    return BevSet(torch.stack(bevs).half(), np.stack(poses), np.asarray(world),
                  np.asarray(session), np.asarray(aerial))


def _cross_cfg(tmp_path, steps: int, prob: float):
    cfg = _polar_cfg(tmp_path, steps)
    cfg.train.polar.cross_source_prob = prob
    cfg.train.polar.cross_positive_radius_m = 12.0
    cfg.train.polar.cross_negative_radius_m = 20.0
    return cfg


def test_splits_keep_aerial_tiles_out_of_the_ground_protocol():
    data = _toy_cross_set(2, 0)
    db, q = cross_session_split(data, 3.0)
    assert not data.is_aerial[db].any() and not data.is_aerial[q].any()
    assert len(db) == 20 and len(q) == 20
    tiles, queries = cross_source_split(data, 12.0)
    assert data.is_aerial[tiles].all() and len(tiles) == 8
    assert not data.is_aerial[queries].any()
    assert (data.distance(queries[:, None], tiles[None]).min(1) <= 12.0).all()


def test_pair_masks_separate_ground_and_cross_pairs(tmp_path):
    data = _toy_cross_set(2, 0)
    cfg = _cross_cfg(tmp_path, 1, 1.0)
    trainer = PolarTrainer(cfg, tmp_path, _polar_net(cfg), data, None)
    idx, _ = trainer.sample()
    anchors, positives = idx[0::2], idx[1::2]
    # probability 1: every anchor is a ground submap whose positive is a tile of its world
    assert not data.is_aerial[anchors].any() and data.is_aerial[positives].all()
    assert (data.distance(anchors, positives) <= 12.0).all()
    pos, neg, pos_x, neg_x = (m.numpy() for m in trainer.pair_masks(idx))
    air = data.is_aerial[idx]
    dist = data.distance(idx[:, None], idx[None, :])
    both_ground = ~air[:, None] & ~air[None, :]
    assert not (pos | neg)[~both_ground].any()
    assert not (pos_x | neg_x)[air[:, None] == air[None, :]].any()
    assert (pos_x == ((dist <= 12.0) & (air[:, None] != air[None, :]))).all()
    assert (neg_x == ((dist > 20.0) & (air[:, None] != air[None, :]))).all()
    assert not (pos & neg).any() and not (pos_x & neg_x).any()


def test_cross_source_training_lowers_the_cross_loss_and_keeps_ground_recall(tmp_path):
    train, val = _toy_cross_set(3, 0), _toy_cross_set(2, 1)
    cfg = _cross_cfg(tmp_path, 60, 0.5)
    trainer = PolarTrainer(cfg, tmp_path, _polar_net(cfg), train, val, cross_val=val)
    before = trainer.validate()
    rows = [trainer.train_step() for _ in range(60)]
    after = trainer.validate()
    cross = [r['loss_cross'] for r in rows]
    assert np.mean(cross[-10:]) < np.mean(cross[:10]) - 0.1
    assert after['cross_recall_at_1'] > before['cross_recall_at_1']
    assert after['val_recall_at_1'] >= before['val_recall_at_1']


def test_without_cross_source_the_batches_are_unchanged(tmp_path):
    """cross_source_prob 0 draws the same batches with or without tiles in the data."""
    with_tiles = _toy_cross_set(2, 0)
    ground = np.flatnonzero(~with_tiles.is_aerial)
    plain = BevSet(with_tiles.bev[ground], with_tiles.poses[ground], with_tiles.world[ground],
                   with_tiles.session[ground])
    cfg = _cross_cfg(tmp_path, 1, 0.0)
    a = PolarTrainer(cfg, tmp_path / 'a', _polar_net(cfg), with_tiles, None).sample()
    b = PolarTrainer(cfg, tmp_path / 'b', _polar_net(cfg), plain, None).sample()
    np.testing.assert_array_equal(ground[b[0]], a[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_init_polar_starts_from_the_init_files_polar_branch(tmp_path):
    from hotfloc_core.model.network import save_network
    from hotfloc_ros.commands.train import polar_start_network

    cfg = _cross_cfg(tmp_path, 1, 0.5)
    init = _polar_net(cfg, heads=True)
    path = tmp_path / 'init.safetensors'
    save_network(init, path)
    cfg.train.polar.init_from = str(path)
    cfg.train.seed = 99                     # another draw than the one that made ``init``
    fresh = polar_start_network(cfg).state_dict()
    cfg.train.polar.init_polar = True
    kept = polar_start_network(cfg).state_dict()
    own = init.state_dict()
    polar_keys = [k for k in own if k.startswith('polar.') and own[k].is_floating_point()]
    assert polar_keys and all(torch.equal(kept[k], own[k]) for k in polar_keys)
    assert not all(torch.equal(fresh[k], own[k]) for k in polar_keys)
