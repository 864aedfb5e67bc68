"""Spectral ops (inliers dominate the eigenvector), the Reranker interface and make_reranker."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rerank_fakes import negative_of, positive_of, random_levels, rigid

from hotfloc_core.config import HotflocConfig
from hotfloc_core.errors import ConfigError, ModelError
from hotfloc_core.model.msgv import MSGV
from hotfloc_core.rerank import (
    MSGVReranker,
    NoReranker,
    SGVReranker,
    make_reranker,
    order_by_score,
)
from hotfloc_core.rerank.spectral import (
    consistency_matrix,
    coordinate_subset,
    leading_eigenvector,
    sorted_minmax,
    spectral_score,
)


def correspondences(seed: int, n_in: int = 30, n_out: int = 20, noise_m: float = 0.05):
    """(1, n, 3) query / candidate points: n_in rigid inliers, then n_out random outliers."""
    gen = torch.Generator().manual_seed(seed)
    q = (torch.rand(n_in + n_out, 3, generator=gen) - 0.5) * 40.0
    T = rigid(0.9, (3.0, -2.0, 0.4)).float()
    p = q @ T[:3, :3].T + T[:3, 3] + noise_m * torch.randn(q.shape, generator=gen)
    p[n_in:] = (torch.rand(n_out, 3, generator=gen) - 0.5) * 40.0
    perm = torch.randperm(n_in + n_out, generator=gen)
    return q[perm][None], p[perm][None], perm < n_in


@pytest.mark.parametrize('seed', range(4))
def test_inliers_get_the_largest_eigenvector_entries(seed):
    q, p, is_inlier = correspondences(seed)
    valid = torch.ones(1, q.shape[1], dtype=torch.bool)
    m = consistency_matrix(q, p, 1.0, valid)
    assert torch.allclose(m, m.transpose(1, 2), atol=1e-5)
    assert float(m.min()) >= 0 and float(m.max()) <= 1
    v = leading_eigenvector(m, valid, 5)[0]
    top = torch.topk(v, int(is_inlier.sum())).indices
    assert bool(is_inlier[top].all())
    assert float(v[is_inlier].min()) > 3 * float(v[~is_inlier].max())


def test_spectral_score_tracks_inlier_ratio():
    scores = []
    for n_in in (45, 30, 10):
        q, p, _ = correspondences(7, n_in=n_in, n_out=50 - n_in)
        valid = torch.ones(1, 50, dtype=torch.bool)
        m = consistency_matrix(q, p, 1.0, valid)
        scores.append(float(spectral_score(m, leading_eigenvector(m, valid, 5), valid)))
    assert scores[0] > scores[1] > scores[2]
    assert abs(scores[0] - 0.9) < 0.1          # ~ inlier ratio for a clean inlier cluster


def test_invalid_correspondences_are_ignored():
    q, p, _ = correspondences(8)
    valid = torch.ones(1, q.shape[1], dtype=torch.bool)
    valid[0, -10:] = False
    m = consistency_matrix(q, p, 1.0, valid)
    assert float(m[0, -10:].abs().sum() + m[0, :, -10:].abs().sum()) == 0
    v = leading_eigenvector(m, valid, 5)
    assert float(v[0, -10:].abs().sum()) == 0
    m_cut = consistency_matrix(q[:, :-10], p[:, :-10], 1.0, valid[:, :-10])
    v_cut = leading_eigenvector(m_cut, valid[:, :-10], 5)
    assert torch.allclose(v[:, :-10], v_cut, atol=1e-6)
    assert torch.allclose(spectral_score(m, v, valid), spectral_score(m_cut, v_cut,
                                                                      valid[:, :-10]))


def test_sorted_minmax():
    v = torch.tensor([[0.1, 0.5, 0.3, 0.9, 7.0], [0.5, 0.5, 0.5, 0.5, 0.5]])
    valid = torch.tensor([[True, True, True, True, False], [True] * 5])
    out = sorted_minmax(v, valid)
    assert torch.allclose(out[0], torch.tensor([1.0, 0.5, 0.25, 0.0, 0.0]))
    assert torch.allclose(out[1], torch.ones(5))          # flat: all in the main cluster


def test_coordinate_subset_is_deterministic_and_order_free():
    gen = torch.Generator().manual_seed(9)
    xyz = torch.rand(500, 3, generator=gen) * 30
    keep = coordinate_subset(xyz, 100)
    assert keep.shape == (100,) and len(set(keep.tolist())) == 100
    perm = torch.randperm(500, generator=gen)
    kept_rows = {tuple(r) for r in xyz[keep].tolist()}
    assert kept_rows == {tuple(r) for r in xyz[perm][coordinate_subset(xyz[perm], 100)].tolist()}
    assert torch.equal(coordinate_subset(xyz[:50], 100), torch.arange(50))
    # spread over the cloud, not a corner: every octant of the box keeps some points
    octant = ((xyz[keep] > 15).long() * torch.tensor([1, 2, 4])).sum(1)
    assert len(set(octant.tolist())) == 8


def test_order_by_score_ties_use_retrieval_then_index():
    order = order_by_score(np.array([0.5, 0.9, 0.5, 0.5]), np.array([0.1, 0.2, 0.3, 0.1]))
    assert order.tolist() == [1, 2, 0, 3] and order.dtype == np.int64


def scene(seed: int):
    gen = torch.Generator().manual_seed(seed)
    query = random_levels(gen)
    pos = positive_of(query, gen, rigid(0.4, (2.0, 2.0, 0.0)))
    return query, [negative_of(query, gen), negative_of(query, gen), pos]


def test_no_reranker_keeps_retrieval_order():
    query, cands = scene(0)
    retrieval = np.array([0.9, 0.7, 0.8])
    order, scores = NoReranker().rerank(query, cands, retrieval)
    assert order.tolist() == [0, 1, 2] and np.array_equal(scores, retrieval)
    with pytest.raises(ValueError):
        NoReranker().rerank(query, cands, retrieval[:2])


def test_msgv_reranker_puts_the_consistent_candidate_first():
    query, cands = scene(1)
    msgv = MSGV.fixed_identity([64, 32, 16], [2.0, 2.0, 2.0])
    order, scores = MSGVReranker(msgv).rerank(query, cands, np.array([0.9, 0.8, 0.1]))
    assert order[0] == 2 and scores.dtype == np.float64 and scores.shape == (3,)
    assert np.all(np.diff(scores[order]) <= 0)
    empty_order, empty_scores = MSGVReranker(msgv).rerank(query, [], np.zeros(0))
    assert empty_order.shape == (0,) and empty_scores.shape == (0,)


class FakeNetwork:
    def __init__(self, msgv):
        self.msgv = msgv


def test_make_reranker_names_and_errors():
    cfg = HotflocConfig()
    msgv = MSGV.from_config(cfg.model.msgv, [16, 24, 16])
    assert isinstance(make_reranker('msgv', FakeNetwork(msgv), cfg), MSGVReranker)
    assert make_reranker('msgv', FakeNetwork(msgv), cfg).name == 'msgv'
    sgv = make_reranker('sgv', None, cfg)
    assert isinstance(sgv, SGVReranker) and sgv.name == 'sgv'
    assert sgv.d_thresh_m == cfg.sgv.d_thresh_m
    assert make_reranker('none', None, cfg).name == 'none'
    with pytest.raises(ModelError):
        make_reranker('msgv', None, cfg)
    with pytest.raises(ConfigError, match='ransac'):
        make_reranker('ransac', None, cfg)
