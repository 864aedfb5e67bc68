"""Polar BEV branch: binning, yaw invariance by construction, the contrastive stage."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hotfloc_core.config import HotflocConfig, ModelConfig
from hotfloc_core.model.network import HOTFLoc, load_network, read_metadata, save_network
from hotfloc_core.model.polar import BEV_CHANNELS, PolarDescriptor, polar_bev
from hotfloc_core.train.polar_data import BevSet, cross_session_split
from hotfloc_core.train.polar_trainer import PolarTrainer, contrastive_loss

torch.set_num_threads(1)


def _forest(seed: int, n_trees: int = 60, radius: float = 28.0) -> np.ndarray:
    """A body-frame toy forest: ground plane + vertical trunks of random heights (metres)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-radius, radius, (4000, 2)), rng.normal(-1.8, 0.05, 4000)]
    trees = []
    for _ in range(n_trees):
        x, y = rng.uniform(-radius, radius, 2)
        h = rng.uniform(3, 18)
        z = rng.uniform(-1.8, h, 120)
        trees.append(np.c_[x + rng.normal(0, 0.1, 120), y + rng.normal(0, 0.1, 120), z])
    return np.concatenate([ground] + trees).astype(np.float32)


def _yaw(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return (points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32).T)


def test_bev_bins_a_known_point():
    # one point at r = 10 m, azimuth +90 deg: ring 10 * 32 / 30 = 10, sector (pi/2 + pi) / (2 pi)
    # * 64 = 48; the occupancy channel (last) is 1 there and 0 elsewhere
    bev = polar_bev(torch.tensor([[0.0, 10.0, 0.5]]), 32, 64, 30.0)
    assert bev.shape == (BEV_CHANNELS, 32, 64)
    occ = bev[-1]
    assert occ[10, 48] == 1 and occ.sum() == 1
    assert bev[0, 10, 48] == pytest.approx(math.log(2.0))
    # points beyond max_radius_m and non-finite points are dropped
    empty = polar_bev(torch.tensor([[40.0, 0.0, 0.0], [float('nan'), 1.0, 0.0]]), 32, 64, 30.0)
    assert float(empty.abs().sum()) == 0.0


def test_bev_yaw_of_one_sector_is_a_circular_shift():
    pts = _forest(0)
    S = 64
    # rotate by exactly one sector: content moves one sector up (mod S); bins near sector
    # boundaries may flip, so compare the occupancy of all but a few bins
    a = polar_bev(torch.from_numpy(pts), 32, S, 30.0)
    b = polar_bev(torch.from_numpy(_yaw(pts, 2 * math.pi / S)), 32, S, 30.0)
    agree = (torch.roll(a, 1, -1)[-1] == b[-1]).float().mean()
    assert agree > 0.97
    assert (a[-1] == b[-1]).float().mean() < agree     # it really moved


def test_descriptor_is_exactly_invariant_to_stride_multiple_shifts():
    torch.manual_seed(0)
    net = PolarDescriptor(32, 64, 30.0, (8, 16, 32, 32), 2, 64).eval()
    bev = polar_bev(torch.from_numpy(_forest(1)), 32, 64, 30.0)[None]
    with torch.no_grad():
        d = net.forward_bev(bev)
        for shift in (8, 24, 40):            # multiples of 2^(stages - 1) = 8 sectors
            torch.testing.assert_close(net.forward_bev(torch.roll(bev, shift, -1)), d,
                                       atol=1e-5, rtol=0)
    assert d.shape == (1, 64)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(1))


def test_shipped_descriptor_recognises_a_rotated_place_among_others():
    """The shipped polar weights: any yaw of a place is still nearest to that place."""
    net = load_network()
    assert net.polar is not None, 'the shipped model makes its descriptor with the polar branch'
    places = [torch.from_numpy(_forest(s)) for s in range(6)]
    rng = np.random.default_rng(3)
    turned = [torch.from_numpy(_yaw(p.numpy(), float(rng.uniform(-math.pi, math.pi))))
              for p in places]
    with torch.no_grad():
        db = net.polar(places)
        q = net.polar(turned)
    sim = q @ db.T
    assert (sim.argmax(1) == torch.arange(6)).all()
    assert float(sim.diagonal().min()) > 0.9


def test_contrastive_loss_prefers_close_positives():
    g = torch.Generator().manual_seed(0)
    desc = torch.nn.functional.normalize(torch.randn(6, 8, generator=g), dim=1)
    pos = torch.zeros(6, 6, dtype=torch.bool)
    pos[0, 1] = pos[1, 0] = True
    neg = ~torch.eye(6, dtype=torch.bool) & ~pos
    loss = contrastive_loss(desc, pos, neg, 0.1)
    # by hand: -log(e^{s01/t} / (e^{s01/t} + sum_n e^{s0n/t})), averaged over (0,1) and (1,0)
    s = desc @ desc.T / 0.1
    by_hand = []
    for i, p in ((0, 1), (1, 0)):
        n = neg[i]
        by_hand.append(-(s[i, p] - torch.logsumexp(torch.cat([s[i, p:p + 1], s[i][n]]), 0)))
    torch.testing.assert_close(loss, torch.stack(by_hand).mean())
    closer = desc.clone()
    closer[1] = desc[0]
    assert contrastive_loss(closer, pos, neg, 0.1) < loss


def _toy_bevset(n_worlds: int, seed: int) -> BevSet:
    """Worlds of 2 sessions along a line (a place every 4 m; session 1 offset 1 m), BEVs from
    toy forests cropped around each place."""
    rng = np.random.default_rng(seed)
    bevs, poses, world, session = [], [], [], []
    for w in range(n_worlds):
        forest = _forest(100 * seed + w, n_trees=400, radius=80.0)
        for s in range(2):
            for k in range(10):
                T = np.eye(4)
                T[:3, 3] = [-36.0 + 8.0 * k + s, 0.0, 0.0]
                yaw = float(rng.uniform(-math.pi, math.pi))
                local = _yaw(forest - T[:3, 3].astype(np.float32), yaw)
                T[:3, :3] = np.array([[math.cos(-yaw), -math.sin(-yaw), 0],
                                      [math.sin(-yaw), math.cos(-yaw), 0], [0, 0, 1]])
                bevs.append(polar_bev(torch.from_numpy(local), 16, 32, 30.0))
                poses.append(T)
                world.append(w)
                session.append(2 * w + s)
    return BevSet(torch.stack(bevs).half(), np.stack(poses), np.asarray(world),
                  np.asarray(session))


def _polar_cfg(tmp_path, steps: int) -> HotflocConfig:
    cfg = HotflocConfig()
    cfg.model.polar.rings, cfg.model.polar.sectors = 16, 32
    cfg.model.polar.channels = [8, 16, 16]
    cfg.model.polar.global_dim = 32
    cfg.model.polar.harmonics = 1
    cfg.train.polar.steps = steps
    cfg.train.polar.worlds_per_batch = 2
    cfg.train.polar.anchors_per_world = 6
    cfg.train.polar.warmup_steps = 2
    cfg.train.polar.val_every = 1000
    cfg.train.polar.train_val_worlds = 0
    cfg.train.seed = 5
    cfg.train.out_dir = str(tmp_path)
    return cfg


def _polar_net(cfg, heads: bool = False) -> HOTFLoc:
    cfg.model.backbone.channels = [8, 16, 8]
    cfg.model.backbone.num_heads = [2, 2, 2]
    cfg.model.backbone.num_blocks = [1, 1]
    cfg.model.backbone.patch_size = 8
    torch.manual_seed(0)
    return HOTFLoc.from_config(cfg.model, heads=heads)


def test_polar_stage_learns_and_resumes_exactly(tmp_path):
    train, val = _toy_bevset(3, 0), _toy_bevset(2, 1)
    db, q = cross_session_split(val, 3.0)
    assert len(db) == 20 and len(q) == 20
    cfg = _polar_cfg(tmp_path / 'a', 40)
    trainer = PolarTrainer(cfg, tmp_path / 'a', _polar_net(cfg), train, val)
    before = trainer.validate()
    losses = [trainer.train_step()['loss'] for _ in range(40)]
    after = trainer.validate()
    assert np.mean(losses[-8:]) < np.mean(losses[:8]) - 0.1
    assert after['val_recall_at_1'] >= before['val_recall_at_1']
    # resume: a checkpoint after 5 steps continues with the identical next step
    cfg_b = _polar_cfg(tmp_path / 'b', 40)
    first = PolarTrainer(cfg_b, tmp_path / 'b', _polar_net(cfg_b), train, val)
    for _ in range(5):
        first.train_step()
    first.save()
    expected = first.train_step()['loss']
    again = PolarTrainer(cfg_b, tmp_path / 'b', _polar_net(cfg_b), train, val)
    assert again.resume() and again.step == 5
    assert again.train_step()['loss'] == pytest.approx(expected, rel=1e-6)


def test_weights_from_before_the_polar_branch_load_as_pooling_models(tmp_path):
    cfg = ModelConfig()
    cfg.polar.enabled = False
    cfg.backbone.channels = [8, 16, 8]
    cfg.backbone.num_heads = [2, 2, 2]
    cfg.backbone.num_blocks = [1, 1]
    cfg.backbone.patch_size = 8
    cfg.pooling.mixer_depth = 1
    torch.manual_seed(0)
    net = HOTFLoc.from_config(cfg, heads=False)
    path = tmp_path / 'old.safetensors'
    save_network(net, path)
    # rewrite the metadata as an older release wrote it: no 'polar' section
    from safetensors.torch import load_file, save_file
    meta = read_metadata(path)
    stored = __import__('json').loads(meta['model_config'])
    del stored['polar']
    meta['model_config'] = __import__('json').dumps(stored)
    save_file(load_file(str(path)), str(path), metadata=meta)
    back = load_network(path, heads=False)
    assert back.polar is None and back.pooling is not None
    assert back.fingerprint() == net.fingerprint() == meta['fingerprint']


def test_map_stores_polar_maps_and_append_keeps_them(tmp_path):
    from map_fakes import FINGERPRINT, LEVEL_DIMS, fake_encode, random_cloud

    from hotfloc_core.database import MapDatabase
    from hotfloc_core.database_writer import MapDatabaseWriter
    from hotfloc_core.errors import MapDatabaseError

    rng = np.random.default_rng(0)
    maps = rng.random((5, 4, 8, 16)).astype(np.float32)
    path = tmp_path / 'map'

    def add(writer, k):
        enc = fake_encode([torch.from_numpy(random_cloud(rng))])
        writer.add(enc.cloud(0), enc.global_desc[0], np.eye(4), k, maps[k])

    with MapDatabaseWriter(path, FINGERPRINT, LEVEL_DIMS, 'test') as w:
        for k in range(3):
            add(w, k)
    with MapDatabaseWriter(path, FINGERPRINT, LEVEL_DIMS, 'more', append=True) as w:
        for k in range(3, 5):
            add(w, k)
        enc = fake_encode([torch.from_numpy(random_cloud(rng))])
        with pytest.raises(MapDatabaseError, match='polar map'):
            w.add(enc.cloud(0), enc.global_desc[0], np.eye(4), 9, None)
    with MapDatabase.open(path, verify=True) as db:
        assert db.polar_map_shape == (4, 8, 16) and len(db) == 5
        np.testing.assert_allclose(db.polar_maps([4, 0]), maps[[4, 0]], atol=1e-3)
    # a map without polar maps says so instead of inventing them
    with MapDatabaseWriter(tmp_path / 'plain', FINGERPRINT, LEVEL_DIMS, 'test') as w:
        enc = fake_encode([torch.from_numpy(random_cloud(rng))])
        w.add(enc.cloud(0), enc.global_desc[0], np.eye(4), 0)
    with MapDatabase.open(tmp_path / 'plain') as db:
        assert db.polar_maps([0]) is None


def test_polar_reranker_puts_the_turned_place_first():
    from hotfloc_core.errors import ModelError
    from hotfloc_core.rerank import make_reranker
    from hotfloc_core.rerank.polar import PolarMaps

    torch.manual_seed(0)
    net = PolarDescriptor(32, 64, 30.0, (8, 16, 32), 1, 32, align_stages=2).eval()
    places = [polar_bev(torch.from_numpy(_forest(s)), 32, 64, 30.0) for s in range(5)]
    with torch.no_grad():
        maps, _ = net.maps_and_descriptors(torch.stack(places))
    query = torch.roll(maps[3], 11, -1)            # place 3 seen with another heading
    shell = type('Net', (), {'polar': net})()
    rr = make_reranker('polar', shell, HotflocConfig())
    order, scores = rr.rerank([], [[]] * 5, np.linspace(1, 0.5, 5), polar=PolarMaps(query, maps))
    assert order[0] == 3 and scores[3] == pytest.approx(1.0, abs=1e-5)
    assert np.all(scores[[0, 1, 2, 4]] < scores[3] - 0.05)
    with pytest.raises(ModelError, match='polar'):
        rr.rerank([], [[]] * 5, np.ones(5))
    with pytest.raises(ModelError, match='polar branch'):
        make_reranker('polar', type('Net', (), {'polar': None})(), HotflocConfig())


def test_fusion_fit_learns_which_score_to_trust():
    """Lists where only the polar similarity marks the true candidate: the fitted fusion
    ranks by it (the initial one does already) and never below the best single score."""
    from hotfloc_core.model.msgv import PolarFusion
    from hotfloc_core.train.fusion import FusionLists, fit_fusion, recall_at_1

    rng = np.random.default_rng(0)
    q, k = 200, 10
    labels = np.zeros((q, k), bool)
    labels[np.arange(q), rng.integers(0, k, q)] = True
    polar = rng.uniform(0.5, 0.8, (q, k)) + 0.15 * labels      # informative
    msgv = rng.normal(0, 3, (q, k))                             # noise
    retrieval = rng.uniform(0.6, 0.9, (q, k)) + 0.02 * labels  # weakly informative
    feats = torch.from_numpy(np.stack([msgv, polar, retrieval], -1)).float()
    lists = FusionLists(feats, torch.from_numpy(labels))
    fusion = PolarFusion()
    out = fit_fusion(fusion, lists)
    assert out['recall_at_1_fused'] >= out['recall_at_1_polar_alone'] - 0.01
    assert out['recall_at_1_polar_alone'] > out['recall_at_1_msgv_alone'] + 0.3
    w = fusion.linear.weight.detach()[0]
    assert abs(float(w[0])) < 0.2 * float(w[1])                # noise weighted down
    with torch.no_grad():
        assert recall_at_1(fusion.linear(feats)[..., 0], lists.labels) == \
            pytest.approx(out['recall_at_1_fused'])


def _polar_stage_setup(tmp_path):
    """(init network saved to tmp_path/init.safetensors, `hotfloc train` config dict of a tiny
    polar stage that starts from it)."""
    from train_helpers import make_run

    runs = [make_run(tmp_path / f'run{s}', seed=30 + s, n_per_session=10) for s in range(3)]
    cfg = _polar_cfg(tmp_path, 0)
    cfg.model.polar.max_radius_m = 15.0
    init = _polar_net(cfg, heads=True)
    init_path = tmp_path / 'init.safetensors'
    save_network(init, init_path)
    config = {
        'preprocess': {'crop_radius_m': 15.0, 'max_points': 2000},
        'model': {'backbone': {'channels': [8, 16, 8], 'num_heads': [2, 2, 2],
                               'num_blocks': [1, 1], 'patch_size': 8},
                  'polar': {'rings': 16, 'sectors': 32, 'max_radius_m': 15.0,
                            'channels': [8, 16, 16], 'global_dim': 32, 'harmonics': 1}},
        'train': {'data': [str(runs[0]), str(runs[1])], 'val_data': [str(runs[0])],
                  'cache_dir': str(tmp_path / 'cache'), 'out_dir': str(tmp_path / 'out'),
                  'num_threads': 1, 'seed': 3, 'stage1': {'epochs': 0},
                  'stage2': {'epochs': 0},
                  'polar': {'steps': 6, 'init_from': str(init_path), 'worlds_per_batch': 2,
                            'anchors_per_world': 4, 'val_every': 3, 'train_val_worlds': 1,
                            'fusion_data': [str(runs[2])], 'fusion_top_k': 5}}}
    return init, config


def test_hotfloc_train_polar_stage_end_to_end(tmp_path):
    """`hotfloc train` with train.polar: stops on --max-minutes with a checkpoint, --resume
    finishes, the fusion is fitted on its own worlds and the export is a loadable model whose
    backbone is init_from's and whose polar branch and fusion were trained."""
    import yaml

    from hotfloc_ros.cli import main as cli_main

    init, config = _polar_stage_setup(tmp_path)
    path = tmp_path / 'cfg.yaml'
    path.write_text(yaml.safe_dump(config))
    weights = tmp_path / 'w.safetensors'
    assert cli_main(['train', str(path), '--max-minutes', '0']) == 0   # builds caches only
    assert not weights.exists()
    assert cli_main(['train', str(path), '--resume', '--export', str(weights)]) == 0
    net = load_network(weights)
    assert net.polar is not None and net.msgv.fusion is not None
    meta = read_metadata(weights)
    assert meta['stage'] == 'polar' and meta['global_step'] == '6'
    assert __import__('json').loads(meta['polar_fusion'])['lists'] > 0
    init_state, state = init.state_dict(), net.state_dict()
    assert all(torch.equal(init_state[k], state[k]) for k in init_state
               if k.startswith('backbone.'))
    assert not torch.equal(init_state['polar.head.weight'], state['polar.head.weight'])
    log = (tmp_path / 'out' / 'polar_log.csv').read_text().splitlines()
    assert len(log) == 7 and 'samples_per_s' in log[0]
    # stopped after the last step but before the fusion fit and export (or its final file
    # removed): --resume runs no step, refits the fusion and exports the same polar branch
    (tmp_path / 'out' / 'polar_final.safetensors').unlink()
    weights.unlink()
    assert cli_main(['train', str(path), '--resume', '--max-minutes', '0', '--export',
                     str(weights)]) == 0       # not finished yet: nothing to export
    assert not weights.exists()
    assert cli_main(['train', str(path), '--resume', '--export', str(weights)]) == 0
    again = load_network(weights).state_dict()
    assert all(torch.equal(state[k], again[k]) for k in state if k.startswith('polar.'))
    assert len((tmp_path / 'out' / 'polar_log.csv').read_text().splitlines()) == 7


def test_hotfloc_train_polar_then_local_context_keeps_both_records(tmp_path):
    """The release recipe's shape: the polar stage, then the local context stage on its
    network; the export has both trained parts and keeps the polar stage's records."""
    import json

    import yaml

    from hotfloc_ros.cli import main as cli_main

    init, config = _polar_stage_setup(tmp_path)
    config['model']['local_context'] = {'hidden': 16, 'dim': 8}
    config['train']['local_context'] = {'steps': 3, 'pairs': 2, 'val_every': 3,
                                        'val_top_k': 4}
    path = tmp_path / 'cfg.yaml'
    path.write_text(yaml.safe_dump(config))
    weights = tmp_path / 'w.safetensors'
    assert cli_main(['train', str(path), '--export', str(weights)]) == 0
    net = load_network(weights)
    assert net.local_context is not None and net.msgv.fusion is not None
    meta = read_metadata(weights)
    polar = read_metadata(tmp_path / 'out' / 'polar_final.safetensors')
    for key in ('polar_train', 'polar_fusion', 'stage', 'global_step'):
        assert meta[key] == polar[key], key
    assert json.loads(meta['local_context_train'])['val']['step'] == 3
    assert net.fingerprint() == load_network(tmp_path / 'out' /
                                             'polar_final.safetensors').fingerprint()


def test_msgv_without_geometry_fuses_polar_and_retrieval_only():
    """msgv.geometry false: MSGV's logit is never computed and the fused score is the fusion
    of the polar similarity and the retrieval score; true: the logit enters with its weight."""
    from hotfloc_core.model.msgv import MSGV
    from hotfloc_core.rerank import make_reranker
    from hotfloc_core.rerank.polar import PolarMaps
    from hotfloc_core.types import LevelFeatures

    torch.manual_seed(0)
    net = PolarDescriptor(32, 64, 30.0, (8, 16, 32), 1, 32, align_stages=2).eval()
    places = [polar_bev(torch.from_numpy(_forest(s)), 32, 64, 30.0) for s in range(4)]
    with torch.no_grad():
        maps, _ = net.maps_and_descriptors(torch.stack(places))
    msgv = MSGV([8], [8], [2.0], feat_dim=8, polar_fusion=True).eval()
    with torch.no_grad():
        msgv.fusion.linear.weight.copy_(torch.tensor([[5.0, 10.0, 2.0]]))
    calls = []
    real_logits = msgv.logits
    msgv.logits = lambda q, c: calls.append(len(c)) or real_logits(q, c)
    gen = torch.Generator().manual_seed(1)
    level = lambda: [LevelFeatures(torch.rand(16, 3, generator=gen) * 20,  # noqa: E731
                                   torch.randn(16, 8, generator=gen),
                                   torch.full((16,), -1, dtype=torch.long),
                                   torch.zeros(16, dtype=torch.long))]
    query, cands = level(), [level() for _ in range(4)]
    retrieval = np.array([0.9, 0.8, 0.7, 0.6])
    polar = PolarMaps(torch.roll(maps[2], 5, -1), maps)
    shell = type('Net', (), {'msgv': msgv, 'polar': net})()
    cfg = HotflocConfig()
    assert cfg.msgv.geometry is False
    order, probs = make_reranker('msgv', shell, cfg).rerank(query, cands, retrieval, polar=polar)
    assert calls == [] and order[0] == 2
    from hotfloc_core.model.polar import aligned_similarity
    sim, _ = aligned_similarity(polar.query, polar.candidates)
    with torch.no_grad():
        expected = torch.sigmoid(10.0 * sim + 2.0 * torch.tensor(retrieval).float()
                                 + msgv.fusion.linear.bias).numpy()
    np.testing.assert_allclose(probs, expected, rtol=1e-5)
    cfg.msgv.geometry = True
    _, with_logit = make_reranker('msgv', shell, cfg).rerank(query, cands, retrieval,
                                                             polar=polar)
    assert calls == [4]
    with torch.no_grad():
        logit = real_logits(query, cands).numpy()
    np.testing.assert_allclose(np.log(with_logit / (1 - with_logit)) -
                               np.log(probs / (1 - probs)), 5.0 * logit, rtol=1e-3, atol=1e-4)
