"""Localiser pipeline logic with stand-in stages (no trained weights needed).

The stand-ins are deterministic: the 'network' encodes a cloud's first point as its descriptor,
the 'registration' returns a per-candidate transform and inlier count set by each test.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from hotfloc_core.errors import InputError, RegistrationError
from hotfloc_core.geometry import axis_angle_to_matrix, make_transform, rotation_z, rre_deg
from hotfloc_core.localiser import (
    Localiser,
    RefineSettings,
    covariance_to_map,
    estimate_pose,
)
from hotfloc_core.types import Encoding, LevelFeatures, RegistrationResult, Submap

D = 8


def levels_for(tag: int, n: int = 5) -> list[LevelFeatures]:
    """One-level features whose feats carry ``tag`` (the map index) in column 0."""
    feats = torch.zeros(n, 4)
    feats[:, 0] = tag
    return [LevelFeatures(torch.zeros(n, 3), feats, torch.full((n,), -1), torch.zeros(n).long())]


class FakeRegistration:
    fine_level = 0
    acceptance_radius_m = 2.0

    def __init__(self):
        self.table: dict[int, tuple[np.ndarray, int, float]] = {}
        self.corr: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # correspondence sets
        self.calls: list[int] = []

    def register(self, q_levels, c_levels) -> RegistrationResult:
        tag = int(c_levels[0].feats[0, 0])
        self.calls.append(tag)
        if tag not in self.table:
            raise RegistrationError('no correspondences')
        T, inliers, ratio = self.table[tag]
        cov = np.diag([0.04, 0.01, 0.09, 1e-4, 2e-4, 3e-4])
        corr_q, corr_c = self.corr.get(tag, (None, None))
        return RegistrationResult(T, inliers, ratio, 100, ratio, cov, corr_q, corr_c)


class FakeNetwork:
    def __init__(self):
        self.registration = FakeRegistration()
        self.encode_calls = 0

    def encode(self, clouds):
        self.encode_calls += 1
        c = clouds[0]
        desc = torch.zeros(1, D)
        desc[0, int(c[0, 0]) % D] = 1.0
        lv = levels_for(-1, len(c))[0]
        return Encoding([lv], desc)

    def fingerprint(self):
        return 'fake'


class FakeDatabase:
    """M entries on a line 10 m apart; descriptor = one-hot of index % D."""

    def __init__(self, m: int = 6, yaw: float = 0.0):
        self.T = [make_transform(rotation_z(yaw), [10.0 * i, 0.0, 0.0]) for i in range(m)]
        self.desc = np.eye(D, dtype=np.float32)[np.arange(m) % D]
        self.m = m

    def __len__(self):
        return self.m

    def search(self, desc, k):
        s = self.desc @ np.asarray(desc, np.float32)
        order = np.argsort(-s, kind='stable')[:k]
        return order.astype(np.int64), s[order]

    def levels(self, i, device='cpu'):
        return levels_for(i)

    def pose(self, i):
        return self.T[i]

    def stamp(self, i):
        return 1000 + i


class ReverseReranker:
    """Reverses the retrieval order; scores (input order) rise from 0.5 to 1."""

    name = 'rev'

    def rerank(self, q, cands, scores):
        k = len(cands)
        return np.arange(k - 1, -1, -1), np.linspace(0.5, 1.0, k)


class IdentityReranker:
    name = 'none'

    def rerank(self, q, cands, scores):
        return np.arange(len(cands)), np.asarray(scores, np.float64)


def make(db=None, **kw):
    """A localiser on fakes; these tests exercise the first-passing policy unless they ask."""
    net = FakeNetwork()
    policy = {'max_registrations': 3, 'selection': 'first_passing',
              'refine': RefineSettings(candidates=0), 'candidate_cache': 0,
              'max_yaw_flatness': 0.0, **kw}   # fake levels have no geometry to turn
    loc = Localiser(net, db or FakeDatabase(), {'none': IdentityReranker(),
                                               'rev': ReverseReranker()},
                    preprocessor=lambda p: np.asarray(p, np.float32), default_reranker='none',
                    top_k=4, min_inliers=10, min_inlier_ratio=0.1, **policy)
    return loc, net


def test_constructor_defaults_are_the_config_defaults():
    """One source of defaults: a hand-built Localiser behaves like the node's default config."""
    from hotfloc_core.config import HotflocConfig

    cfg = HotflocConfig()
    loc = Localiser(FakeNetwork(), FakeDatabase(), {'msgv': IdentityReranker()},
                    preprocessor=lambda p: p)
    assert (loc.top_k, loc.default_reranker) == (cfg.retrieval.top_k, cfg.reranker)
    a = cfg.accept
    assert (loc.max_registrations, loc.selection, loc.min_inliers, loc.min_inlier_ratio,
            loc.min_rerank_score, loc.confident_inliers, loc.free_registrations,
            loc.promising_inliers, loc.continue_inliers, loc.agree_inliers, loc.agree_m,
            loc.agree_deg, loc.max_yaw_flatness, loc.flatness_yaw_deg, loc.flatness_radius_m,
            loc.confirm_neighbour) == (
        a.max_registrations, a.selection, a.min_inliers, a.min_inlier_ratio,
        a.min_rerank_score, a.confident_inliers, a.free_registrations, a.promising_inliers,
        a.continue_inliers, a.agree_inliers, a.agree_m, a.agree_deg, a.max_yaw_flatness,
        a.flatness_yaw_deg, a.flatness_radius_m, a.confirm_neighbour)
    assert loc.refine == RefineSettings.from_config(cfg.refine)
    assert loc.candidate_cache.size == cfg.runtime.candidate_cache


def submap(first_x: float, stamp: int = 7) -> Submap:
    pts = np.zeros((20, 3), np.float32)
    pts[0, 0] = first_x
    return Submap(pts, stamp)


def test_accepts_first_candidate_passing_gates_and_composes_pose():
    loc, net = make()
    T_cq = make_transform(axis_angle_to_matrix([0, 0, 0.3]), [1.0, 2.0, 0.5])
    net.registration.table = {2: (np.eye(4), 3, 0.5),         # too few inliers
                              0: (T_cq, 50, 0.4)}
    res = loc.localise(submap(2.0))      # descriptor one-hot 2 -> retrieval top-1 = entry 2
    assert [c.index for c in res.candidates][0] == 2
    assert net.registration.calls == [2, 0]   # re-ranked order 2, 0, 1, 3 (ties stable)
    assert res.accepted and res.matched_index == 0
    np.testing.assert_allclose(res.T_map_query, loc.database.pose(0) @ T_cq)
    assert res.stamp_ns == 7 and res.reason == ''
    for stage in ('preprocess', 'encode', 'retrieve', 'rerank', 'register', 'total'):
        assert res.timings_ms[stage] >= 0.0
    parts = sum(res.timings_ms[s] for s in ('preprocess', 'encode', 'retrieve', 'rerank',
                                           'register'))
    assert res.timings_ms['total'] >= parts - 1e-6


def test_rejection_keeps_first_attempt_and_reasons():
    loc, net = make(max_registrations=2)
    net.registration.table = {2: (np.eye(4), 3, 0.5), 0: (np.eye(4), 40, 0.01),
                              1: (np.eye(4), 99, 0.9)}
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0]   # the third candidate is never tried
    assert not res.accepted and res.T_map_query is None and res.covariance is None
    assert res.matched_index == 2 and res.registration.inlier_count == 3
    assert 'inliers 3 < 10' in res.reason and 'inlier ratio 0.010' in res.reason
    np.testing.assert_allclose(estimate_pose(res, loc.database), loc.database.pose(2))


def test_most_inliers_registers_all_and_keeps_the_best_passing_one():
    loc, net = make(max_registrations=4, selection='most_inliers')
    T_best = make_transform(rotation_z(0.2), [1.0, 0.0, 0.0])
    net.registration.table = {2: (np.eye(4), 40, 0.5), 0: (np.eye(4), 500, 0.01),  # fails ratio
                              1: (T_best, 90, 0.5), 3: (np.eye(4), 90, 0.5)}       # tie: rank
    res = loc.localise(submap(2.0))      # re-ranked order 2, 0, 1, 3
    assert net.registration.calls == [2, 0, 1, 3]
    assert res.accepted and res.matched_index == 1 and res.registration.inlier_count == 90
    np.testing.assert_allclose(res.T_map_query, loc.database.pose(1) @ T_best)
    loc.min_inliers = 100                # nothing passes: settle on the most inliers (entry 0)
    res = loc.localise(submap(2.0))
    assert not res.accepted and res.matched_index == 0 and res.registration.inlier_count == 500
    assert res.reason.count('inliers') >= 3
    loc.min_inliers = 10
    loc.confident_inliers = 40           # 2 (40 inliers, passes) is confident: stop there
    res = loc.localise(submap(2.0))
    assert res.accepted and res.matched_index == 2 and net.registration.calls[-1] == 2
    loc.confident_inliers, loc.min_inliers = 0, 100
    loc.selection = 'first_passing'      # the old policy settles on the first attempt
    assert loc.localise(submap(2.0)).matched_index == 2
    with pytest.raises(InputError, match='selection'):
        make(selection='best')


def _corr_set(T: np.ndarray, n_in: int, n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """n correspondences of which the first n_in agree with T (the rest 10 m off)."""
    src = np.random.default_rng(n_in).uniform(-20, 20, (n, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    dst[n_in:] += 10.0
    return src, dst


def test_refinement_selects_on_recounted_inliers_among_the_refined():
    loc, net = make(max_registrations=4, selection='most_inliers',
                    refine=RefineSettings(candidates=2))
    T = make_transform(rotation_z(0.1), [0.5, 0.0, 0.0])
    # LGR inlier counts say 0 > 1 > 3 > 2; recounted under the (unchanged) pose: 0 has 5.
    net.registration.table = {0: (T, 90, 0.5), 1: (T, 80, 0.5), 3: (T, 70, 0.5),
                              2: (T, 60, 0.5)}
    net.registration.corr = {0: _corr_set(T, 5), 1: _corr_set(T, 40), 3: _corr_set(T, 95),
                             2: _corr_set(T, 99)}
    res = loc.localise(submap(2.0))      # re-ranked order 2, 0, 1, 3
    assert net.registration.calls == [2, 0, 1, 3]
    assert res.accepted and res.matched_index == 1 and res.registration.refined
    assert res.registration.inlier_count == 40
    loc.refine = RefineSettings(candidates=4)     # all refined: entry 2 (99 recounted) wins
    assert loc.localise(submap(2.0)).matched_index == 2
    loc.refine = RefineSettings(candidates=0)     # off: LGR counts, entry 0 (90) wins
    res = loc.localise(submap(2.0))
    assert res.matched_index == 0 and not res.registration.refined
    loc.refine = RefineSettings(candidates=1)     # only entry 0 refined: 5 inliers, rejected
    loc.min_inliers = 10
    res = loc.localise(submap(2.0))
    assert not res.accepted and res.matched_index == 0
    assert 'not among the 1 refined' in res.reason and 'inliers 5 < 10' in res.reason
    loc.selection = 'first_passing'               # each attempt refined before its gate
    res = loc.localise(submap(2.0))
    assert res.accepted and res.matched_index == 2 and res.registration.inlier_count == 99


def test_adaptive_stops_at_the_first_passing_and_gives_up_without_a_promising_attempt():
    loc, net = make(max_registrations=4, selection='adaptive', free_registrations=2,
                    promising_inliers=40, continue_inliers=40,
                    refine=RefineSettings(candidates=1))
    T = make_transform(rotation_z(0.1), [0.5, 0.0, 0.0])
    # re-ranked order 2, 0, 1, 3; entry 2 weak, entry 0 passes
    net.registration.table = {2: (T, 12, 0.05), 0: (T, 60, 0.5), 1: (T, 90, 0.5),
                              3: (T, 95, 0.5)}
    net.registration.corr = {0: _corr_set(T, 55)}
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0]          # stops at the first passing attempt
    assert res.accepted and res.matched_index == 0
    assert res.registration.refined and res.registration.inlier_count == 55  # promising: ICP
    # nothing promising in the first two (all < 40 head inliers): the rest is never tried
    net.registration.calls.clear()
    net.registration.table.update({2: (T, 12, 0.5), 0: (T, 30, 0.5)})
    loc.min_inliers = 35
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0] and not res.accepted
    assert 'stopped after 2 attempts' in res.reason
    assert res.matched_index == 0 and res.registration.inlier_count == 30   # most inliers
    assert not res.registration.refined              # not promising: not refined
    # the settled attempt is a near miss when it has agree_inliers and passes the other gates
    loc.agree_inliers = 25
    res = loc.localise(submap(2.0))
    T_map = loc.database.pose(0) @ T
    assert res.near_miss is not None and np.allclose(res.near_miss[0], T_map)
    assert np.allclose(res.near_miss[1], covariance_to_map(
        np.diag([0.04, 0.01, 0.09, 1e-4, 2e-4, 3e-4]), loc.database.pose(0)))
    loc.agree_inliers = 31
    assert loc.localise(submap(2.0)).near_miss is None              # 30 < 31: not a near miss
    # a near miss (promising, gated out by the ratio) keeps the search going past the free two
    net.registration.calls.clear()
    net.registration.table.update({0: (T, 45, 0.01), 1: (T, 20, 0.5)})
    net.registration.corr = {}
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0, 1, 3]
    assert res.accepted and res.matched_index == 3
    # ... unless it has fewer than continue_inliers
    net.registration.calls.clear()
    loc.continue_inliers = 46
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0] and not res.accepted
    assert 'stopped after 2 attempts: none had 46 inliers' in res.reason


def test_adaptive_accepts_two_near_misses_that_agree_on_the_map_pose():
    loc, net = make(max_registrations=4, selection='adaptive', free_registrations=2,
                    promising_inliers=40, agree_inliers=40, agree_m=1.0, agree_deg=2.0)
    loc.min_inliers = 70
    # map entries lie at x = 10 i; the query is at x = 5: entry 2 sees it at -15, entry 0 at +5
    at = {i: make_transform(np.eye(3), [5.0 - 10.0 * i, 0.0, 0.0]) for i in range(4)}
    net.registration.table = {2: (at[2], 50, 0.5), 0: (at[0], 60, 0.5), 1: (at[1], 45, 0.01),
                              3: (at[3], 90, 0.5)}
    res = loc.localise(submap(2.0))                  # re-ranked order 2, 0, 1, 3
    assert net.registration.calls == [2, 0]          # neither passes 70, but they agree
    assert res.accepted and res.matched_index == 0 and res.registration.inlier_count == 60
    np.testing.assert_allclose(res.T_map_query[:3, 3], [5.0, 0.0, 0.0])
    # 3 m apart: no agreement; entry 1 agrees but fails the ratio gate; entry 3 passes alone
    net.registration.calls.clear()
    net.registration.table[0] = (make_transform(np.eye(3), [8.0, 0.0, 0.0]), 60, 0.5)
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0, 1, 3] and res.matched_index == 3
    loc.agree_inliers = 0                            # off: the agreeing pair is not enough
    net.registration.calls.clear()
    net.registration.table.update({0: (at[0], 60, 0.5), 3: (at[3], 20, 0.5)})
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0, 1, 3] and not res.accepted


def test_adaptive_accepts_a_near_miss_that_the_odometry_prior_confirms_at_once():
    from hotfloc_core.odometry_gate import OdometryPrior

    loc, net = make(max_registrations=4, selection='adaptive', free_registrations=2,
                    promising_inliers=40, continue_inliers=20, agree_inliers=40, agree_m=1.0,
                    agree_deg=2.0)
    loc.min_inliers = 70
    at = {i: make_transform(np.eye(3), [5.0 - 10.0 * i, 0.0, 0.0]) for i in range(4)}
    net.registration.table = {2: (at[2], 50, 0.5), 0: (at[0], 30, 0.5), 1: (at[1], 45, 0.5),
                              3: (at[3], 90, 0.5)}

    def prior(x, tol_m=1.0):
        return OdometryPrior(0, make_transform(np.eye(3), [x, 0.0, 0.0]), np.eye(4), tol_m,
                             3.0, 2.0)

    # no prior: entry 2 (50) is a near miss, 0 is weak, entry 1 (45) agrees with 2: the pair
    res = loc.localise(submap(2.0))                  # re-ranked order 2, 0, 1, 3
    assert net.registration.calls == [2, 0, 1] and res.matched_index == 2
    assert res.accepted and not res.odometry_confirmed
    assert res.work['registrations'] == 3         # counted per query, for the benchmarks
    # the odometry puts the robot within 1 m of entry 2's pose: accepted after one attempt
    net.registration.calls.clear()
    res = loc.localise(submap(2.0), prior=prior(5.6))
    assert net.registration.calls == [2] and res.accepted and res.odometry_confirmed
    assert res.work['registrations'] == 1
    assert res.matched_index == 2 and res.registration.inlier_count == 50
    np.testing.assert_allclose(res.T_map_query[:3, 3], [5.0, 0.0, 0.0])
    # a prediction 1.5 m off confirms nothing: the search goes on as without it
    net.registration.calls.clear()
    res = loc.localise(submap(2.0), prior=prior(6.5))
    assert net.registration.calls == [2, 0, 1] and not res.odometry_confirmed
    # an attempt below agree_inliers is no near miss, however close to the prediction: the
    # first near miss that the prior confirms is entry 1's
    net.registration.calls.clear()
    net.registration.table[2] = (at[2], 39, 0.5)
    res = loc.localise(submap(2.0), prior=prior(5.0))
    assert net.registration.calls == [2, 0, 1] and res.matched_index == 1
    assert res.odometry_confirmed
    # nor is one that fails another gate (the inlier ratio)
    net.registration.calls.clear()
    net.registration.table[2] = (at[2], 50, 0.001)
    res = loc.localise(submap(2.0), prior=prior(5.0))
    assert net.registration.calls == [2, 0, 1] and res.matched_index == 1
    # the other selections ignore the prior
    net.registration.table[2] = (at[2], 50, 0.5)
    loc.selection = 'first_passing'
    res = loc.localise(submap(2.0), prior=prior(5.0))
    assert res.matched_index == 3 and not res.odometry_confirmed


def test_registration_errors_are_reasons_not_crashes():
    loc, net = make()
    res = loc.localise(submap(3.0))           # empty table: every register() raises
    assert not res.accepted and res.registration is None and res.matched_index is None
    assert res.reason.count('no correspondences') == 3
    assert estimate_pose(res, loc.database) is None


def test_reranker_order_and_scores_follow_candidates():
    loc, net = make()
    net.registration.table = {i: (np.eye(4), 50, 0.5) for i in range(6)}
    res = loc.localise(submap(2.0), reranker='rev')
    retrieval = loc.localise(submap(2.0), reranker='none').candidates
    assert [c.index for c in res.candidates] == [c.index for c in retrieval][::-1]
    assert [c.rerank_score for c in res.candidates] == pytest.approx([1.0, 5 / 6, 2 / 3, 0.5])
    assert res.matched_index == res.candidates[0].index
    assert all(c.rerank_score is None for c in retrieval)
    with pytest.raises(InputError):
        loc.localise(submap(2.0), reranker='msgv')


def test_min_rerank_score_gate():
    loc, net = make(min_rerank_score=0.9, max_registrations=2)
    net.registration.table = {i: (np.eye(4), 50, 0.5) for i in range(6)}
    res = loc.localise(submap(2.0), reranker='rev')
    assert res.accepted and res.matched_index == res.candidates[0].index
    loc.min_rerank_score = 1.5
    res = loc.localise(submap(2.0), reranker='rev')
    assert not res.accepted and 'rerank score' in res.reason


def test_shared_encoding_across_rerankers():
    loc, net = make()
    net.registration.table = {i: (np.eye(4), 50, 0.5) for i in range(6)}
    q = loc.encode(submap(1.0), keep_points=True)
    a = loc.localise_encoded(q, 'none')
    b = loc.localise_encoded(q, 'rev')
    assert net.encode_calls == 1 and q.points.shape == (20, 3)
    assert a.timings_ms['encode'] == b.timings_ms['encode'] == q.timings_ms['encode']


def test_covariance_rotated_into_map_frame():
    cov = np.diag([4.0, 1.0, 0.25, 0.1, 0.2, 0.3])
    T = make_transform(rotation_z(np.pi / 2), [5.0, 0, 0])
    out = covariance_to_map(cov, T)
    np.testing.assert_allclose(np.diag(out), [1.0, 4.0, 0.25, 0.2, 0.1, 0.3], atol=1e-12)
    np.testing.assert_allclose(out, out.T)
    loc, net = make(db=FakeDatabase(yaw=np.pi / 2))
    net.registration.table = {2: (np.eye(4), 50, 0.5)}
    res = loc.localise(submap(2.0))
    np.testing.assert_allclose(np.diag(res.covariance)[:2], [0.01, 0.04], atol=1e-12)


def test_swap_database_is_atomic_under_concurrent_localise():
    loc, net = make()
    net.registration.table = {i: (np.eye(4), 50, 0.5) for i in range(8)}
    other = FakeDatabase(m=8)
    for i in range(8):
        other.T[i] = make_transform(np.eye(3), [0.0, 100.0 + i, 0.0])
    errors, ys = [], []

    def worker():
        try:
            for _ in range(30):
                r = loc.localise(submap(2.0))
                ys.append(r.T_map_query[1, 3])
        except Exception as exc:  # noqa: BLE001 - the test reports anything
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    old = loc.swap_database(other)
    for t in threads:
        t.join()
    assert not errors
    assert len(old) == 6 and loc.database is other
    # every pose came wholly from one map: y is 0 (old) or 100 + index (new)
    assert all(y == 0.0 or y >= 100.0 for y in ys)
    assert loc.localise(submap(2.0)).T_map_query[1, 3] >= 100.0


def test_bad_input_raises_input_error():
    def strict(points):
        if len(points) < 50:
            raise InputError('too few points')
        return points

    loc, _ = make()
    loc.preprocessor = strict
    with pytest.raises(InputError):
        loc.localise(submap(1.0))


def test_polar_yaw_start_is_the_rolled_maps_yaw():
    from hotfloc_core.model.polar import polar_yaw_start

    cand = torch.rand(3, 4, 60, generator=torch.Generator().manual_seed(0))
    for k in (0, 7, 45):
        T = polar_yaw_start(torch.roll(cand, k, -1), cand)
        assert np.allclose(T, make_transform(rotation_z(-2 * np.pi * k / 60), [0, 0, 0]))
        assert T.dtype == np.float64


def _polar_fakes(cand_xyz: np.ndarray, query_xyz: np.ndarray, cand_map: torch.Tensor):
    """(database class, network class) of fakes whose map entry has ``cand_xyz`` as its one
    level and ``cand_map`` as its polar map, and whose query has ``query_xyz`` and that map
    rolled by 8 sectors."""

    class PolarDatabase(FakeDatabase):
        def levels(self, i, device='cpu'):
            lv = levels_for(i, len(cand_xyz))[0]
            return [LevelFeatures(torch.from_numpy(cand_xyz).float(), lv.feats, lv.parent,
                                  lv.batch)]

        def polar_maps(self, indices):
            return cand_map.numpy()[None].repeat(len(indices), 0)

    class PolarNetwork(FakeNetwork):
        def encode(self, clouds):
            enc = super().encode(clouds)
            q = LevelFeatures(torch.from_numpy(query_xyz).float(),
                              torch.zeros(len(query_xyz), 4), torch.full((len(query_xyz),), -1),
                              torch.zeros(len(query_xyz)).long())
            return Encoding([q], enc.global_desc, torch.roll(cand_map, 8, -1)[None])

    return PolarDatabase, PolarNetwork


def test_a_failed_head_pose_is_recovered_from_the_polar_yaw():
    """The head's pose is 90 deg off with few inliers; the polar maps say the query is the
    candidate turned by 48 deg: ICP from that yaw finds the pose, the recount on the head's
    correspondences passes the gate and the localiser publishes the right pose. Without the
    polar yaw (refine.polar_yaw off) the same query stays silent."""
    rng = np.random.default_rng(3)
    yaw = -2 * np.pi * 8 / 60                                 # the maps rolled by 8 sectors
    T_true = make_transform(rotation_z(yaw), [0.6, -0.4, 0.0])
    trunks = rng.uniform(-25, 25, (40, 2))
    cand_xyz = np.concatenate([np.c_[np.repeat(trunks, 12, 0) + rng.normal(0, 0.1, (480, 2)),
                                     rng.uniform(0, 8, 480)],
                               np.c_[rng.uniform(-25, 25, (300, 2)), np.zeros(300)]])
    query_xyz = (cand_xyz - T_true[:3, 3]) @ T_true[:3, :3]    # T_true maps query -> cand
    cand_map = torch.rand(2, 4, 60, generator=torch.Generator().manual_seed(1))

    PolarDatabase, PolarNetwork = _polar_fakes(cand_xyz, query_xyz, cand_map)

    net = PolarNetwork()
    loc = Localiser(net, PolarDatabase(), {'none': IdentityReranker()},
                    preprocessor=lambda p: np.asarray(p, np.float32), default_reranker='none',
                    top_k=1, min_inliers=50, min_inlier_ratio=0.1, max_registrations=1,
                    selection='adaptive', free_registrations=1, promising_inliers=40,
                    refine=RefineSettings(candidates=1), candidate_cache=0)
    wrong = make_transform(rotation_z(yaw + np.pi / 2), [3.0, 1.0, 0.0])
    src = query_xyz[::7]
    dst = src @ T_true[:3, :3].T + T_true[:3, 3]
    net.registration.table = {0: (wrong, 20, 0.2)}
    net.registration.corr = {0: (src, dst)}
    res = loc.localise(submap(0.0))
    assert res.accepted and res.registration.refined
    assert res.registration.inlier_count == len(src)
    T_est = loc.database.pose(0) @ res.registration.T_cand_query
    assert np.allclose(T_est, loc.database.pose(0) @ T_true, atol=0.05)
    loc.refine = RefineSettings(candidates=1, polar_yaw=False)
    res = loc.localise(submap(0.0))
    assert not res.accepted and res.registration.inlier_count == 20


class _GeoNetwork(FakeNetwork):
    """FakeNetwork whose query level holds the cloud's own points (for the geometric checks)."""

    def encode(self, clouds):
        enc = super().encode(clouds)
        c = torch.as_tensor(clouds[0], dtype=torch.float32)
        lv = enc.levels[0]
        return Encoding([LevelFeatures(c, lv.feats, lv.parent, lv.batch)], enc.global_desc)


def _ring_points():
    pts = []
    for r in np.arange(3.0, 25.0, 2.0):
        a = np.arange(0, 2 * np.pi, 0.5 / r)
        pts.append(np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)]))
    return np.concatenate(pts)


def _trunk_points(seed):
    xy = np.random.default_rng(seed).uniform(-20, 20, (30, 2))
    z = np.arange(0.5, 6.0, 0.3)
    return np.concatenate([np.column_stack([np.repeat(p[None], len(z), 0), z]) for p in xy])


def test_a_pose_resting_on_ground_rings_is_refused_and_the_next_candidate_taken():
    """Map entry 0 shares only the sweep's ground rings with the query (another place: its
    trunks are elsewhere), entry 1 the rings and the trunks: both register at the identity with
    100 inliers, the yaw-flatness gate refuses entry 0 and the adaptive loop accepts entry 1."""
    rings, trunks = _ring_points(), _trunk_points(3)
    geo = {0: np.concatenate([rings, _trunk_points(4)]), 1: np.concatenate([rings, trunks])}

    class GeoDatabase(FakeDatabase):
        def levels(self, i, device='cpu'):
            lv = levels_for(i)[0]
            xyz = torch.as_tensor(geo.get(i, rings), dtype=torch.float32)
            n = len(xyz)
            return [LevelFeatures(xyz, lv.feats[:1].expand(n, -1), torch.full((n,), -1),
                                  torch.zeros(n).long())]

    query = np.concatenate([np.zeros((1, 3)), rings, trunks]).astype(np.float32)
    for max_flat, expect in ((0.8, 1), (0.0, 0)):
        net = _GeoNetwork()
        loc = Localiser(net, GeoDatabase(), {'none': IdentityReranker()},
                        preprocessor=lambda p: np.asarray(p, np.float32),
                        default_reranker='none', top_k=4, min_inliers=10,
                        min_inlier_ratio=0.1, selection='adaptive',
                        refine=RefineSettings(candidates=0), candidate_cache=0,
                        max_yaw_flatness=max_flat)
        net.registration.table = {0: (np.eye(4), 100, 0.5), 1: (np.eye(4), 100, 0.5)}
        res = loc.localise(Submap(query, 7))
        assert res.accepted and res.matched_index == expect, (max_flat, res.reason)
        if max_flat:
            assert net.registration.calls == [0, 1]
            assert res.registration.yaw_flatness < 0.8


def test_a_flat_pose_at_a_wrong_yaw_is_replaced_from_the_polar_yaw():
    """A single sweep's rings hold the head 60 deg off at the right place with 100 ring
    inliers: that pose passes the inlier gate but is flat, so the polar yaw start is tried,
    its ICP lands on the true pose (its 80 trunk correspondences recounted) and that is
    published. With the flatness gate off the wrong pose is published instead."""
    rng = np.random.default_rng(4)
    yaw = -2 * np.pi * 8 / 60
    T_true = make_transform(rotation_z(yaw), [0.5, -0.3, 0.0])
    rings = _ring_points()
    trunks = _trunk_points(5)
    cand_xyz = np.concatenate([rings, trunks])
    query_xyz = (cand_xyz - T_true[:3, 3]) @ T_true[:3, :3]     # T_true maps query -> cand
    cand_map = torch.rand(2, 4, 60, generator=torch.Generator().manual_seed(2))
    T_wrong = T_true @ make_transform(rotation_z(np.radians(60.0)), [0.0, 0.0, 0.0])
    n_ring = len(rings)
    ring_src = query_xyz[:n_ring][rng.choice(n_ring, 100, replace=False)]
    trunk_src = query_xyz[n_ring:][rng.choice(len(trunks), 80, replace=False)]
    src = np.concatenate([ring_src, trunk_src])
    dst = np.concatenate([ring_src @ T_wrong[:3, :3].T + T_wrong[:3, 3],
                          trunk_src @ T_true[:3, :3].T + T_true[:3, 3]])

    PolarDatabase, PolarNetwork = _polar_fakes(cand_xyz, query_xyz, cand_map)

    outcomes = {}
    for max_flat in (0.8, 0.0):
        net = PolarNetwork()
        loc = Localiser(net, PolarDatabase(), {'none': IdentityReranker()},
                        preprocessor=lambda p: np.asarray(p, np.float32),
                        default_reranker='none', top_k=1, min_inliers=50, min_inlier_ratio=0.1,
                        max_registrations=1, selection='adaptive', free_registrations=1,
                        promising_inliers=40, refine=RefineSettings(candidates=1),
                        candidate_cache=0, max_yaw_flatness=max_flat)
        net.registration.table = {0: (T_wrong, 100, 0.5)}
        net.registration.corr = {0: (src, dst)}
        res = loc.localise(submap(0.0))
        T_est = None if not res.accepted else res.T_map_query
        outcomes[max_flat] = (res.accepted, T_est, res.registration)
    ok, T_est, reg = outcomes[0.8]
    assert ok and rre_deg(T_est, loc.database.pose(0) @ T_true) < 2.0
    assert reg.yaw_flatness < 0.8 and reg.inlier_count >= 50
    ok, T_est, _ = outcomes[0.0]
    assert ok and rre_deg(T_est, loc.database.pose(0) @ T_true) > 30.0


def test_candidate_tree_and_fitness_grid_are_built_once_per_cached_entry():
    """ICP, the fitness search and the yaw-flatness check of every query registered against a
    cached map entry share one cKDTree and one occupancy grid (built on first use)."""
    from hotfloc_core.model.fitness_search import FitnessSearch

    class PreparingRegistration(FakeRegistration):
        def __init__(self):
            super().__init__()
            self.prepared = 0

        def prepare(self, levels):
            self.prepared += 1
            return {}

    loc, net = make(candidate_cache=4)
    net.registration = PreparingRegistration()
    db = loc.database
    levels = loc.candidate_cache.levels(db, 2, 'cpu')
    levels[0].xyz[:] = torch.arange(15, dtype=torch.float32).view(5, 3)
    search = FitnessSearch()
    tree, grid = loc._cand_geometry(levels, db, 2, search)
    again = loc._cand_geometry(levels, db, 2, search)
    assert again[0] is tree and again[1] is grid and net.registration.prepared == 1
    assert tree.n == 5 and grid.grid.any()
    assert loc._cand_geometry(levels, db, 2)[1] is None        # no search: no grid
    uncached, _ = make(candidate_cache=0)
    assert uncached._cand_geometry(levels, db, 2, search)[0] is not \
        uncached._cand_geometry(levels, db, 2, search)[0]


def test_evaluation_localises_with_the_default_reranker_first():
    """`hotfloc evaluate --reranker all` times the default re-ranker as the node runs it: first
    on each query, before the others reuse what it prepared; records keep the asked order."""
    from hotfloc_core.eval.runner import run_evaluation

    loc, _ = make()
    loc.default_reranker = 'rev'
    order = []
    inner = loc.localise_encoded

    def spy(query, name=None, **kw):
        order.append(name)
        return inner(query, name, **kw)

    loc.localise_encoded = spy
    queries = [(submap(float(x), stamp=x), np.eye(4)) for x in (1, 2)]
    run = run_evaluation(loc, queries, ['none', 'rev'], progress=False)
    assert order == ['rev', 'none', 'rev', 'none']
    assert list(run.records) == ['none', 'rev'] and len(run.records['none']) == 2


def test_adaptive_registers_the_neighbour_of_a_near_miss_next_when_asked():
    """confirm_neighbour: the strongest near miss of the first two attempts puts the query at
    x = 41; the map entry nearest that (entry 4, x = 40, not among the 4 retrieved) is
    registered next and confirms it."""
    loc, net = make(max_registrations=4, selection='adaptive', free_registrations=2,
                    promising_inliers=40, agree_inliers=40, agree_m=1.0, agree_deg=2.0,
                    confirm_neighbour=True)
    loc.min_inliers = 70
    at = {i: make_transform(np.eye(3), [41.0 - 10.0 * i, 0.0, 0.0]) for i in range(6)}
    far = make_transform(np.eye(3), [100.0, 0.0, 0.0])
    net.registration.table = {2: (at[2], 50, 0.5), 4: (at[4], 45, 0.5), 0: (far, 42, 0.5),
                              1: (far, 41, 0.5), 3: (far, 43, 0.5)}
    res = loc.localise(submap(2.0))                  # re-ranked order 2, 0, 1, 3
    assert net.registration.calls == [2, 0, 4]       # 0: a weaker near miss elsewhere
    assert res.accepted and res.matched_index == 2
    np.testing.assert_allclose(res.T_map_query[:3, 3], [41.0, 0.0, 0.0])
    net.registration.calls.clear()
    loc.confirm_neighbour = False                    # off: the retrieved order only
    res = loc.localise(submap(2.0))
    assert net.registration.calls == [2, 0, 1, 3] and not res.accepted


class GuidedFakeRegistration(FakeRegistration):
    """``register(guide=...)`` answers from ``guided_table`` (marked guided), else as its base."""

    def __init__(self):
        super().__init__()
        self.guided_table: dict[int, tuple[np.ndarray, int]] = {}
        self.guides: list[int] = []

    def register(self, q_levels, c_levels, guide=None, guide_radius_m=6.0):
        if guide is None:
            return super().register(q_levels, c_levels)
        tag = int(c_levels[0].feats[0, 0])
        self.guides.append(tag)
        T, inliers = self.guided_table[tag]
        cov = np.diag([0.04, 0.01, 0.09, 1e-4, 2e-4, 3e-4])
        return RegistrationResult(T, inliers, 0.5, 300, 0.5, cov, guided=True)


class PolarFakeNetwork(FakeNetwork):
    """A polar map whose sector columns are seen with ``coverage`` (norms 1 on that share)."""

    def __init__(self, coverage: float):
        super().__init__()
        self.registration = GuidedFakeRegistration()
        self.coverage = coverage

    def encode(self, clouds):
        enc = super().encode(clouds)
        pm = torch.zeros(1, 2, 3, 20)
        pm[0, 0, 0, :round(20 * self.coverage)] = 1.0
        return Encoding(enc.levels, enc.global_desc, pm)


def test_partial_views_get_pose_guided_attempts_that_count_only_towards_agreement():
    loc, _ = make(max_registrations=4, selection='adaptive', free_registrations=2,
                  promising_inliers=40, continue_inliers=40, agree_inliers=40, agree_m=1.0,
                  agree_deg=2.0, confirm_neighbour=False)
    loc.min_inliers = 70
    at = {i: make_transform(np.eye(3), [5.0 - 10.0 * i, 0.0, 0.0]) for i in range(4)}
    wrong = make_transform(rotation_z(1.0), [3.0, 4.0, 0.0])

    def run(coverage, guided, head_inliers=20):
        net = PolarFakeNetwork(coverage)
        loc.network = net
        net.registration.table = {i: (wrong, head_inliers, 0.5) for i in range(4)}
        net.registration.guided_table = guided
        return loc.localise(submap(2.0)), net.registration    # re-ranked order 2, 0, 1, 3

    # a forward-looking sensor (a quarter of the azimuths): every failed attempt is registered
    # again guided; two entries' guided poses agree -> accepted
    res, reg = run(0.25, {i: (at[i], 150) for i in range(4)})
    assert reg.guides == [2, 0] and res.accepted and res.registration.guided
    np.testing.assert_allclose(res.T_map_query[:3, 3], [5.0, 0.0, 0.0])
    # guided alone never passes, however many inliers: no agreement -> not accepted
    res, reg = run(0.25, {2: (at[2], 400), 0: (wrong, 150), 1: (wrong, 90), 3: (wrong, 80)})
    assert reg.guides == [2, 0, 1, 3] and not res.accepted
    assert 'pose-guided' in res.reason and res.registration.inlier_count == 400
    # a full view is never guided; nor a partial one with guided_coverage 0 (off)
    res, reg = run(0.9, {i: (at[i], 150) for i in range(4)})
    assert reg.guides == [] and not res.accepted
    loc.refine = RefineSettings(candidates=0, guided_coverage=0.0)
    res, reg = run(0.25, {i: (at[i], 150) for i in range(4)})
    assert reg.guides == [] and not res.accepted
    # an attempt that passes on its own is not guided
    loc.refine = RefineSettings(candidates=0)
    res, reg = run(0.25, {i: (at[i], 150) for i in range(4)}, head_inliers=90)
    assert reg.guides == [] and res.accepted and not res.registration.guided


class PolarFakeDatabase(FakeDatabase):
    """FakeDatabase whose entries store polar maps seen over ``coverage`` of their sectors."""

    def __init__(self, coverage: float, m: int = 6):
        super().__init__(m, yaw=0.1)            # not axis-aligned: not a map of aerial tiles
        self.maps = np.zeros((m, 2, 3, 20), np.float32)
        self.maps[:, 0, 0, :round(20 * coverage)] = 1.0

    def polar_maps(self, indices):
        return self.maps[np.asarray(indices)]


def test_a_partial_view_against_full_view_entries_registers_guided_from_the_polar_yaw():
    from hotfloc_core.geometry import invert

    target = make_transform(np.eye(3), [5.0, 0.0, 0.0])      # the query's map pose
    for entry_coverage, guided_first in ((1.0, True), (0.25, False)):
        db = PolarFakeDatabase(entry_coverage)
        at = {i: invert(db.pose(i)) @ target for i in range(4)}
        loc, _ = make(db=db, max_registrations=4,
                      selection='adaptive', free_registrations=2, promising_inliers=40,
                      continue_inliers=40, agree_inliers=40, confirm_neighbour=False)
        loc.min_inliers = 70
        net = PolarFakeNetwork(0.25)
        loc.network = net
        reg = net.registration
        reg.table = {i: (at[i], 20, 0.5) for i in range(4)}
        reg.guided_table = {i: (at[i], 150) for i in range(4)}
        radii = []
        register = reg.register

        def spy(q, c, guide=None, guide_radius_m=6.0, _register=register, _radii=radii):
            if guide is not None:
                _radii.append(guide_radius_m)
            return _register(q, c, guide, guide_radius_m)

        reg.register = spy
        res = loc.localise(submap(2.0))
        assert res.accepted and res.registration.guided      # two guided entries agree
        if guided_first:      # no free registration: guided from the polar yaw start
            assert reg.calls == [] and radii == [6.0, 6.0]
        else:                 # a partial map entry: the free registration first, then guided
            assert reg.calls == [2, 0] and radii == [6.0, 6.0]
