"""Local context features (SpectralGV's keypoints): yaw invariance by construction, the loss,
the stage learning to match keypoints, SGV on them putting the true place first."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from hotfloc_core.config import (
    HotflocConfig,
    ModelConfig,
    TrainLocalContextConfig,
    model_config_from_dict,
)
from hotfloc_core.errors import ModelError
from hotfloc_core.model.local_context import LocalContext, context_inputs, input_dim
from hotfloc_core.model.network import (
    HOTFLoc,
    default_weights_path,
    load_network,
    read_metadata,
    save_network,
)
from hotfloc_core.rerank import make_reranker
from hotfloc_core.rerank.sgv import SGVReranker
from hotfloc_core.train.local_context_trainer import (
    KeypointSet,
    LocalContextTrainer,
    keypoint_loss,
)
from hotfloc_core.types import LevelFeatures

torch.set_num_threads(1)


def _trunks(rng: np.random.Generator, n: int = 70, extent: float = 40.0) -> np.ndarray:
    """(N, 3) float32 world-frame centroids: a wavy ground grid + trunk columns (metres)."""
    g = np.stack(np.meshgrid(np.arange(-extent, extent, 2.0), np.arange(-extent, extent, 2.0)),
                 -1).reshape(-1, 2)
    ground = np.c_[g, 0.3 * np.sin(g[:, 0] / 7) + 0.2 * np.cos(g[:, 1] / 5)]
    cols = []
    for x, y in rng.uniform(-extent, extent, (n, 2)):
        h = rng.uniform(4, 16)
        cols.append(np.c_[np.full(int(h / 2), x), np.full(int(h / 2), y),
                          np.arange(0, h, 2.0)[:int(h / 2)]])
    return np.concatenate([ground] + cols).astype(np.float32)


def _view(world: np.ndarray, x: float, y: float, yaw: float, rng, radius: float = 28.0,
          jitter: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame crop of ``world`` seen from (x, y) with heading ``yaw``; T_world_body."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    near = world[np.hypot(world[:, 0] - x, world[:, 1] - y) < radius]
    near = near[rng.random(len(near)) > 0.1]
    body = (near - [x, y, 0]) @ R + rng.normal(0, jitter, near.shape)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [x, y, 0]
    return body.astype(np.float32), T


def _levels(ctx: np.ndarray, kp: np.ndarray) -> list[LevelFeatures]:
    """Two levels (level 0 = context centroids, level 1 = keypoints), zero features."""
    def lv(x):
        t = torch.from_numpy(x)
        return LevelFeatures(t, torch.zeros(len(t), 4), torch.full((len(t),), -1),
                             torch.zeros(len(t), dtype=torch.int64))
    return [lv(ctx), lv(kp)]


def _keypoints(body: np.ndarray, rng) -> np.ndarray:
    return body[rng.choice(len(body), min(300, len(body)), replace=False)]


def test_inputs_are_invariant_to_a_yaw_of_the_cloud():
    rng = np.random.default_rng(0)
    body, _ = _view(_trunks(rng), 0.0, 0.0, 0.0, rng)
    kp = torch.from_numpy(_keypoints(body, rng))
    ctx = torch.from_numpy(body)
    edges = torch.tensor([-2.0, 0.5, 3.0, 8.0])
    x = context_inputs(kp, ctx, 12.0, 6, edges, 3)
    assert x.shape == (len(kp), input_dim(6, 5, 3))
    c, s = math.cos(1.1), math.sin(1.1)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    y = context_inputs(kp @ R.T, ctx @ R.T, 12.0, 6, edges, 3)
    # equal up to float rounding of points that sit on a ring edge
    close = torch.isclose(x, y, atol=1e-4).float().mean()
    assert close > 0.995, float(close)
    # and not a constant: the features tell keypoints apart
    assert x.std(0).mean() > 0.05
    assert torch.isfinite(x).all()


def test_inputs_of_a_keypoint_on_a_context_point_are_finite():
    ctx = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 1.0], [0.0, 5.0, 2.0]])
    x = context_inputs(ctx, ctx, 12.0, 4, torch.tensor([0.0]), 3)
    assert torch.isfinite(x).all()
    assert context_inputs(ctx[:0], ctx, 12.0, 4, torch.tensor([0.0]), 3).shape == (0, 4 * 2 * 4
                                                                                    + 2 * 3 * 3)


def test_keypoint_loss_prefers_matching_features_and_has_finite_gradients():
    gen = torch.Generator().manual_seed(0)
    f = torch.nn.functional.normalize(torch.randn(40, 8, generator=gen), dim=1)
    d = torch.cdist(torch.arange(40.0)[:, None], torch.arange(40.0)[:, None]) * 2
    d[:, -1] = 1.0      # every row also has a second positive: rows with no negative exist
    d[0] = 0.5          # row 0: all positives, no negative (excluded, must not give NaN)
    good, n = keypoint_loss(f, f, d, 1.5, 4.0, 0.1)
    bad, _ = keypoint_loss(f, f[torch.randperm(40, generator=gen)], d, 1.5, 4.0, 0.1)
    assert n > 0 and good < bad
    w = f.clone().requires_grad_(True)
    keypoint_loss(w, w, d, 1.5, 4.0, 0.1)[0].backward()
    assert torch.isfinite(w.grad).all()


def _keypoint_world(seed: int, views: int = 12):
    """A KeypointSet of one world: two sessions of views along a line, random headings."""
    rng = np.random.default_rng(seed)
    world = _trunks(rng)
    head = LocalContext(radius_m=10.0, rings=5, band_edges_m=(0.5, 3.0, 8.0), harmonics=2,
                        hidden=32, dim=16)
    kps, inputs, poses, session = [], [], [], []
    for s in range(2):
        for i in range(views):
            body, T = _view(world, -12 + 2.0 * i, 0.8 * s, rng.uniform(-np.pi, np.pi), rng)
            kp = _keypoints(body, rng)
            kps.append(kp)
            inputs.append(head.inputs(torch.from_numpy(kp), torch.from_numpy(body)).half())
            poses.append(T)
            session.append(s)
    n = len(kps)
    return head, KeypointSet(kps, inputs, np.stack(poses), np.zeros(n, np.int64),
                             np.asarray(session))


class _Net:
    def __init__(self, head):
        self.local_context = head


def test_stage_learns_to_match_keypoints_and_resumes(tmp_path):
    torch.manual_seed(0)
    head, data = _keypoint_world(1)
    cfg = TrainLocalContextConfig(steps=60, pairs=4, lr=3e-3, anchor_keypoints=128)
    trainer = LocalContextTrainer(cfg, tmp_path, _Net(head), data, seed=2,
                                  checkpoint_every_s=1e9)
    trainer.run()
    rows = [line.split(',') for line in
            (tmp_path / 'local_context_log.csv').read_text().splitlines()]
    col = rows[0].index('match_accuracy')
    acc = [float(r[col]) for r in rows[1:]]
    assert len(acc) == 60 and 'pairs_per_s' in rows[0]
    assert np.mean(acc[-10:]) > np.mean(acc[:5]) + 0.15, (acc[:5], acc[-10:])
    # resume: a new trainer continues from the checkpoint at step 60
    cfg2 = TrainLocalContextConfig(steps=62, pairs=4, lr=3e-3, anchor_keypoints=128)
    again = LocalContextTrainer(cfg2, tmp_path, _Net(head), data, seed=2,
                                checkpoint_every_s=1e9)
    again.run(resume=True)
    assert again.step == 62


def test_sgv_on_trained_local_context_ranks_the_true_place_first(tmp_path):
    torch.manual_seed(0)
    head, data = _keypoint_world(3, views=10)
    LocalContextTrainer(TrainLocalContextConfig(steps=80, pairs=4, lr=3e-3), tmp_path,
                        _Net(head), data, seed=4, checkpoint_every_s=1e9).run()
    head.eval()
    rng = np.random.default_rng(9)
    world = _trunks(np.random.default_rng(3))
    q_body, _ = _view(world, 0.0, 0.5, 2.0, rng)
    cands = []
    for x in (-30.0, 30.0, 0.6, 20.0, -20.0):     # the true place is the third
        body, _ = _view(world, x, 0.0, rng.uniform(-np.pi, np.pi), rng)
        cands.append(_levels(body, _keypoints(body, rng)))
    sgv = SGVReranker(level=1, d_thresh_m=1.5, max_points=300, local_context=head)
    order, scores = sgv.rerank(_levels(q_body, _keypoints(q_body, rng)), cands,
                               np.linspace(0.9, 0.5, 5))
    assert order[0] == 2, scores
    # memoised candidate features: the same scores the second time
    assert np.allclose(sgv.rerank(_levels(q_body, _keypoints(q_body, rng)), cands,
                                  np.linspace(0.9, 0.5, 5))[1][2], scores[2], atol=0.05)


def test_make_reranker_picks_the_features():
    cfg = HotflocConfig()
    net = HOTFLoc.from_config(ModelConfig())
    assert make_reranker('sgv', net, cfg).local_context is net.local_context
    cfg.sgv.features = 'octree'
    assert make_reranker('sgv', net, cfg).local_context is None
    cfg.sgv.features = 'local_context'
    net.local_context = None
    with pytest.raises(ModelError, match='no local context head'):
        make_reranker('sgv', net, cfg)


def test_the_head_is_outside_the_fingerprint_and_old_weights_load_without_it(tmp_path):
    """Maps do not depend on the head (SGV computes it from stored centroids), so neither its
    presence nor its values change the fingerprint; weights saved before it load without it."""
    torch.manual_seed(0)
    net = HOTFLoc.from_config(ModelConfig())
    fp = net.fingerprint()
    with torch.no_grad():
        net.local_context.mlp[0].weight.add_(1.0)
    assert net.fingerprint() == fp
    state = {k: v for k, v in net.state_dict().items() if not k.startswith('local_context.')}
    mc = ModelConfig()
    mc.local_context.enabled = False
    old = HOTFLoc.from_config(mc)
    old.load_state_dict(state)
    assert old.local_context is None and old.fingerprint() == fp
    with torch.no_grad():       # a tensor a map depends on does change it
        old.polar.head.weight.add_(1e-3)
    assert old.fingerprint() != fp
    save_network(old, tmp_path / 'w.safetensors')
    loaded = load_network(tmp_path / 'w.safetensors')
    assert loaded.local_context is None and loaded.fingerprint() == old.fingerprint()


def test_shipped_weights_have_a_trained_head():
    net = load_network()
    assert net.local_context is not None
    record = json.loads(read_metadata(default_weights_path())['local_context_train'])
    assert record['steps'] == record['val']['step'] > 0
    # on the validation split SGV with these features (offset prior on) re-ranks within a few
    # points of retrieval (0.09 on the octree features), better than the paper's score
    val = record['val']
    assert val['sgv_recall_at_1'] > val['list_recall_at_1'] - 0.05
    assert val['sgv_recall_at_1'] > val['sgv_paper_recall_at_1'] + 0.05


def test_hotfloc_train_local_context_stage_end_to_end(tmp_path):
    """`hotfloc train` with only train.local_context: --max-minutes 0 stops before a step,
    --resume finishes and --export writes a loadable model whose head was trained, whose other
    tensors and fingerprint are init_from's, and whose metadata records the stage."""
    from train_helpers import make_run, train_stopped_then_resumed

    runs = [make_run(tmp_path / f'run{s}', seed=40 + s, n_per_session=8) for s in range(2)]
    model = {'backbone': {'channels': [8, 16, 8], 'num_heads': [2, 2, 2], 'num_blocks': [1, 1],
                          'patch_size': 8},
             'polar': {'rings': 16, 'sectors': 32, 'max_radius_m': 15.0,
                       'channels': [8, 16, 16], 'global_dim': 32, 'harmonics': 1},
             'local_context': {'hidden': 16, 'dim': 8}}
    cfg = HotflocConfig()
    torch.manual_seed(0)
    mc = model_config_from_dict(model)
    mc.local_context.enabled = False
    init = HOTFLoc.from_config(mc)
    init_path = tmp_path / 'init.safetensors'
    save_network(init, init_path, {'polar_train': '{"steps": 1}'})
    config = {
        'preprocess': {'crop_radius_m': 15.0, 'max_points': 2000},
        'model': model,
        'train': {'data': [str(runs[0])], 'val_data': [str(runs[1])],
                  'cache_dir': str(tmp_path / 'cache'), 'out_dir': str(tmp_path / 'out'),
                  'num_threads': 1, 'seed': 3, 'stage1': {'epochs': 0}, 'stage2': {'epochs': 0},
                  'local_context': {'steps': 6, 'init_from': str(init_path), 'pairs': 2,
                                    'val_every': 3, 'val_top_k': 4}}}
    _, weights = train_stopped_then_resumed(tmp_path, config)
    net = load_network(weights)
    assert net.local_context is not None and net.fingerprint() == init.fingerprint()
    meta = read_metadata(weights)
    assert meta['polar_train'] == '{"steps": 1}'
    record = json.loads(meta['local_context_train'])
    assert record['seed'] == 3 and record['val']['step'] == 6
    assert 0 <= record['val']['sgv_recall_at_1'] <= 1
    log = (tmp_path / 'out' / 'local_context_log.csv').read_text().splitlines()
    assert len(log) == 7 and 'pairs_per_s' in log[0]
    assert cfg.train.local_context.steps == 0      # the default tree runs no such stage
