"""MSGV-only fine-tune on cached (frozen) backbone outputs."""

import numpy as np
import pytest
import torch
from train_helpers import make_run

from hotfloc_core.config import HotflocConfig
from hotfloc_core.model.network import HOTFLoc
from hotfloc_core.preprocess import Preprocessor
from hotfloc_core.train.datasets import SubmapSet
from hotfloc_core.train.msgv_finetune import (
    cache_rerank_inputs,
    finetune_msgv,
    float_levels,
    retrieval_lists,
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
