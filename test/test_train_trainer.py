"""Trainer: an optimisation step lowers the loss, resume gives the identical next step, and a
tiny two-stage run writes logs, curves, checkpoints and loadable weights."""

import numpy as np
import pytest
import torch
from train_helpers import make_run

from hotfloc_core.config import HotflocConfig, load_config
from hotfloc_core.model.network import load_network
from hotfloc_core.train.curves import read_csv
from hotfloc_core.train.trainer import Trainer, stage_lr


def tiny_config(runs, cache, stage1_steps=2, stage2_steps=2) -> HotflocConfig:
    return load_config(None, {
        'preprocess': {'voxel_size_m': 0.4, 'crop_radius_m': 15.0, 'max_points': 1200},
        # the joint stages train the paper's descriptor (pyramid pooling of octree features)
        'model': {'backbone': {'drop_path': 0.0}, 'polar': {'enabled': False}},
        'train': {
            'data': [str(r) for r in runs], 'val_data': [str(runs[0])], 'cache_dir': str(cache),
            'max_points': 600, 'num_threads': 1, 'positive_radius_m': 5.0,
            'negative_radius_m': 10.0, 'registration_radius_m': 3.0, 'val_queries': 4,
            'val_registrations': 2, 'val_top_k': 3, 'rerank_triplets': 2,
            'registration_pairs': 1,
            'stage1': {'epochs': 1, 'steps_per_epoch': stage1_steps, 'batch_pairs': 3,
                       'warmup_steps': 1},
            'stage2': {'epochs': 1, 'steps_per_epoch': stage2_steps, 'batch_pairs': 3,
                       'warmup_steps': 1},
        }})


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp('train_worlds')
    return [make_run(root / f'run{s}', seed=10 + s) for s in range(2)]


def test_stage_lr_warmup_and_steps():
    lrs = [stage_lr(1.0, s, 100, 10, [0.5, 0.8], 0.1) for s in range(100)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert lrs[49] == pytest.approx(1.0) and lrs[50] == pytest.approx(0.1)
    assert lrs[80] == pytest.approx(0.01)


def test_optimisation_steps_reduce_loss_on_a_fixed_batch(runs, tmp_path):
    cfg = tiny_config(runs, tmp_path / 'cache')
    tr = Trainer(cfg, tmp_path / 'run')
    for stage in (1, 2):
        tr.progress.stage = stage
        tr.sampler = tr._make_sampler()
        tr.optimizer = tr._make_optimizer()
        batch = tr.sampler.sample(np.random.default_rng(stage))
        clouds, T_aug = tr.augmented_clouds(batch.indices)
        first, row0 = tr.compute_loss(batch, clouds, T_aug)
        assert first.requires_grad and np.isfinite(float(first))
        if stage == 2:
            assert 'loss_rr' in row0
        for g in tr.optimizer.param_groups:
            g['lr'] = 1e-3
        loss = first
        for _ in range(3):
            tr.optimizer.zero_grad()
            loss.backward()
            tr.optimizer.step()
            loss, _ = tr.compute_loss(batch, clouds, T_aug)
        assert float(loss) < float(first), f'stage {stage}: {float(first)} -> {float(loss)}'


def test_resume_gives_identical_next_step(runs, tmp_path):
    cfg = tiny_config(runs, tmp_path / 'cache', stage1_steps=5)
    a = Trainer(cfg, tmp_path / 'run')
    a.train_step()
    a.train_step()
    a.save()
    row_a = a.train_step()
    params_a = [p.detach().clone() for p in a.net.parameters()]

    b = Trainer(cfg, tmp_path / 'run')
    b.resume()
    assert b.progress.step == 2 and b.progress.global_step == 2
    row_b = b.train_step()
    assert row_a['loss'] == row_b['loss']
    for pa, pb in zip(params_a, b.net.parameters()):
        assert torch.equal(pa, pb)


def test_tiny_two_stage_run_writes_everything(runs, tmp_path):
    cfg = tiny_config(runs, tmp_path / 'cache')
    tr = Trainer(cfg, tmp_path / 'run')
    prog = tr.fit()
    assert prog.stage == 3 and prog.global_step == 4
    out = tmp_path / 'run'
    for name in ('checkpoint.safetensors', 'stage1_final.safetensors', 'curves.png',
                 'best_stage1.safetensors', 'best_stage2.safetensors', 'config.json'):
        assert (out / name).is_file(), name
    train_rows, val_rows = read_csv(out / 'train_log.csv'), read_csv(out / 'val_log.csv')
    assert [int(r['global_step']) for r in train_rows] == [1, 2, 3, 4]
    assert [r['stage'] for r in val_rows] == ['1', '2']
    assert 0.0 <= float(val_rows[-1]['recall_at_1']) <= 1.0
    net = load_network(tr.best_export())          # checks the stored fingerprint
    desc = net.encode([torch.from_numpy(tr.train_data.points[0])]).global_desc
    assert torch.allclose(desc.norm(dim=1), torch.ones(1), atol=1e-4)


def test_partial_checkpoint_load_keeps_matching_tensors(tmp_path):
    from hotfloc_core.config import ModelConfig
    from hotfloc_core.errors import ModelError
    from hotfloc_core.model.network import HOTFLoc
    from hotfloc_core.train.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    a = HOTFLoc.from_config(ModelConfig())
    opt = torch.optim.Adam(a.parameters())
    save_checkpoint(tmp_path / 'a.safetensors', a, opt, {'stage': 1}, np.random.default_rng(0))
    other = ModelConfig()
    other.msgv.feat_dim = other.msgv.feat_dim * 2          # the MSGV head changed shape
    torch.manual_seed(1)
    b = HOTFLoc.from_config(other)
    with pytest.raises(ModelError):
        load_checkpoint(tmp_path / 'a.safetensors', b)
    before = {k: v.clone() for k, v in b.state_dict().items()}
    load_checkpoint(tmp_path / 'a.safetensors', b, strict=False)
    sa, sb = a.state_dict(), b.state_dict()
    changed = [k for k in sb if sa[k].shape != sb[k].shape]
    assert changed and all(torch.equal(sb[k], before[k]) for k in changed)
    assert all(torch.equal(sa[k], sb[k]) for k in sb if k.startswith('backbone.'))


def test_adam_state_is_remapped_by_parameter_name(tmp_path):
    from hotfloc_core.train.checkpoint import (
        load_checkpoint,
        remap_optimizer_state,
        save_checkpoint,
    )

    torch.manual_seed(0)
    a = torch.nn.ModuleDict({'x': torch.nn.Linear(2, 3), 'y': torch.nn.Linear(3, 1)})
    opt_a = torch.optim.Adam(a.parameters())
    a['y'](a['x'](torch.randn(5, 2))).sum().backward()
    opt_a.step()
    names_a = [n for n, _ in a.named_parameters()]
    save_checkpoint(tmp_path / 'a.safetensors', a, opt_a, {}, np.random.default_rng(0),
                    param_names=names_a)
    # b: a new tensor first, 'y' changed shape, 'x' unchanged.
    b = torch.nn.ModuleDict({'new': torch.nn.Linear(1, 1), 'x': torch.nn.Linear(2, 3),
                             'y': torch.nn.Linear(3, 2)})
    ckpt = load_checkpoint(tmp_path / 'a.safetensors', b, strict=False)
    opt_b = torch.optim.Adam(b.parameters())
    names_b = [n for n, _ in b.named_parameters()]
    assert remap_optimizer_state(opt_b, names_b, ckpt) == 2          # x.weight, x.bias
    assert torch.equal(b['x'].weight, a['x'].weight)
    st_a, st_b = opt_a.state[a['x'].weight], opt_b.state[b['x'].weight]
    assert torch.equal(st_a['exp_avg'], st_b['exp_avg'])
    assert b['y'].weight not in opt_b.state


def test_start_from_accepts_an_exported_weights_file(runs, tmp_path):
    from hotfloc_core.model.network import save_network

    cfg = tiny_config(runs, tmp_path / 'cache')
    torch.manual_seed(3)
    src = Trainer(cfg, tmp_path / 'a').net
    save_network(src, tmp_path / 'exported.safetensors')
    torch.manual_seed(4)                      # a differently initialised trainer
    tr = Trainer(cfg, tmp_path / 'b')
    tr.start_from(tmp_path / 'exported.safetensors', stage=2)
    assert tr.progress.stage == 2 and tr.progress.global_step == 0
    for (name, a), b in zip(src.state_dict().items(), tr.net.state_dict().values()):
        assert torch.equal(a, b), name


def test_frozen_prefixes_stay_fixed_and_unknown_ones_are_errors(runs, tmp_path):
    from hotfloc_core.errors import ConfigError

    frozen = ['backbone.stem', 'backbone.level0_blocks']
    cfg = tiny_config(runs, tmp_path / 'cache')
    cfg.train.freeze = frozen
    tr = Trainer(cfg, tmp_path / 'run')
    before = {k: v.clone() for k, v in tr.net.state_dict().items()}
    batch = tr.sampler.sample(np.random.default_rng(0))
    loss, _ = tr.compute_loss(batch, *tr.augmented_clouds(batch.indices))
    tr.optimizer.zero_grad()
    loss.backward()
    tr.optimizer.step()
    after = tr.net.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and not any(k.startswith(tuple(frozen)) for k in changed)
    assert any(k.startswith('backbone.hosa') for k in changed)
    bad = tiny_config(runs, tmp_path / 'cache')
    bad.train.freeze = ['backbone.nothing']
    with pytest.raises(ConfigError, match='train.freeze'):
        Trainer(bad, tmp_path / 'run2')
