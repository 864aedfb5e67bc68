"""Head-only fine-tuning on cached (frozen) backbone levels."""

import numpy as np
import torch

from hotfloc_core.config import HotflocConfig
from hotfloc_core.model.network import HOTFLoc
from hotfloc_core.model.oracle_levels import oracle_pair, toy_forest
from hotfloc_core.model.registration import RegistrationHead
from hotfloc_core.model.registration_finetune import (
    CachedPair,
    cache_pairs,
    finetune_registration_head,
)


def test_finetune_lowers_losses_and_changes_only_the_head():
    torch.manual_seed(0)
    head = RegistrationHead([32, 32, 32], sinkhorn_iterations=10, num_gt_patches=16)
    q, c, T = oracle_pair(0)
    before = {k: v.clone() for k, v in head.state_dict().items()}
    feats_before = q[0].feats.clone()
    history = finetune_registration_head(head, [CachedPair(q, c, T)], steps=8, lr=3e-3,
                                         progress=False)
    assert len(history) == 8 and np.isfinite(history).all()
    assert np.mean(history[-2:], 0).sum() < np.mean(history[:2], 0).sum()
    assert not head.training
    changed = [k for k, v in head.state_dict().items() if not torch.equal(v, before[k])]
    assert 'optimal_transport.alpha' in changed and len(changed) > 10
    assert torch.equal(q[0].feats, feats_before)  # inputs untouched


def test_cache_pairs_encodes_once_into_autograd_usable_levels():
    torch.manual_seed(0)
    net = HOTFLoc.from_config(HotflocConfig().model)
    rng = np.random.default_rng(0)
    pts = toy_forest(rng, num_trees=20, size_m=30.0, ground_points=400).astype(np.float32)
    T = np.eye(4)
    T[0, 3] = 0.5
    cached = cache_pairs(net, [(pts, pts - np.float32([0.5, 0, 0]), T)], progress=False)
    assert len(cached) == 1 and len(cached[0].query) == len(net.level_dims)
    assert not cached[0].query[0].feats.is_inference()
    out = net.registration.training_losses(cached[0].query, cached[0].cand, torch.tensor(T))
    (out['coarse'] + out['fine']).backward()
    assert net.registration.optimal_transport.alpha.grad is not None
