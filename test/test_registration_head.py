"""End-to-end registration head: oracle features, patches, failure modes, training losses."""

import numpy as np
import pytest
import torch

from hotfloc_core.config import RegistrationConfig
from hotfloc_core.errors import InputError, RegistrationError
from hotfloc_core.geometry import rre_deg, rte_m
from hotfloc_core.model import lgr as lgr_module
from hotfloc_core.model.oracle_levels import oracle_pair, voxel_pyramid
from hotfloc_core.model.registration import RegistrationHead
from hotfloc_core.model.registration_losses import node_overlaps, overlap_circle_loss
from hotfloc_core.model.registration_patches import build_patches, coarse_parent_of_fine
from hotfloc_core.types import LevelFeatures


def _head(**kw):
    torch.manual_seed(0)
    return RegistrationHead([32, 32, 32], **kw)


@pytest.mark.parametrize('mode', ['parent', 'nearest'])
@pytest.mark.parametrize('seed', [0, 1])
def test_ideal_features_recover_pose(mode, seed):
    q, c, T = oracle_pair(seed, noise_m=0.02, crop=0.3)
    res = _head(patch_mode=mode).register(q, c, ideal=True)
    assert rte_m(res.T_cand_query, T) < 0.1 and rre_deg(res.T_cand_query, T) < 0.5
    assert res.T_cand_query.dtype == np.float64 and res.T_cand_query.shape == (4, 4)
    assert res.inlier_count >= 100 and 0.3 < res.inlier_ratio <= 1.0
    assert res.correspondences >= res.inlier_count
    assert 0.3 < res.fitness <= 1.0
    cov = res.covariance
    np.testing.assert_allclose(cov, cov.T, atol=0)
    assert np.linalg.eigvalsh(cov).min() > 0


def test_head_covariance_grows_with_noise():
    head = _head()
    traces = []
    for noise in (0.01, 0.08):
        q, c, _ = oracle_pair(3, noise_m=noise)
        traces.append(np.trace(head.register(q, c, ideal=True).covariance[:3, :3]))
    assert traces[1] > 4 * traces[0]


def test_unrelated_clouds_score_lower_than_the_true_pair():
    head = _head()
    q, c, _ = oracle_pair(4)
    _, other, _ = oracle_pair(5)
    true_pair = head.register(q, c, ideal=True)
    wrong_pair = head.register(q, other, ideal=True)
    assert wrong_pair.inlier_count < 0.5 * true_pair.inlier_count
    assert wrong_pair.inlier_ratio < true_pair.inlier_ratio


def test_learned_path_runs_on_random_weights():
    q, c, _ = oracle_pair(0)
    head = _head()
    head.train()
    res = head.register(q, c)
    assert head.training and all(m.training for m in head.modules())  # mode restored
    head.eval()
    again = head.register(q, c)
    assert not any(m.training for m in head.modules())
    np.testing.assert_array_equal(again.T_cand_query, res.T_cand_query)  # no dropout either way
    assert res.T_cand_query.shape == (4, 4) and np.isfinite(res.T_cand_query).all()
    assert np.linalg.eigvalsh(res.covariance).min() > 0
    assert res.correspondences >= res.inlier_count >= 0


def test_query_side_memo_matches_fresh_computation_and_expires_with_training():
    torch.manual_seed(1)
    q, c, _ = oracle_pair(0)
    _, other, _ = oracle_pair(5)
    head = _head()
    state = {k: v.clone() for k, v in head.state_dict().items()}
    memo_runs = [head.register(q, cand) for cand in (c, other, c)]   # one query, memo reused
    for cand, got in zip((c, other, c), memo_runs):
        fresh = _head()
        fresh.load_state_dict(state)
        want = fresh.register(q, cand)
        np.testing.assert_array_equal(got.T_cand_query, want.T_cand_query)
        assert got.inlier_count == want.inlier_count
    with torch.no_grad():                 # an in-place update (as an optimiser step makes)
        next(head.transformer.parameters()).add_(0.5)
    fresh = _head()
    fresh.load_state_dict(head.state_dict())
    after, want = head.register(q, other), fresh.register(q, other)
    np.testing.assert_array_equal(after.T_cand_query, want.T_cand_query)


def test_prepared_candidate_keeps_its_fitness_tree_and_gives_the_same_result():
    """The first registration against a prepared candidate stores its fine-level cKDTree;
    later ones reuse it, with the same fitness as a tree built per call and as the brute-force
    count of query octants within tau_a of a candidate octant."""
    q, c, _ = oracle_pair(0, noise_m=0.02, crop=0.3)
    head = _head().eval()
    prep = head.prepare(c)
    assert 'fine_tree' not in prep
    first = head.register(q, c, cand_prepared=prep)
    tree = prep['fine_tree']
    again = head.register(q, c, cand_prepared=prep)
    plain = head.register(q, c)
    assert prep['fine_tree'] is tree and first.inlier_count > 0
    assert first.fitness == again.fitness == plain.fitness
    np.testing.assert_array_equal(first.T_cand_query, plain.T_cand_query)
    moved = q[0].xyz.double() @ torch.as_tensor(first.T_cand_query[:3, :3]).T \
        + torch.as_tensor(first.T_cand_query[:3, 3])
    near = torch.cdist(moved, c[0].xyz.double()).amin(1) < head.acceptance_radius_m
    assert first.fitness == pytest.approx(float(near.double().mean()), abs=1e-12)


def test_bucketed_fine_weights_equal_the_padded_computation():
    """Grouping patch pairs by size and cutting the padding changes nothing but the cost."""
    from hotfloc_core.model.registration_matching import (
        coarse_matches,
        fine_correspondence_weights,
    )

    torch.manual_seed(3)
    q, c, _ = oracle_pair(2)
    head = _head(patch_size=64)
    head.eval()
    with torch.no_grad():
        cq, cp, fq, fp = head.decode(q, c)
        pq, pp = head.patches(q), head.patches(c)
        iq, ip, _ = coarse_matches(cq, cp, pq.valid, pp.valid, 64)
        args = (fq, fp, pq.index[iq], pq.mask[iq], pp.index[ip], pp.mask[ip])
        sizes = torch.maximum(args[3].sum(1), args[5].sum(1))
        buckets = (int(sizes.min()) + 1, int(sizes.median()))
        assert len({int((sizes <= b).sum()) for b in buckets}) == 2   # >= 2 non-empty groups
        padded = fine_correspondence_weights(head.patch_assignment(*args), args[3], args[5],
                                             head.mutual_topk, head.confidence_threshold)
        bucketed = head.fine_weights(*args, buckets=buckets)
    assert bucketed.shape == padded.shape and bool((padded > 0).any())
    torch.testing.assert_close(bucketed, padded.float(), atol=1e-5, rtol=1e-4)
    assert torch.equal(bucketed > 0, padded > 0)


def test_ground_levelling_follows_its_setting_and_is_prepared_once_per_cloud(monkeypatch):
    """Both toy clouds have a ground: with every disagreement inside the levelling window, LGR
    refines levelled (and as accurately) when the setting is on, 6-DoF only when it is off; a
    prepared candidate keeps its levelling rotation."""
    monkeypatch.setattr(lgr_module, 'LEVELLING_WINDOW_DEG', (0.0, 10.0))
    q, c, T = oracle_pair(0, noise_m=0.02, crop=0.3, max_angle_rad=0.1)   # tilted <= 6 deg
    head = _head().eval()
    on = head.match(q, c, ideal=True).lgr
    head.ground_levelling = False
    off = head.match(q, c, ideal=True).lgr
    assert on.levelled and not off.levelled
    for lgr in (on, off):
        assert rre_deg(lgr.T_dst_src.numpy(), T) < 0.5 and rte_m(lgr.T_dst_src.numpy(), T) < 0.1
    prep = head.prepare(c)
    rot = head._levelling(c, prep)
    assert rot is not None and prep['ground'] is rot and head._levelling(c, prep) is rot
    torch.testing.assert_close(rot @ rot.T, torch.eye(3, dtype=torch.float64))


def test_from_config_maps_fields():
    cfg = RegistrationConfig(patch_mode='nearest', patch_size=32, num_correspondences=16,
                             spectral_top=9, ground_levelling=False)
    head = RegistrationHead.from_config(cfg, [16, 24, 40])
    assert head.patch_mode == 'nearest' and head.patch_size == 32
    assert head.num_correspondences == 16 and head.spectral_top == 9
    assert not head.ground_levelling
    assert head.coarse_decoder[0].in_features == 40 and head.fine_decoder[0].in_features == 16


def test_degenerate_and_batched_inputs_raise():
    head = _head()
    q, c, _ = oracle_pair(0)
    tiny = voxel_pyramid(np.random.default_rng(0).normal(size=(2, 3)), [3.0, 9.0],
                         np.ones((2, 32)), fine_is_points=True)
    with pytest.raises(RegistrationError):
        head.register(tiny, c, ideal=True)
    batched = [LevelFeatures(lv.xyz, lv.feats, lv.parent, torch.ones_like(lv.batch)) for lv in q]
    with pytest.raises(InputError):
        head.register(batched, c, ideal=True)
    with pytest.raises(InputError):
        head.register(q[:2], c, ideal=True)


def test_parent_patches_follow_octree_and_nearest_patches_take_nearest_centroid():
    q, _, _ = oracle_pair(0)
    coarse_of = coarse_parent_of_fine(q, 0)
    parent = build_patches(q, 0, 64, 'parent')
    for node in range(len(q[-1])):
        members = parent.index[node][parent.mask[node]]
        assert bool((coarse_of[members] == node).all())
        assert int(parent.mask[node].sum()) == min(64, int((coarse_of == node).sum()))
    nearest = build_patches(q, 0, 8, 'nearest')
    d = torch.cdist(q[0].xyz, q[-1].xyz)
    for node in range(len(q[-1])):
        members = nearest.index[node][nearest.mask[node]]
        assert bool((d[members].argmin(1) == node).all()) and len(members) <= 8
    assert bool((nearest.index[~nearest.mask] == len(q[0])).all())  # padding index


def test_node_overlap_is_one_on_identical_clouds():
    q, _, _ = oracle_pair(0)
    p = build_patches(q, 0, 64)
    ov = node_overlaps(q[0].xyz, p, q[-1].xyz, q[0].xyz, p, q[-1].xyz, radius_m=0.01)
    valid = p.valid
    assert torch.allclose(ov.diagonal()[valid], torch.ones(int(valid.sum())))
    assert float(ov.max()) <= 1.0


def test_circle_loss_is_lower_for_matching_features():
    torch.manual_seed(0)
    overlap = torch.eye(20) * 0.8
    f = torch.nn.functional.normalize(torch.randn(20, 16), dim=1)
    good = overlap_circle_loss(f, f, overlap)
    bad = overlap_circle_loss(f, f[torch.randperm(20)], overlap)
    assert float(good) < float(bad)


def test_training_losses_are_differentiable_and_decrease_when_overfitting():
    q, c, T = oracle_pair(0, noise_m=0.02)
    feats = [lv.feats.clone().requires_grad_(True) for lv in q]
    q = [LevelFeatures(lv.xyz, f, lv.parent, lv.batch) for lv, f in zip(q, feats)]
    head = _head(sinkhorn_iterations=10, num_gt_patches=16)
    head.train()
    losses = head.training_losses(q, c, torch.tensor(T))
    assert set(losses) == {'coarse', 'fine'}
    assert all(bool(torch.isfinite(v)) and float(v.detach()) > 0 for v in losses.values())
    (losses['coarse'] + losses['fine']).backward()
    assert feats[0].grad is not None and float(feats[0].grad.abs().sum()) > 0
    assert feats[-1].grad is not None and float(feats[-1].grad.abs().sum()) > 0
    assert head.optimal_transport.alpha.grad is not None
    assert all(p.grad is not None for p in head.transformer.out_proj.parameters())

    q = [LevelFeatures(lv.xyz, lv.feats.detach(), lv.parent, lv.batch) for lv in q]
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    history = []
    for _ in range(8):
        opt.zero_grad()
        torch.manual_seed(1)  # same GT patch sample each step
        out = head.training_losses(q, c, torch.tensor(T))
        (out['coarse'] + out['fine']).backward()
        opt.step()
        history.append((float(out['coarse']), float(out['fine'])))
    assert history[-1][0] < history[0][0] and history[-1][1] < history[0][1]


def test_training_losses_without_overlap_are_zero_but_backpropagate():
    q, c, T = oracle_pair(0)
    far = np.array(T)
    far[:3, 3] += 1000.0
    head = _head()
    out = head.training_losses(q, c, torch.tensor(far))
    assert float(out['fine']) == 0.0
    (out['coarse'] + out['fine']).backward()


def test_featureless_input_returns_zero_inliers_with_huge_covariance():
    q, c, _ = oracle_pair(0)
    blank = [LevelFeatures(lv.xyz, torch.zeros_like(lv.feats) if s == 0 else lv.feats,
                           lv.parent, lv.batch) for s, lv in enumerate(q)]
    # 128 correspondences and a 1.6 m radius leave fewer than 3 chance inliers (the failure
    # path under test); the shipped 256 / 2.0 m find ~16 by chance, which the gates reject.
    res = _head(num_correspondences=128, acceptance_radius_m=1.6).register(blank, c, ideal=True)
    assert res.inlier_count == 0 and res.inlier_ratio == 0.0 and res.fitness == 0.0
    np.testing.assert_array_equal(res.T_cand_query, np.eye(4))
    assert np.linalg.eigvalsh(res.covariance).min() >= 1e5


def test_diagnose_reports_high_match_quality_for_oracle_features_only():
    head = _head(num_correspondences=128)   # PIR bounds below are for 128 of ~150 superpoints
    q, c, T = oracle_pair(2)
    good = head.diagnose(q, c, T, ideal=True)
    assert good['patch_inlier_ratio'] > 0.2 and good['inlier_ratio'] > 0.5
    assert good['rte_m'] < 0.1 and good['correspondences'] > 100
    noisy = [LevelFeatures(lv.xyz, torch.randn_like(lv.feats), lv.parent, lv.batch) for lv in q]
    bad = head.diagnose(noisy, c, T, ideal=True)
    assert bad['inlier_ratio'] < 0.2
    assert bad['patch_inlier_ratio'] < 0.5 * good['patch_inlier_ratio']


def test_coarse_matches_keep_to_the_allowed_pairs():
    from hotfloc_core.model.registration_matching import coarse_matches

    g = torch.Generator().manual_seed(0)
    fq = torch.nn.functional.normalize(torch.randn(12, 8, generator=g), dim=1)
    fp = torch.nn.functional.normalize(torch.randn(15, 8, generator=g), dim=1)
    valid_q, valid_p = torch.ones(12, dtype=torch.bool), torch.ones(15, dtype=torch.bool)
    mask = torch.rand(12, 15, generator=g) < 0.2
    iq, ip, score = coarse_matches(fq, fp, valid_q, valid_p, 40, mask)
    assert len(iq) == min(40, int(mask.sum())) and bool(mask[iq, ip].all())
    assert (score > 0).all()
    iq, ip, _ = coarse_matches(fq, fp, valid_q, valid_p, 1000, mask)     # n = allowed pairs
    assert len(iq) == int(mask.sum())
    assert len(coarse_matches(fq, fp, valid_q, valid_p, 40)[0]) == 40    # no mask: any pair


def test_pose_guided_registration_confirms_the_true_pose_and_not_a_wrong_one():
    from hotfloc_core.geometry import make_transform, rotation_z
    from hotfloc_core.model.registration import guided_pairs

    q, c, T = oracle_pair(2, noise_m=0.02, crop=0.3)
    head = _head()
    mask = guided_pairs(q[-1].xyz, c[-1].xyz, T, 6.0)
    moved = q[-1].xyz.double() @ torch.from_numpy(T[:3, :3]).T + torch.from_numpy(T[:3, 3])
    assert torch.equal(mask, torch.cdist(moved, c[-1].xyz.double()) < 6.0)
    free = head.register(q, c, ideal=True)
    right = head.register(q, c, ideal=True, guide=T)
    wrong = head.register(q, c, ideal=True, guide=make_transform(rotation_z(2.0), [25.0, 0, 0])
                          @ T)
    assert right.guided and wrong.guided and not free.guided
    assert rte_m(right.T_cand_query, T) < 0.1 and rre_deg(right.T_cand_query, T) < 0.5
    assert right.inlier_count >= 0.8 * free.inlier_count
    assert wrong.inlier_count < 0.5 * right.inlier_count
