"""SpectralGV: a rigidly consistent candidate wins, invariances, batching, config errors
(the paper's score: offset_sigma_m=0, the scenes' positives are metres away; the offset prior
has its own test at the end)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rerank_fakes import make_level, negative_of, permuted, positive_of, random_levels, rigid

from hotfloc_core.config import SGVConfig
from hotfloc_core.errors import ConfigError
from hotfloc_core.rerank import SGVReranker


def scene(seed: int, n_neg: int = 4):
    gen = torch.Generator().manual_seed(seed)
    query = random_levels(gen)
    pos = positive_of(query, gen, rigid(2.5, (-6.0, 3.0, 1.0)))
    return gen, query, pos, [negative_of(query, gen) for _ in range(n_neg)]


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_consistent_candidate_ranked_first(seed):
    _, query, pos, negs = scene(seed)
    sgv = SGVReranker(level=0, d_thresh_m=1.0, max_points=1024, offset_sigma_m=0.0,
                      retrieval_exponent=0.0)
    cands = negs[:2] + [pos] + negs[2:]
    retrieval = np.linspace(0.9, 0.5, len(cands))     # retrieval prefers the negatives
    order, scores = sgv.rerank(query, cands, retrieval)
    assert order.dtype == np.int64 and scores.dtype == np.float64
    assert order[0] == 2
    assert np.all((scores >= 0) & (scores <= 1))
    # 30 % clutter: about 70 % of the correspondences are inliers
    assert scores[2] > 0.4 and np.delete(scores, 2).max() < 0.2, scores
    assert np.all(np.diff(scores[order]) <= 0)


def test_retrieval_prior_multiplies_the_fitness():
    _, query, pos, negs = scene(5)
    cands = negs[:2] + [pos] + negs[2:]
    retrieval = np.linspace(0.9, 0.5, len(cands))
    plain = SGVReranker(level=0, d_thresh_m=1.0, max_points=1024, offset_sigma_m=0.0,
                        retrieval_exponent=0.0)
    prior = SGVReranker(level=0, d_thresh_m=1.0, max_points=1024, offset_sigma_m=0.0,
                        retrieval_exponent=3.0)
    _, fitness = plain.rerank(query, cands, retrieval)
    order, scores = prior.rerank(query, cands, retrieval)
    np.testing.assert_allclose(scores, fitness * retrieval ** 3, rtol=1e-6)
    assert order[0] == 2           # a clear geometric winner survives a weaker retrieval score
    # a strong enough prior overrides the geometry; a negative cosine counts as 0, not sign-flips
    _, scores = SGVReranker(level=0, d_thresh_m=1.0, max_points=1024, offset_sigma_m=0.0,
                            retrieval_exponent=3.0).rerank(query, cands, -retrieval)
    assert np.all(scores == 0.0)
    order, _ = SGVReranker(level=0, d_thresh_m=1.0, max_points=1024, offset_sigma_m=0.0,
                           retrieval_exponent=60.0).rerank(query, cands, retrieval)
    assert order[0] == 0


def test_coarser_level_also_separates():
    _, query, pos, negs = scene(3)
    scores = SGVReranker(level=2, d_thresh_m=1.0, offset_sigma_m=0.0).scores(query, [pos] + negs)
    assert int(scores.argmax()) == 0


def test_permutation_and_cap_invariance():
    gen, query, pos, negs = scene(4)
    # a cap below the 300 octants
    sgv = SGVReranker(level=0, d_thresh_m=1.0, max_points=150, offset_sigma_m=0.0)
    cands = [pos] + negs
    ref = sgv.scores(query, cands)
    shuffled = sgv.scores(permuted(query, gen), [permuted(c, gen) for c in cands])
    assert torch.allclose(ref, shuffled, atol=1e-6)


def test_batched_equals_one_by_one_and_empty_candidate():
    _, query, pos, negs = scene(5)
    empty = [make_level(torch.zeros(0, 3), torch.zeros(0, lv.feats.shape[1])) for lv in pos]
    cands = [pos, empty] + negs
    sgv = SGVReranker(d_thresh_m=1.0, offset_sigma_m=0.0)
    sgv.candidate_chunk = 3
    batched = sgv.scores(query, cands)
    single = torch.cat([sgv.scores(query, [c]) for c in cands])
    assert torch.allclose(batched, single, atol=1e-6)
    assert float(batched[1]) == 0.0


def test_from_config_and_bad_level():
    sgv = SGVReranker.from_config(SGVConfig(level=1, d_thresh_m=2.0, max_points=64))
    assert (sgv.level, sgv.d_thresh_m, sgv.max_points) == (1, 2.0, 64)
    _, query, pos, _ = scene(6, n_neg=0)
    with pytest.raises(ConfigError, match='sgv.level'):
        SGVReranker(level=5).rerank(query, [pos], np.ones(1))


def test_nan_point_gives_finite_scores_and_ranks_last():
    _, query, pos, negs = scene(7, n_neg=2)
    broken = [make_level(lv.xyz.clone(), lv.feats) for lv in negs[0]]
    broken[0].xyz[0, 0] = float('nan')
    sgv = SGVReranker(level=0, d_thresh_m=1.0, offset_sigma_m=0.0)
    order, scores = sgv.rerank(query, [broken, pos, negs[1]], np.ones(3))
    assert np.all(np.isfinite(scores)) and order[0] == 1 and scores[0] == 0.0


@pytest.mark.parametrize('grad', [False, True])
def test_transposed_consistency_matches_the_plain_layout(grad):
    """M^T layout (row-vector power iteration) gives the plain results, masks and confidences
    included, with and without autograd: the matrix bit for bit, the eigenvector and score up to
    float rounding (the two GEMM layouts sum in a CPU-dependent order: bit-identical on some
    CPUs, not on all)."""
    from hotfloc_core.rerank.spectral import (
        consistency_matrix,
        leading_eigenvector,
        spectral_score,
    )

    gen = torch.Generator().manual_seed(7)
    q = torch.randn(1, 200, 3, generator=gen) * 15.0
    p = (q + 0.3 * torch.randn(6, 200, 3, generator=gen)).requires_grad_(grad)
    valid = torch.rand(6, 200, generator=gen) > 0.1
    conf = torch.rand(6, 200, generator=gen)
    with torch.set_grad_enabled(grad):
        m = consistency_matrix(q, p, 2.0, valid, conf)
        mt = consistency_matrix(q, p, 2.0, valid, conf, transposed=True)
        assert torch.equal(mt, m.transpose(1, 2))
        assert not torch.equal(m, m.transpose(1, 2))   # not symmetric bit for bit: a real test
        v = leading_eigenvector(m, valid, 5)
        v_t = leading_eigenvector(mt, valid, 5, transposed=True)
        torch.testing.assert_close(v_t, v, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(spectral_score(mt, v, valid, transposed=True),
                                   spectral_score(m, v, valid), rtol=1e-5, atol=1e-6)
        assert not torch.allclose(v_t, valid.float() / valid.float().norm(dim=1, keepdim=True),
                                  atol=1e-3)   # the iteration moved: a real comparison


def test_cluster_offset_recovers_a_known_translation_and_the_prior_prefers_the_same_place():
    from hotfloc_core.rerank.sgv import sgv_fitness
    from hotfloc_core.rerank.spectral import cluster_offset

    gen = torch.Generator().manual_seed(5)
    q = torch.rand(1, 200, 3, generator=gen) * 40 - 20
    c, s = np.cos(0.7), np.sin(0.7)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    p = q @ R.T + torch.tensor([3.0, 4.0, 0.5])
    p[:, 150:] = torch.rand(50, 3, generator=gen) * 40 - 20          # 25 % outliers
    v = torch.ones(1, 200)
    v[:, 150:] = 0.01                                               # the cluster: the inliers
    valid = torch.ones(1, 200, dtype=torch.bool)
    assert float(cluster_offset(q, p, v, valid)) == pytest.approx(5.0, abs=1e-3)
    # the same scene seen from the same place and from 6 m away: equally consistent, but the
    # offset prior ranks the same place first
    feats = torch.nn.functional.normalize(torch.randn(200, 16, generator=gen), dim=1)
    near = (q[0] @ R.T + torch.tensor([0.5, 0.0, 0.0]), feats)
    far = (q[0] @ R.T + torch.tensor([6.0, 0.0, 0.0]), feats)
    plain = sgv_fitness(q[0], feats, [near, far], 1.0, 5)
    assert float(plain[0]) == pytest.approx(float(plain[1]), rel=1e-4)
    prior = sgv_fitness(q[0], feats, [near, far], 1.0, 5, offset_sigma_m=3.0)
    assert prior[0] > 0.9 * plain[0] and prior[1] < 0.2 * plain[1]
