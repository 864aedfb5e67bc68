"""ICP refinement (hotfloc_core.model.icp): known SE(3) recovered, inliers recounted."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform, rotation_z, rre_deg, rte_m
from hotfloc_core.model.icp import icp_point_to_point, refine_registration
from hotfloc_core.types import RegistrationResult


def forest_centroids(rng, n_trees: int = 60, extent: float = 30.0) -> np.ndarray:
    """Octant-centroid-like points: a wavy ground grid plus vertical trunks (metres)."""
    g = np.arange(-extent, extent, 2.0)
    gx, gy = np.meshgrid(g, g)
    ground = np.stack([gx.ravel(), gy.ravel(), 0.3 * np.sin(gx.ravel() / 5.0)], 1)
    trunks = [np.stack([np.full(8, x), np.full(8, y), np.arange(8) * 1.9], 1)
              for x, y in rng.uniform(-extent, extent, (n_trees, 2))]
    return np.concatenate([ground, *trunks])


def test_icp_recovers_known_offset_from_a_near_miss():
    rng = np.random.default_rng(1)
    dst = forest_centroids(rng)
    T_true = make_transform(rotation_z(np.deg2rad(20.0)), [3.0, -1.0, 0.2])
    src = (dst - T_true[:3, 3]) @ T_true[:3, :3]      # src = inv(T_true) dst
    T_init = make_transform(rotation_z(np.deg2rad(26.0)), [4.2, -0.3, 0.0])  # 6 deg, 1.4 m off
    res = icp_point_to_point(src, dst, T_init, iterations=30, tol_m=1e-6)
    assert rte_m(res.T_dst_src, T_true) < 1e-3
    assert rre_deg(res.T_dst_src, T_true) < 1e-2
    assert res.pairs == len(src)


def test_icp_rejects_bad_input():
    with pytest.raises(InputError):
        icp_point_to_point(np.zeros((5, 2)), np.zeros((5, 3)), np.eye(4))
    with pytest.raises(InputError):
        icp_point_to_point(np.full((5, 3), np.nan), np.zeros((5, 3)), np.eye(4))


def _registration(T_est, corr_q, corr_c, inliers):
    return RegistrationResult(T_est, inliers, inliers / len(corr_q), len(corr_q), 0.1,
                              np.eye(6), corr_query=corr_q, corr_cand=corr_c)


def test_refine_recounts_inliers_under_the_refined_pose():
    rng = np.random.default_rng(2)
    cand = forest_centroids(rng)
    T_true = make_transform(rotation_z(np.deg2rad(-35.0)), [-2.0, 4.0, 0.0])
    query = (cand - T_true[:3, 3]) @ T_true[:3, :3]
    # 200 correspondences: 120 true pairs, 80 random; the estimate is 7 deg / 1 m off.
    pick = rng.choice(len(query), 120, replace=False)
    corr_q = np.concatenate([query[pick], rng.uniform(-30, 30, (80, 3))])
    corr_c = np.concatenate([cand[pick], rng.uniform(-30, 30, (80, 3))])
    T_est = make_transform(rotation_z(np.deg2rad(-28.0)), [-1.2, 4.5, 0.0])
    lgr_inliers = int((((corr_q @ T_est[:3, :3].T + T_est[:3, 3] - corr_c) ** 2).sum(1)
                       < 4.0).sum())
    reg = _registration(T_est, corr_q, corr_c, lgr_inliers)
    out = refine_registration(reg, query, cand, acceptance_radius_m=2.0,
                              iterations=30, tol_m=1e-6)
    assert out.refined and not reg.refined
    assert rte_m(out.T_cand_query, T_true) < 1e-3
    assert out.inlier_count >= 120 > lgr_inliers
    assert out.inlier_ratio == pytest.approx(out.inlier_count / 200)
    assert out.fitness == pytest.approx(1.0)
    assert np.all(np.linalg.eigvalsh(out.covariance) > 0)
    np.testing.assert_allclose(out.covariance, out.covariance.T)


def test_refine_leaves_failed_or_correspondence_free_results_alone():
    rng = np.random.default_rng(3)
    pts = forest_centroids(rng)
    no_corr = RegistrationResult(np.eye(4), 50, 0.5, 100, 0.5)
    assert refine_registration(no_corr, pts, pts, 2.0) is no_corr
    failed = _registration(np.eye(4), pts[:10], pts[:10], 0)
    assert refine_registration(failed, pts, pts, 2.0) is failed


def test_refine_recovers_from_a_runner_up_hypothesis(monkeypatch):
    """The head's pose is 90 deg off (no ICP basin); its second-best hypothesis is close."""
    rng = np.random.default_rng(4)
    cand = forest_centroids(rng)
    T_true = make_transform(rotation_z(np.deg2rad(50.0)), [1.0, 3.0, 0.0])
    query = (cand - T_true[:3, 3]) @ T_true[:3, :3]
    pick = rng.choice(len(query), 150, replace=False)
    corr_q, corr_c = query[pick], cand[pick]
    T_wrong = make_transform(rotation_z(np.deg2rad(140.0)), [-6.0, 2.0, 0.0])
    T_near = make_transform(rotation_z(np.deg2rad(54.0)), [1.8, 2.5, 0.0])
    reg = dataclasses.replace(_registration(T_wrong, corr_q, corr_c, 10),
                              alternatives=np.stack([T_wrong, T_near]))
    alone = refine_registration(reg, query, cand, 2.0, iterations=30, tol_m=1e-6)
    assert rte_m(alone.T_cand_query, T_true) > 2.0            # ICP from the head's pose fails
    both = refine_registration(reg, query, cand, 2.0, iterations=30, tol_m=1e-6, hypotheses=2)
    assert rte_m(both.T_cand_query, T_true) < 1e-3 and rre_deg(both.T_cand_query, T_true) < 1e-2
    assert both.inlier_count == 150 > alone.inlier_count
    # screening the starts on a tenth of the query points picks the same start; the full
    # stages after it give the same pose
    import hotfloc_core.model.icp as icp_mod

    sizes = []
    real = icp_mod.icp_point_to_point
    monkeypatch.setattr(icp_mod, 'icp_point_to_point',
                        lambda src, *a, **k: sizes.append(len(src)) or real(src, *a, **k))
    screened = refine_registration(reg, query, cand, 2.0, iterations=30, tol_m=1e-6,
                                   hypotheses=2, screen_points=len(query) // 10)
    assert sizes == [len(query) // 10] * 3 + [len(query)]   # 3 starts screened, 1 finished
    np.testing.assert_allclose(screened.T_cand_query, both.T_cand_query, atol=1e-6)
    assert screened.inlier_count == 150
    # the finer stages on a fifth of the query points: same pose to a few mm
    sizes.clear()
    thin = refine_registration(reg, query, cand, 2.0, iterations=30, tol_m=1e-6, hypotheses=2,
                               screen_points=len(query) // 10, fine_points=len(query) // 5)
    assert sizes == [len(query) // 10] * 3 + [len(query) // 5]
    assert rte_m(thin.T_cand_query, T_true) < 0.01 and thin.inlier_count == 150


def test_numpy_kabsch_matches_the_torch_one():
    import torch

    from hotfloc_core.model.icp import _kabsch
    from hotfloc_core.model.lgr import weighted_kabsch

    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    T = make_transform(rotation_z(0.7), [1.0, -2.0, 0.5])
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.05, (50, 3))
    np.testing.assert_allclose(_kabsch(src, dst), weighted_kabsch(
        torch.from_numpy(src), torch.from_numpy(dst)).numpy(), atol=1e-12)
    np.testing.assert_allclose(_kabsch(src, src @ T[:3, :3].T + T[:3, 3]), T, atol=1e-10)


def test_refine_with_a_prebuilt_tree_and_grid_gives_the_same_result():
    """The localiser keeps a map entry's cKDTree and fitness grid across queries: passing them
    must change nothing."""
    from scipy.spatial import cKDTree

    from hotfloc_core.model.fitness_search import FitnessSearch, search_grid

    rng = np.random.default_rng(5)
    cand = forest_centroids(rng)
    T_true = make_transform(rotation_z(np.deg2rad(20.0)), [1.0, -2.0, 0.0])
    query = (cand - T_true[:3, 3]) @ T_true[:3, :3]
    pick = rng.choice(len(query), 100, replace=False)
    T_est = make_transform(rotation_z(np.deg2rad(29.0)), [2.5, -1.0, 0.0])
    reg = _registration(T_est, query[pick], cand[pick], 40)
    search = FitnessSearch()
    fresh = refine_registration(reg, query, cand, 2.0, search=search)
    kept = refine_registration(reg, query, cand, 2.0, search=search,
                               cand_tree=cKDTree(cand.astype(np.float64)),
                               grid=search_grid(cand, search))
    np.testing.assert_array_equal(kept.T_cand_query, fresh.T_cand_query)
    assert kept.inlier_count == fresh.inlier_count and kept.fitness == fresh.fitness
    assert rte_m(fresh.T_cand_query, T_true) < 0.05
    # the passed tree is the one searched: in a tree of far-away points nothing is matched
    far = refine_registration(reg, query, cand, 2.0, search=search,
                              cand_tree=cKDTree(cand + 100.0))
    assert fresh.fitness > 0.9 and far.fitness == 0.0
