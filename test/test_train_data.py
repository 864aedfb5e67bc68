"""Training data: augmentation folded into ground truth, datasets, samplers, overlap."""

import numpy as np
import pytest
from train_helpers import make_run

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import apply, invert, make_transform, random_rotation
from hotfloc_core.preprocess import Preprocessor
from hotfloc_core.train import augmentation as aug
from hotfloc_core.train.datasets import (
    PairBatchSampler,
    SubmapSet,
    batch_masks,
    cap_points,
    find_sessions,
    overlap_ratio,
)


def test_augmentation_ground_truth_is_folded_exactly():
    rng = np.random.default_rng(0)
    query = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    T_cand_query = make_transform(random_rotation(rng, 0.5), rng.normal(0, 3, 3))
    cand = apply(T_cand_query, query.astype(np.float64)).astype(np.float32)
    a = aug.Augmenter(jitter_sigma_m=0.0, max_removal_fraction=0.0, occlusion_prob=0.0)
    q_aug, T_q = a(query, rng)
    c_aug, T_c = a(cand, rng)
    T_gt = aug.fold_into_gt(T_cand_query, T_c, T_q)
    assert np.allclose(apply(T_gt, q_aug.astype(np.float64)), c_aug, atol=1e-3)
    assert not np.allclose(T_q, np.eye(4))


def test_augmentation_ranges_and_determinism():
    pts = np.random.default_rng(1).uniform(-20, 20, (4000, 3)).astype(np.float32)
    a = aug.Augmenter(translation_m=5.0, translation_z_m=0.5, yaw_deg=180.0)
    for seed in range(20):
        out, T = a(pts, np.random.default_rng(seed))
        out2, T2 = a(pts, np.random.default_rng(seed))
        assert np.array_equal(out, out2) and np.array_equal(T, T2)
        assert np.all(np.abs(T[:2, 3]) <= 5.0) and abs(T[2, 3]) <= 0.5
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.isclose(T[2, 2], 1.0)
        # removal <= 20 % and occlusion <= 45 deg of 360 -> at least 0.8 * (1 - 1/8) kept
        assert 0.8 * (1 - 45 / 360) * len(pts) - 50 <= len(out) <= len(pts)


def test_sector_occlusion_removes_one_sector_only():
    rng = np.random.default_rng(2)
    ang = np.linspace(-np.pi, np.pi, 3600, endpoint=False)
    pts = np.c_[10 * np.cos(ang), 10 * np.sin(ang), np.zeros_like(ang)].astype(np.float32)
    out = aug.occlude_sector(pts, rng, 1.0, (np.radians(30), np.radians(30)))
    assert abs(len(out) - 3600 * (330 / 360)) <= 2
    az = np.sort(np.degrees(np.arctan2(out[:, 1], out[:, 0])))
    gaps = np.diff(np.r_[az, az[0] + 360])
    assert np.isclose(gaps.max(), 30.0, atol=0.3)
    assert np.all(np.sort(gaps)[:-1] < 0.2)


def test_jitter_is_clipped():
    pts = np.zeros((1000, 3), np.float32)
    out = aug.jitter(pts, np.random.default_rng(3), 1.0, 0.1)
    assert np.abs(out).max() <= 0.1 + 1e-6 and out.std() > 0.05


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp('worlds')
    return [make_run(root / f'run{s}', seed=s) for s in range(2)]


@pytest.fixture(scope='module')
def submaps(runs, tmp_path_factory):
    pre = Preprocessor(voxel_size_m=0.3, crop_radius_m=15.0, max_points=4000)
    return SubmapSet.load([str(r) for r in runs], pre, tmp_path_factory.mktemp('cache'))


def test_find_sessions_and_worlds(runs):
    s = find_sessions(runs[0])
    assert [p.name for _, p in s] == ['session_00', 'session_01']
    assert len({w for w, _ in s}) == 1
    single = find_sessions(runs[0] / 'folders' / 'session_01')
    assert single[0][0] == s[0][0]          # same world key from a session path
    with pytest.raises(InputError):
        find_sessions(runs[0] / 'folders' / 'session_00' / 'submaps')
    both = find_sessions(runs[0].parent)           # a folder of runs = several worlds
    assert len(both) == 4 and len({w for w, _ in both}) == 2


def test_submap_set_distances_and_cache(submaps, runs, tmp_path_factory):
    assert len(submaps) == 32 and len(np.unique(submaps.world)) == 2
    assert len(submaps.session_names) == 4
    # Across worlds distance is infinite; within a world it is the pose distance.
    assert np.isinf(submaps.distance(np.array(0), np.array(16)))
    assert np.isclose(submaps.distance(np.array(0), np.array(8)), 1.0)    # lateral offset 1 m
    # The ground truth maps query points onto the candidate's points.
    T = submaps.T_cand_query(0, 8)
    assert overlap_ratio(submaps.points[8], submaps.points[0], T, 0.5) > 0.5
    assert overlap_ratio(submaps.points[8], submaps.points[0], invert(T), 0.5) < \
        overlap_ratio(submaps.points[8], submaps.points[0], T, 0.5)


def test_batch_masks():
    d = np.array([[0, 2, 30, np.inf], [2, 0, 10, np.inf], [30, 10, 0, np.inf],
                  [np.inf, np.inf, np.inf, 0]])
    pos, neg = batch_masks(d, 5.0, 20.0)
    assert pos.tolist() == [[False, True, False, False], [True, False, False, False],
                            [False, False, False, False], [False, False, False, False]]
    assert neg[0, 2] and neg[0, 3] and not neg[1, 2] and not neg[0, 0]


def test_pair_sampler_pairs_are_positives(submaps):
    sampler = PairBatchSampler(submaps, batch_pairs=4, positive_radius_m=5.0,
                               negative_radius_m=10.0, registration_pairs=2,
                               registration_radius_m=3.0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        b = sampler.sample(rng)
        assert len(b.indices) == 8
        for k in range(4):
            assert b.pos_mask[2 * k, 2 * k + 1] and b.pos_mask[2 * k + 1, 2 * k]
        assert not (b.pos_mask & b.neg_mask).any() and not b.pos_mask.diagonal().any()
        assert b.registration == [(0, 1), (2, 3)]
        for q, c in b.registration:
            assert submaps.distance(b.indices[q], b.indices[c]) <= 3.0
        assert len(np.unique(submaps.world[b.indices])) <= 2


def test_cap_points():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    out = cap_points(pts, 4, np.random.default_rng(0))
    assert out.shape == (4, 3) and np.all(np.diff(out[:, 0]) > 0)
    assert cap_points(pts, 20, np.random.default_rng(0)) is pts


def test_csv_log_appends_resumes_truncates_and_widens(tmp_path):
    from hotfloc_core.train.curves import CsvLog, read_csv

    log = CsvLog(tmp_path / 'log.csv')
    for s in range(1, 4):
        log.write({'global_step': s, 'loss': 1.0 / s})
    again = CsvLog(tmp_path / 'log.csv')            # a resumed run keeps the header
    again.truncate_after(2)
    again.write({'global_step': 3, 'loss': 0.5, 'extra': 7})
    rows = read_csv(tmp_path / 'log.csv')
    assert [r['global_step'] for r in rows] == ['1', '2', '3']
    assert rows[-1]['extra'] == '7' and rows[0]['extra'] == '' and rows[-1]['loss'] == '0.5'


def test_hard_negative_batches_pack_anchors_just_beyond_the_negative_radius(submaps):
    def nearest_negative(hard):
        sampler = PairBatchSampler(submaps, batch_pairs=4, positive_radius_m=1.5,
                                   negative_radius_m=3.0, hard_negatives=hard)
        rng = np.random.default_rng(1)
        out = []
        for _ in range(30):
            b = sampler.sample(rng)
            anchors = b.indices[0::2]
            d = submaps.distance(anchors[:, None], anchors[None, :])
            same_world = np.isfinite(d) & ~np.eye(len(anchors), dtype=bool)
            if hard:
                assert (d[same_world] >= 3.0).all()      # anchors are each other's negatives
            for k in range(4):
                assert b.pos_mask[2 * k, 2 * k + 1]
            dn = np.where(b.neg_mask, submaps.distance(b.indices[:, None], b.indices[None, :]),
                          np.inf).min(1)
            out.append(dn[np.isfinite(dn)])
        return float(np.median(np.concatenate(out)))

    assert nearest_negative(True) < nearest_negative(False)
