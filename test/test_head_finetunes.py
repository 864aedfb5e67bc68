"""Pooling-only and MSGV-only fine-tunes on cached (frozen) backbone outputs."""

import numpy as np
import pytest
import torch
from train_helpers import make_run

from hotfloc_core.config import HotflocConfig
from hotfloc_core.model.network import HOTFLoc
from hotfloc_core.preprocess import Preprocessor
from hotfloc_core.train.augmentation import Augmenter
from hotfloc_core.train.datasets import PairBatchSampler, SubmapSet
from hotfloc_core.train.losses import truncated_smooth_ap
from hotfloc_core.train.msgv_finetune import (
    cache_rerank_inputs,
    finetune_msgv,
    float_levels,
    retrieval_lists,
)
from hotfloc_core.train.pooling_finetune import (
    cache_pooled_levels,
    finetune_pooling,
    pooled_descriptors,
)


@pytest.fixture(scope='module')
def submaps(tmp_path_factory):
    root = tmp_path_factory.mktemp('worlds')
    runs = [make_run(root / f'run{s}', seed=s) for s in range(2)]
    pre = Preprocessor(voxel_size_m=0.3, crop_radius_m=15.0, max_points=3000)
    return SubmapSet.load([str(r) for r in runs], pre, tmp_path_factory.mktemp('cache'))


@pytest.fixture(scope='module')
def net():
    torch.manual_seed(0)
    return HOTFLoc.from_config(HotflocConfig().model).eval()


def test_cached_pooling_reproduces_the_network_descriptor(net, submaps):
    idx = np.arange(6)
    cache = cache_pooled_levels(net, submaps, idx, copies=2, augmenter=Augmenter(), seed=1,
                                progress=False)
    with torch.no_grad():
        got = pooled_descriptors(net.pooling, cache, idx, np.zeros(6, np.int64))
    want = net.encode([torch.from_numpy(submaps.points[i]) for i in idx]).global_desc
    assert torch.allclose(got, want, atol=2e-3)
    with torch.no_grad():  # copy 1 is augmented (turned, cropped): a different descriptor
        aug = pooled_descriptors(net.pooling, cache, idx, np.ones(6, np.int64))
    assert (aug - want).norm(dim=1).min() > 1e-3


def test_pooling_finetune_lowers_smooth_ap_and_changes_only_the_pooling(net, submaps):
    pooling = HOTFLoc.from_config(HotflocConfig().model, heads=False).pooling
    pooling.load_state_dict(net.pooling.state_dict())
    cache = cache_pooled_levels(net, submaps, np.arange(len(submaps)), progress=False)
    sampler = PairBatchSampler(submaps, 6, 3.0, 6.0)
    batch = sampler.sample(np.random.default_rng(5))
    masks = torch.from_numpy(batch.pos_mask), torch.from_numpy(batch.neg_mask)
    zeros = np.zeros(len(batch.indices), np.int64)

    def loss():
        with torch.no_grad():
            return float(truncated_smooth_ap(
                pooled_descriptors(pooling, cache, batch.indices, zeros), *masks))

    backbone_before = {k: v.clone() for k, v in net.backbone.state_dict().items()}
    before = loss()
    hist = finetune_pooling(pooling, cache, submaps, steps=30, batch_pairs=6,
                            positive_radius_m=3.0, negative_radius_m=6.0, lr=2e-3,
                            progress=False)
    assert len(hist) == 30 and all(np.isfinite(h['loss']) for h in hist)
    assert loss() < before
    assert all(torch.equal(v, backbone_before[k]) for k, v in net.backbone.state_dict().items())


def test_cached_msgv_levels_give_the_full_levels_fitness(net, submaps):
    cache = cache_rerank_inputs(net, submaps, progress=False)
    enc = net.encode([torch.from_numpy(submaps.points[i]) for i in range(4)])
    with torch.no_grad():
        full = net.msgv(enc.cloud(0), [enc.cloud(b) for b in range(1, 4)])
        cached = net.msgv(float_levels(cache.levels[0]),
                          [float_levels(cache.levels[b]) for b in range(1, 4)])
    assert torch.allclose(full, cached, atol=1e-3)
    assert torch.allclose(cache.desc[:4], enc.global_desc, atol=1e-5)


def test_msgv_finetune_separates_labelled_candidates(net, submaps):
    msgv = HOTFLoc.from_config(HotflocConfig().model).msgv
    msgv.load_state_dict(net.msgv.state_dict())
    cache = cache_rerank_inputs(net, submaps, progress=False)
    lists = retrieval_lists(cache, submaps, top_k=8, positive_radius_m=3.0)
    assert lists and all(submaps.session[q] not in submaps.session[c] for q, c in lists)
    hist = finetune_msgv(msgv, cache, submaps, lists, steps=60, positive_radius_m=3.0,
                         negative_radius_m=6.0, lr=3e-3, progress=False)
    losses = [h['loss'] for h in hist]
    assert np.mean(losses[-15:]) < np.mean(losses[:15])
    assert not msgv.training
