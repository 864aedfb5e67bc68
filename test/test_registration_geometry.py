"""Weighted Kabsch, Sinkhorn, LGR and covariance of the registration head (functional pieces)."""

import numpy as np
import pytest
import torch

from hotfloc_core.errors import RegistrationError
from hotfloc_core.geometry import (
    axis_angle_to_matrix,
    make_transform,
    random_rotation,
    rotation_z,
    rre_deg,
    rte_m,
)
from hotfloc_core.model.covariance import registration_covariance
from hotfloc_core.model.lgr import (
    local_to_global,
    spectral_hypotheses,
    squared_residuals,
    weighted_kabsch,
    weighted_kabsch_dense,
    weighted_yaw_kabsch_dense,
)
from hotfloc_core.model.sinkhorn import log_sinkhorn


def _random_T(rng):
    return make_transform(random_rotation(rng), rng.uniform(-20, 20, 3))


def _apply(T, pts):
    return pts @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize('seed', range(5))
def test_weighted_kabsch_exact_on_noiseless_points(seed):
    rng = np.random.default_rng(seed)
    T = _random_T(rng)
    src = rng.uniform(-10, 10, (50, 3))
    w = rng.uniform(0.1, 2.0, 50)
    est = weighted_kabsch(torch.tensor(src), torch.tensor(_apply(T, src)), torch.tensor(w))
    assert est.dtype == torch.float64
    np.testing.assert_allclose(est.numpy(), T, atol=1e-9)
    assert np.linalg.det(est.numpy()[:3, :3]) == pytest.approx(1.0)


def test_weighted_kabsch_ignores_zero_weight_outliers_and_batches():
    rng = np.random.default_rng(7)
    Ts = np.stack([_random_T(rng) for _ in range(4)])
    src = rng.uniform(-5, 5, (4, 30, 3))
    dst = np.einsum('bij,bnj->bni', Ts[:, :3, :3], src) + Ts[:, None, :3, 3]
    dst[:, :10] += rng.uniform(-50, 50, (4, 10, 3))  # outliers with weight 0
    w = np.ones((4, 30))
    w[:, :10] = 0.0
    est = weighted_kabsch(torch.tensor(src), torch.tensor(dst), torch.tensor(w))
    np.testing.assert_allclose(est.numpy(), Ts, atol=1e-9)


def test_dense_kabsch_matches_flattened_pairs():
    rng = np.random.default_rng(3)
    src = torch.tensor(rng.normal(size=(2, 6, 3)))
    dst = torch.tensor(rng.normal(size=(2, 5, 3)))
    w = torch.tensor(rng.uniform(size=(2, 6, 5)))
    dense = weighted_kabsch_dense(src, dst, w)
    flat = weighted_kabsch(src[:, :, None].expand(-1, -1, 5, -1).reshape(2, 30, 3),
                           dst[:, None].expand(-1, 6, -1, -1).reshape(2, 30, 3), w.reshape(2, 30))
    np.testing.assert_allclose(dense.numpy(), flat.numpy(), atol=1e-10)


def test_sinkhorn_marginals_and_masks():
    torch.manual_seed(0)
    scores = torch.randn(3, 6, 5) * 3
    row_mask = torch.ones(3, 6, dtype=torch.bool)
    col_mask = torch.ones(3, 5, dtype=torch.bool)
    row_mask[1, 4:] = False
    col_mask[2, 3:] = False
    P = log_sinkhorn(scores, torch.tensor(1.0), row_mask, col_mask, iterations=200).exp()
    # each valid real row and column carries unit mass (including its dustbin entry)
    np.testing.assert_allclose(P[:, :-1].sum(2)[row_mask].numpy(), 1.0, atol=1e-4)
    np.testing.assert_allclose(P[:, :, :-1].sum(1)[col_mask].numpy(), 1.0, atol=1e-4)
    assert float(P[1, 4:6].max()) < 1e-6 and float(P[2, :, 3:5].max()) < 1e-6


def test_sinkhorn_prefers_the_identity_assignment_and_is_differentiable():
    scores = (torch.eye(8) * 10.0)[None].requires_grad_(True)
    alpha = torch.tensor(1.0, requires_grad=True)
    log_p = log_sinkhorn(scores, alpha, iterations=50)
    z = log_p[0, :-1, :-1].exp()
    assert torch.equal(z.argmax(1), torch.arange(8)) and float(z.diagonal().min().detach()) > 0.9
    log_p[0, :-1, :-1].diagonal().sum().backward()
    assert scores.grad is not None and alpha.grad is not None and torch.isfinite(alpha.grad)


def _lgr_problem(rng, T, n_patches=20, k=16, wrong_frac=0.45, in_patch_outliers=0.15,
                 noise=0.02):
    """Patches of K src points each matched 1:1 (diagonal weights) to dst points. Wrong coarse
    matches make whole patches rubbish (dst from elsewhere); inside right patches a fraction of
    matches point at another member of the patch (a local mismatch)."""
    src = rng.uniform(-20, 20, (n_patches, 1, 3)) + rng.normal(size=(n_patches, k, 3))
    dst = _apply(T, src) + rng.normal(0, noise, src.shape)
    outlier = np.zeros((n_patches, k), dtype=bool)
    wrong = rng.permutation(n_patches)[:int(wrong_frac * n_patches)]
    outlier[wrong] = True
    dst[wrong] = rng.uniform(-30, 30, (len(wrong), 1, 3)) + rng.normal(size=(len(wrong), k, 3))
    for b in set(range(n_patches)) - set(wrong.tolist()):
        bad = np.nonzero(rng.uniform(size=k) < in_patch_outliers)[0]
        dst[b, bad] = dst[b, (bad + 1 + rng.integers(0, k - 1, len(bad))) % k]
        outlier[b, bad] = np.linalg.norm(dst[b, bad] - _apply(T, src[b, bad]), axis=1) > 0.5
    w = np.zeros((n_patches, k, k))
    w[:, np.arange(k), np.arange(k)] = rng.uniform(0.2, 1.0, (n_patches, k))
    return torch.tensor(src), torch.tensor(dst), torch.tensor(w), outlier


@pytest.mark.parametrize('seed', range(3))
def test_lgr_recovers_transform_with_half_outliers(seed):
    rng = np.random.default_rng(seed)
    T = _random_T(rng)
    src, dst, w, outlier = _lgr_problem(rng, T)
    assert outlier.mean() >= 0.5
    res = local_to_global(src, dst, w, acceptance_radius_m=0.5, refinement_steps=5)
    est = res.T_dst_src.numpy()
    assert rte_m(est, T) < 0.05 and rre_deg(est, T) < 0.2
    # the inliers found are the true inliers (outliers land far away)
    true_inlier = ~outlier.reshape(-1)
    assert res.inliers.numpy().sum() == pytest.approx(true_inlier.sum(), abs=2)


def test_yaw_kabsch_exact_for_yaw_motions_and_yaw_only_otherwise():
    rng = np.random.default_rng(11)
    T = make_transform(rotation_z(2.5), [3.0, -7.0, 1.5])
    src = rng.uniform(-10, 10, (3, 12, 3))
    w = np.zeros((3, 12, 12))
    w[:, np.arange(12), np.arange(12)] = rng.uniform(0.2, 1.0, (3, 12))
    est = weighted_yaw_kabsch_dense(torch.tensor(src), torch.tensor(_apply(T, src)),
                                    torch.tensor(w)).numpy()
    np.testing.assert_allclose(est, np.broadcast_to(T, est.shape), atol=1e-9)
    tilted = T @ make_transform(axis_angle_to_matrix([0.1, 0.0, 0.0]), [0, 0, 0])
    est = weighted_yaw_kabsch_dense(torch.tensor(src), torch.tensor(_apply(tilted, src)),
                                    torch.tensor(w)).numpy()
    np.testing.assert_allclose(est[:, :3, 2], [[0.0, 0.0, 1.0]] * 3, atol=1e-12)  # z stays z
    assert all(rre_deg(e, T) < 3.0 for e in est)    # the yaw is found despite the tilt


@pytest.mark.parametrize('hypotheses', ['yaw', 'both'])
def test_lgr_with_yaw_hypotheses_recovers_a_tilted_transform(hypotheses):
    """A 4-DoF hypothesis seeds the 6-DoF refinement: a 4 deg tilt is still recovered."""
    rng = np.random.default_rng(5)
    T = make_transform(rotation_z(1.2) @ axis_angle_to_matrix([0.05, -0.04, 0.0]),
                       [5.0, 2.0, 0.3])
    src, dst, w, _ = _lgr_problem(rng, T, wrong_frac=0.3)
    res = local_to_global(src, dst, w, acceptance_radius_m=1.5, refinement_steps=10,
                          hypotheses=hypotheses)
    assert rte_m(res.T_dst_src.numpy(), T) < 0.05 and rre_deg(res.T_dst_src.numpy(), T) < 0.2
    # runner-ups: at most 8, ordered by their global inlier count
    alt = res.alternatives
    assert 0 < len(alt) <= 8 and alt.shape[1:] == (4, 4)
    counts = [int((squared_residuals(a, res.src, res.dst) < 1.5 ** 2).sum()) for a in alt]
    assert counts == sorted(counts, reverse=True)
    with pytest.raises(ValueError, match='hypotheses'):
        local_to_global(src, dst, w, 1.0, hypotheses='rpy')


@pytest.mark.parametrize('seed', range(3))
def test_spectral_hypothesis_finds_the_transform_among_92_percent_outliers(seed):
    rng = np.random.default_rng(seed)
    T = _random_T(rng)
    src = rng.uniform(-25, 25, (1000, 3))
    dst = _apply(T, src) + rng.normal(0, 0.05, src.shape)
    outlier = rng.uniform(size=1000) > 0.08
    dst[outlier] = rng.uniform(-25, 25, (outlier.sum(), 3)) + T[:3, 3]
    hyps = spectral_hypotheses(torch.tensor(src), torch.tensor(dst), 1.0, 20, 'both').numpy()
    assert hyps.shape == (2, 4, 4)                  # one 6-DoF, one yaw-only
    assert rte_m(hyps[0], T) < 0.05 and rre_deg(hyps[0], T) < 0.2
    assert spectral_hypotheses(torch.tensor(src[:2]), torch.tensor(dst[:2]), 1.0, 20).shape == \
        (0, 4, 4)


def test_spectral_hypothesis_caps_the_matrix_at_the_strongest_correspondences(monkeypatch):
    import hotfloc_core.model.lgr as lgr

    rng = np.random.default_rng(3)
    T = _random_T(rng)
    src = rng.uniform(-25, 25, (400, 3))
    dst = _apply(T, src)
    dst[:300] = rng.uniform(-25, 25, (300, 3))         # the first 300 are outliers...
    w = np.r_[np.full(300, 0.1), np.ones(100)]         # ...with weak weights
    monkeypatch.setattr(lgr, 'SPECTRAL_MAX_CORRESPONDENCES', 100)
    est = spectral_hypotheses(torch.tensor(src), torch.tensor(dst), 1.0, 20, 'full',
                              torch.tensor(w))[0].numpy()
    assert rte_m(est, T) < 1e-4 and rre_deg(est, T) < 1e-4   # only the 100 inliers were kept
    unweighted = spectral_hypotheses(torch.tensor(src), torch.tensor(dst), 1.0, 20)[0].numpy()
    assert rte_m(unweighted, T) > 1.0                   # the first 100: all outliers


def _scattered_inlier_patches(seed):
    """64 patches of 6 correspondences (patch extent ~2 m) under a tilted transform; in every
    patch ~80 % of the matches are off by ~3 m: no patch alone gives a good Kabsch, but the
    ~70 correct matches are consistent across patches."""
    rng = np.random.default_rng(seed)
    T = make_transform(rotation_z(rng.uniform(0, 2 * np.pi))
                       @ axis_angle_to_matrix([0.03, -0.02, 0.0]), rng.uniform(-10, 10, 3))
    src = rng.uniform(-20, 20, (64, 1, 3)) + rng.normal(0, 1.0, (64, 6, 3))
    dst = _apply(T, src) + rng.normal(0, 0.05, src.shape)
    bad = rng.uniform(size=(64, 6)) > 0.2
    dst[bad] += rng.normal(0, 3.0, (bad.sum(), 3))
    w = np.zeros((64, 6, 6))
    w[:, np.arange(6), np.arange(6)] = 1.0
    return T, torch.tensor(src), torch.tensor(dst), torch.tensor(w), int((~bad).sum())


def test_lgr_spectral_hypothesis_recovers_what_patch_hypotheses_miss():
    patch_only_ok = []
    for seed in range(6):
        T, src, dst, w, n_true = _scattered_inlier_patches(seed)
        ok = []
        for top in (0, 20):
            res = local_to_global(src, dst, w, 0.5, refinement_steps=5, hypotheses='both',
                                  spectral_top=top)
            est = res.T_dst_src.numpy()
            ok.append(rte_m(est, T) < 0.05 and rre_deg(est, T) < 0.2)
            if top:
                assert abs(int(res.inliers.sum()) - n_true) <= 3
        assert ok[1], f'seed {seed}: the spectral hypothesis did not win'
        patch_only_ok.append(ok[0])
    assert not all(patch_only_ok)       # the problem is hard for patch hypotheses alone


def test_lgr_without_correspondences_is_identity_and_empty():
    res = local_to_global(torch.zeros(2, 4, 3), torch.zeros(2, 4, 3), torch.zeros(2, 4, 4), 1.0)
    assert res.weights.numel() == 0 and torch.equal(res.T_dst_src, torch.eye(4).double())


def _cov_for(rng, n, noise, T):
    src = rng.uniform(-15, 15, (n, 3))
    dst = _apply(T, src) + rng.normal(0, noise, (n, 3))
    return registration_covariance(src, dst, T)


def test_covariance_symmetric_pd_and_grows_with_fewer_or_noisier_inliers():
    rng = np.random.default_rng(0)
    T = _random_T(rng)
    base = _cov_for(rng, 400, 0.05, T)
    fewer = _cov_for(rng, 40, 0.05, T)
    noisier = _cov_for(rng, 400, 0.20, T)
    for c in (base, fewer, noisier):
        assert c.shape == (6, 6) and c.dtype == np.float64
        np.testing.assert_allclose(c, c.T, atol=0)
        assert np.linalg.eigvalsh(c).min() > 0
    assert np.trace(fewer) > 3 * np.trace(base)
    assert np.trace(noisier) > 8 * np.trace(base)


def _pose_error(T_est, T_true):
    """(6,) (position error, rotation error in target axes; small-angle)."""
    dR = T_est[:3, :3] @ T_true[:3, :3].T
    dtheta = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    return np.r_[T_est[:3, 3] - T_true[:3, 3], dtheta]


def test_covariance_matches_monte_carlo_spread_of_kabsch():
    rng = np.random.default_rng(1)
    T = _random_T(rng)
    src = rng.uniform(-15, 15, (200, 3))
    noise = 0.05
    dst = _apply(T, src)[None] + rng.normal(0, noise, (300, 200, 3))
    est = weighted_kabsch(torch.tensor(src).expand(300, -1, -1), torch.tensor(dst)).numpy()
    deltas = np.stack([_pose_error(e, T) for e in est])
    empirical = np.cov(deltas.T)
    predicted = registration_covariance(src, dst[0], est[0])
    np.testing.assert_allclose(np.diag(predicted), np.diag(empirical), rtol=0.35)
    # the position / rotation coupling is captured too (off-diagonal blocks)
    np.testing.assert_allclose(predicted[:3, 3:], empirical[:3, 3:],
                               atol=0.35 * np.sqrt(np.outer(np.diag(predicted)[:3],
                                                            np.diag(predicted)[3:])).max())


def test_covariance_needs_three_pairs():
    with pytest.raises(RegistrationError):
        registration_covariance(np.zeros((2, 3)), np.zeros((2, 3)), np.eye(4))


def test_sinkhorn_scaling_path_matches_log_domain_values_and_gradients():
    torch.manual_seed(1)
    scores = (torch.randn(4, 7, 9) * 4).requires_grad_(True)
    alpha = torch.tensor(0.5, requires_grad=True)
    row_mask = torch.rand(4, 7) > 0.2
    col_mask = torch.rand(4, 9) > 0.2
    fast = log_sinkhorn(scores, alpha, row_mask, col_mask, iterations=30)
    slow = log_sinkhorn(scores, alpha, row_mask, col_mask, iterations=30, log_domain=True)
    valid = torch.cat([row_mask, torch.ones(4, 1, dtype=torch.bool)], 1)[:, :, None] & \
        torch.cat([col_mask, torch.ones(4, 1, dtype=torch.bool)], 1)[:, None, :]
    np.testing.assert_allclose(fast[valid].detach().numpy(), slow[valid].detach().numpy(),
                               atol=1e-4)
    g_fast = torch.autograd.grad(fast[valid].sum(), (scores, alpha))
    g_slow = torch.autograd.grad(slow[valid].sum(), (scores, alpha))
    for a, b in zip(g_fast, g_slow):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-3)


@pytest.mark.parametrize('spread', [4.0, 40.0, 150.0])   # float32 / float32 / float64 scaling
def test_sinkhorn_scaling_precisions_match_the_log_domain(spread):
    torch.manual_seed(2)
    scores = torch.randn(3, 6, 5) * spread / 4
    fast = log_sinkhorn(scores, torch.tensor(1.0), iterations=40)
    slow = log_sinkhorn(scores, torch.tensor(1.0), iterations=40, log_domain=True)
    assert torch.isfinite(fast).all()
    np.testing.assert_allclose(fast.exp().numpy(), slow.exp().numpy(), atol=1e-5)


def test_geometric_transformer_is_invariant_to_rigid_motion_of_each_cloud():
    from hotfloc_core.model.geotransformer import GeometricTransformer

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    gt = GeometricTransformer(16, 32, 24, 4, ['self', 'cross', 'self'], 4.8, 15.0, 3).eval()
    xyz_q = torch.tensor(rng.uniform(-20, 20, (30, 3)), dtype=torch.float32)
    xyz_p = torch.tensor(rng.uniform(-20, 20, (25, 3)), dtype=torch.float32)
    f_q, f_p = torch.randn(30, 16), torch.randn(25, 16)
    T = torch.tensor(_random_T(rng), dtype=torch.float32)
    moved = xyz_q @ T[:3, :3].T + T[:3, 3]
    with torch.no_grad():
        a_q, a_p = gt(xyz_q, f_q, xyz_p, f_p)
        b_q, b_p = gt(moved, f_q, xyz_p, f_p)
        c_q, _ = gt(xyz_q, f_q, xyz_p, 5 * torch.randn(25, 16))
    np.testing.assert_allclose(a_q.norm(dim=1).numpy(), 1.0, atol=1e-5)
    np.testing.assert_allclose(a_q.numpy(), b_q.numpy(), atol=2e-3)
    np.testing.assert_allclose(a_p.numpy(), b_p.numpy(), atol=2e-3)
    assert float((a_q - c_q).abs().max()) > 1e-3  # the cross blocks do see the other cloud


def test_self_attention_shortcut_equals_projecting_every_embedding():
    from hotfloc_core.model.geotransformer import GeometricSelfAttention

    torch.manual_seed(0)
    layer = GeometricSelfAttention(16, 4).eval()
    x, geo = torch.randn(9, 16), torch.randn(9, 9, 16)
    with torch.no_grad():
        out = layer(x, geo)
        q = layer.q(x).view(9, 4, 4)
        k = layer.k(x).view(9, 4, 4)
        v = layer.v(x).view(9, 4, 4)
        p = (layer.p(geo) + torch.randn(16)).view(9, 9, 4, 4)  # any bias cancels
        logits = torch.einsum('ihd,jhd->hij', q, k) + torch.einsum('ihd,ijhd->hij', q, p)
        o = torch.einsum('hij,jhd->ihd', torch.softmax(logits / 2.0, -1), v).reshape(9, 16)
        ref = layer.ffn(layer.norm(x + layer.out(o)))
    np.testing.assert_allclose(out.numpy(), ref.numpy(), atol=1e-5)


def test_lgr_without_proposing_patches_falls_back_to_a_global_solve():
    rng = np.random.default_rng(5)
    T = _random_T(rng)
    src = torch.tensor(rng.uniform(-20, 20, (40, 4, 3)))
    dst = torch.tensor(_apply(T, src.numpy()) + rng.normal(0, 0.01, (40, 4, 3)))
    w = torch.zeros(40, 4, 4, dtype=torch.float64)
    w[:, 0, 0] = w[:, 1, 1] = 1.0  # 2 correspondences per patch: below the threshold of 3
    res = local_to_global(src, dst, w, acceptance_radius_m=0.5, correspondence_threshold=3)
    assert res.num_hypotheses == 0 and res.weights.numel() == 80
    assert rte_m(res.T_dst_src.numpy(), T) < 0.02 and int(res.inliers.sum()) == 80


def test_fine_correspondences_are_the_mutual_top_k_above_threshold():
    """Against the definition, entry by entry: in the top-k of its row and of its column,
    above gamma_z, both points real."""
    from hotfloc_core.model.registration_matching import fine_correspondence_weights

    rng = np.random.default_rng(4)
    B, K, L, k, thr = 6, 9, 7, 2, 0.05
    log_assign = torch.log_softmax(torch.tensor(rng.normal(0, 2, (B, K + 1, L + 1))), 2)
    row_mask = torch.tensor(rng.uniform(size=(B, K)) > 0.2)
    col_mask = torch.tensor(rng.uniform(size=(B, L)) > 0.2)
    got = fine_correspondence_weights(log_assign, row_mask, col_mask, k, thr).numpy()
    z = np.exp(log_assign.numpy()[:, :-1, :-1])
    want = np.zeros_like(z)
    for b in range(B):
        for i in range(K):
            for j in range(L):
                in_row = j in np.argsort(-z[b, i])[:k]
                in_col = i in np.argsort(-z[b, :, j])[:k]
                if in_row and in_col and z[b, i, j] > thr and row_mask[b, i] and col_mask[b, j]:
                    want[b, i, j] = z[b, i, j]
    np.testing.assert_array_equal(got, want)
    assert (want > 0).sum() > 10
