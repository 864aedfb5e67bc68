"""MSGV: ranking with fixed identity weights, invariances, batching, gradients, config factory."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from rerank_fakes import (
    FEAT_DIMS,
    make_level,
    negative_of,
    permuted,
    positive_of,
    random_levels,
    rigid,
)

from hotfloc_core.config import HotflocConfig, MSGVConfig
from hotfloc_core.errors import ConfigError, ModelError
from hotfloc_core.model.msgv import MSGV

LAMBDAS = [64, 32, 16]
SIGMAS = [2.0, 2.0, 2.0]


def small_msgv(soft: bool, seed: int = 0, cap: int = 1024, chunk: int = 4) -> MSGV:
    torch.manual_seed(seed)
    return MSGV(list(FEAT_DIMS), LAMBDAS, SIGMAS, feat_dim=16, max_points_per_level=cap,
                soft_matching=soft, candidate_chunk=chunk)


def scene(seed: int, n_neg: int = 3):
    gen = torch.Generator().manual_seed(seed)
    query = random_levels(gen)
    pos = positive_of(query, gen, rigid(0.7, (4.0, -3.0, 0.5)))
    negs = [negative_of(query, gen) for _ in range(n_neg)]
    return gen, query, pos, negs


@pytest.mark.parametrize('soft', [False, True])
def test_fixed_identity_ranks_consistent_candidate_first(soft):
    msgv = MSGV.fixed_identity(LAMBDAS, SIGMAS, soft_matching=soft)
    for seed in range(3):
        _, query, pos, negs = scene(seed)
        beta = msgv(query, negs[:1] + [pos] + negs[1:])
        assert beta.shape == (4,)
        assert int(beta.argmax()) == 1, beta
        assert float(beta[1]) > 0.8 and float(beta[[0, 2, 3]].max()) < 0.6, beta


@pytest.mark.parametrize('soft', [False, True])
def test_untrained_msgv_starts_as_multiscale_sgv(soft):
    # residual feature MLPs start at an orthogonal projection and the head at the score prior
    for seed in range(2):
        _, query, pos, negs = scene(10 + seed)
        beta = small_msgv(soft, seed=seed)(query, negs[:2] + [pos] + negs[2:])
        assert int(beta.argmax()) == 2, beta


def test_fixed_identity_score_falls_with_clutter():
    msgv = MSGV.fixed_identity(LAMBDAS, SIGMAS)
    gen = torch.Generator().manual_seed(5)
    query = random_levels(gen)
    T = rigid(-1.2, (2.0, 1.0, 0.0))
    cands = [positive_of(query, gen, T, clutter=c, feat_noise=0.5) for c in (0.1, 0.6, 0.95)]
    beta = msgv(query, cands)
    assert beta[0] > beta[1] > beta[2], beta


@pytest.mark.parametrize('soft', [False, True])
def test_output_is_fitness_in_unit_interval(soft):
    _, query, pos, negs = scene(1)
    beta = small_msgv(soft)(query, [pos] + negs)
    assert beta.shape == (4,) and beta.dtype == torch.float32
    assert bool(((beta > 0) & (beta < 1)).all())


@pytest.mark.parametrize('soft', [False, True])
def test_permuting_points_leaves_scores_unchanged(soft):
    # cap below the level sizes, so the capped subset must not depend on the point order
    msgv = small_msgv(soft, cap=100)
    gen, query, pos, negs = scene(2)
    cands = [pos] + negs
    ref = msgv(query, cands)
    shuffled = msgv(permuted(query, gen), [permuted(c, gen) for c in cands])
    assert torch.allclose(ref, shuffled, atol=1e-5)
    fixed = MSGV.fixed_identity(LAMBDAS, SIGMAS, max_points_per_level=100, soft_matching=soft)
    assert torch.allclose(fixed(query, cands),
                          fixed(permuted(query, gen), [permuted(c, gen) for c in cands]),
                          atol=1e-5)


@pytest.mark.parametrize('soft', [False, True])
def test_batched_equals_one_by_one_with_ragged_candidates(soft):
    gen, query, pos, negs = scene(3, n_neg=4)
    # ragged sizes: drop a different number of octants per candidate (padding in the batch)
    cands = []
    for i, c in enumerate([pos] + negs):
        cands.append([make_level(lv.xyz[: len(lv) - 7 * i], lv.feats[: len(lv) - 7 * i])
                      for lv in c])
    msgv = small_msgv(soft, chunk=3)
    batched = msgv(query, cands)
    single = torch.cat([msgv(query, [c]) for c in cands])
    assert torch.allclose(batched, single, atol=1e-5)
    msgv.candidate_chunk = 100
    assert torch.allclose(msgv(query, cands), batched, atol=1e-5)


def _bce_grads(msgv: MSGV) -> tuple[list, list]:
    _, query, pos, negs = scene(4, n_neg=1)
    logits = msgv.logits(query, [pos, negs[0]])
    F.binary_cross_entropy_with_logits(logits, torch.tensor([1.0, 0.0])).backward()
    feat = [p.grad for p in msgv.feature_mlps.parameters()]
    head = [p.grad for p in msgv.head.parameters()]
    return feat, head


def test_soft_matching_trains_feature_mlps():
    feat, head = _bce_grads(small_msgv(True))
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in feat + head)
    assert sum(float(g.abs().sum()) for g in feat) > 0
    assert sum(float(g.abs().sum()) for g in head) > 0


def test_soft_matching_gradient_reaches_backbone_features():
    _, query, pos, negs = scene(8, n_neg=1)
    # backbone outputs require grad; levels above the cap exercise the capped gather path
    leaves = []
    for cloud in (query, pos, negs[0]):
        for lv in cloud:
            lv.feats = lv.feats.clone().requires_grad_(True)
            leaves.append(lv.feats)
    msgv = small_msgv(True, cap=100)
    logits = msgv.logits(query, [pos, negs[0]])
    F.binary_cross_entropy_with_logits(logits, torch.tensor([1.0, 0.0])).backward()
    assert all(t.grad is not None and bool(torch.isfinite(t.grad).all()) for t in leaves)
    assert float(leaves[0].grad.abs().sum()) > 0 and float(leaves[3].grad.abs().sum()) > 0


def test_hard_matching_trains_only_the_head():
    feat, head = _bce_grads(small_msgv(False))
    assert all(g is None or float(g.abs().sum()) == 0 for g in feat)
    assert sum(float(g.abs().sum()) for g in head) > 0


def test_sigmoid_of_logits_is_forward():
    _, query, pos, negs = scene(6)
    msgv = small_msgv(True)
    assert torch.allclose(torch.sigmoid(msgv.logits(query, [pos] + negs)),
                          msgv(query, [pos] + negs))


def test_fewer_points_than_correspondences_and_empty_candidate():
    gen = torch.Generator().manual_seed(7)
    query = random_levels(gen, sizes=(40, 20, 5))
    pos = positive_of(query, gen, rigid(0.3, (1.0, 0.0, 0.0)), clutter=0.0)
    empty = [make_level(torch.zeros(0, 3), torch.zeros(0, d)) for d in FEAT_DIMS]
    beta = small_msgv(True)(query, [pos, empty])
    assert bool(torch.isfinite(beta).all()) and beta.shape == (2,)
    fixed = MSGV.fixed_identity(LAMBDAS, SIGMAS)(query, [pos, empty])
    assert float(fixed[0]) > 0.8 and float(fixed[1]) < 1e-3


def test_from_config_defaults_and_errors():
    cfg = HotflocConfig().model.msgv
    msgv = MSGV.from_config(cfg, [64, 128, 64])
    assert msgv.num_correspondences == cfg.num_correspondences
    assert msgv.soft_matching == cfg.soft_matching
    head_in = msgv.head.mlp[0].in_features
    assert head_in == sum(cfg.num_correspondences) + len(cfg.num_correspondences)
    with pytest.raises(ModelError):
        MSGV.from_config(cfg, [64, 128])
    with pytest.raises(ConfigError, match='sigma_d_m'):
        from hotfloc_core.config_base import from_dict
        from_dict(MSGVConfig, {'sigma_d_m': [5.0]}, 'model.msgv')
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ModelError, match='levels'):
        msgv(random_levels(gen)[:2], [random_levels(gen)])
    assert msgv(random_levels(gen), []).shape == (0,)


def test_candidate_memo_gives_identical_logits_and_follows_the_weights():
    """Inference memoises each candidate's side per LevelFeatures object: a warm call (some
    candidates seen, some new, one empty) equals the cold one bit for bit; a weight update, a
    pickled copy or autograd never use a stale memo."""
    import copy
    import pickle

    gen, query, pos, negs = scene(5, n_neg=4)
    empty = [make_level(lv.xyz[:0], lv.feats[:0]) for lv in pos]
    msgv = small_msgv(True).eval()
    with torch.no_grad():
        cold = msgv.logits(query, [pos] + negs[:2])
        memo = msgv.__dict__['_candidate_memo']
        assert len(memo) == 3 * msgv.num_levels
        mixed = [negs[3], negs[0], empty, pos, negs[2]]   # hits, misses, an empty one
        warm = msgv.logits(query, mixed)
        msgv.clear_candidate_memo()
        assert torch.equal(warm, msgv.logits(query, mixed))
        assert torch.equal(msgv.logits(query, [pos] + negs[:2]), cold)
        # a copy of the module pickles and deep-copies without its memo and agrees
        clone = pickle.loads(pickle.dumps(copy.deepcopy(msgv)))
        assert '_candidate_memo' not in clone.__dict__
        assert torch.equal(clone.logits(query, mixed), warm)
        # in-place weight update (as an optimiser step): the memo is not reused
        w = msgv.feature_mlps[0].skip.weight
        w.add_(0.5 * torch.randn(w.shape, generator=gen))
        fresh = small_msgv(True).eval()
        fresh.load_state_dict(msgv.state_dict())
        assert torch.equal(msgv.logits(query, mixed), fresh.logits(query, mixed))
        assert not torch.equal(msgv.logits(query, mixed), warm)
    # with autograd the memo is bypassed and gradients reach the feature MLPs
    msgv.train()
    msgv.logits(query, [pos, negs[0]]).sum().backward()
    assert msgv.feature_mlps[0].skip.weight.grad is not None


def test_inference_best_matches_equal_the_batched_max():
    """The per-candidate GEMM + amax + blockwise argmax gives the batched max-with-indices'
    values and first-occurrence indices exactly (padding, ties, NaN, non-multiple widths)."""
    from hotfloc_core.model.msgv import _best_matches, _first_argmax

    gen = torch.Generator().manual_seed(11)
    for width, counts in ((512, [512, 512, 300, 0]), (200, [200, 17, 200, 199])):
        fq = F.normalize(torch.randn(300, 16, generator=gen), dim=-1)
        fp = F.normalize(torch.randn(len(counts), width, 16, generator=gen), dim=-1)
        fp[0, 100] = fp[0, 7]             # an exact tie: the first index wins
        sim = torch.matmul(fq, fp.transpose(1, 2))
        pad = torch.arange(width)[None, :] >= torch.tensor(counts)[:, None]
        best, best_all = sim.masked_fill(pad[:, None, :], -2.0).max(dim=2)
        sel = best.topk(128, dim=1).indices
        got = _best_matches(fq, fp, counts, 128)
        assert torch.equal(got[0], best) and torch.equal(got[1], sel)
        assert torch.equal(got[2], torch.gather(best_all, 1, sel))
    rows = torch.randn(50, 512, generator=gen)
    rows[3, 70] = rows[3, 400] = 9.0
    rows[5, 130] = rows[5, 200] = float('nan')
    assert torch.equal(_first_argmax(rows), rows.max(1).indices)
    assert int(_first_argmax(rows)[3]) == 70 and int(_first_argmax(rows)[5]) == 130
