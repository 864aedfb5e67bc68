"""Odometry consistency gate (hotfloc_core/odometry_gate.py): pure gate, track, replay and node."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hotfloc_core.config import OdometryGateConfig, load_config
from hotfloc_core.errors import ConfigError
from hotfloc_core.geometry import axis_angle_to_matrix, invert, make_transform, rotation_z
from hotfloc_core.odometry_gate import (
    GatedLocaliser,
    OdometryGate,
    OdometryTrack,
    pose_difference,
    read_bag_odometry,
)
from hotfloc_core.types import LocalisationResult, RegistrationResult

S = 1_000_000_000
ODOM_HZ = 10


def _trajectory(n: int, speed: float = 2.0, seed: int = 0, scale_err: float = 0.02,
                yaw_bias_deg_per_m: float = 0.05):
    """Ground truth T_map_body at 10 Hz along a gentle curve, and drifting odometry of it
    (scale error, yaw bias and noise; odometry frame = the start pose). -> (stamps, gt, odom)."""
    rng = np.random.default_rng(seed)
    stamps = (np.arange(n) * (S // ODOM_HZ)).astype(np.int64) + 5 * S
    gt = [make_transform(rotation_z(0.3), [100.0, -40.0, 2.0])]
    for _ in range(1, n):
        step = make_transform(rotation_z(0.01 + rng.normal(0, 0.002)), [speed / ODOM_HZ, 0, 0])
        gt.append(gt[-1] @ step)
    odom = [np.eye(4)]
    for i in range(1, n):
        inc = invert(gt[i - 1]) @ gt[i]
        d = float(np.linalg.norm(inc[:3, 3]))
        noisy = inc.copy()
        noisy[:3, 3] *= 1 + scale_err
        noisy[:3, :3] = noisy[:3, :3] @ axis_angle_to_matrix(
            [0, 0, np.radians(yaw_bias_deg_per_m) * d] + rng.normal(0, 1e-4, 3))
        odom.append(odom[-1] @ noisy)
    return stamps, np.stack(gt), np.stack(odom)


def _noisy(T: np.ndarray, rng, sigma_m: float = 0.3, sigma_deg: float = 1.0) -> np.ndarray:
    """A fix: the pose with registration-sized noise."""
    E = make_transform(rotation_z(np.radians(rng.normal(0, sigma_deg))),
                       rng.normal(0, sigma_m, 3))
    return T @ E


def _offset(T: np.ndarray, dx: float, dyaw_deg: float = 0.0) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = rotation_z(np.radians(dyaw_deg)) @ out[:3, :3]
    out[0, 3] += dx
    return out


def _gate(stamps, odom, **cfg) -> OdometryGate:
    return OdometryGate(OdometryGateConfig(**cfg), OdometryTrack.from_arrays(stamps, odom))


def _result(stamp: int, T: np.ndarray | None) -> LocalisationResult:
    reg = RegistrationResult(np.eye(4), 100, 0.5, 200, 0.8)
    return LocalisationResult(stamp, T is not None, T, None if T is None else np.eye(6), [],
                              reg, 3, {'total': 1.0})


# ------------------------------------------------------------------ track
def test_track_interpolates_measures_path_and_refuses_gaps():
    st = np.array([0, S, 2 * S, 3 * S], np.int64)
    # a right angle: 1 m east, 1 m north, 1 m west (path 3 m, displacement 1 m)
    xy = [(0, 0), (1, 0), (1, 1), (0, 1)]
    poses = np.stack([make_transform(np.eye(3), [x, y, 0]) for x, y in xy])
    track = OdometryTrack.from_arrays(st, poses, max_gap_s=0.6)
    np.testing.assert_allclose(track.at(S // 2)[:3, 3], [0.5, 0, 0])
    assert track.travelled(0, 3 * S) == pytest.approx(3.0)
    assert track.travelled(S // 2, 5 * S // 2) == pytest.approx(2.0)
    assert track.at(4 * S) is None and track.travelled(0, 4 * S) is None  # beyond the last
    np.testing.assert_allclose(track.at(3 * S + S // 2)[:3, 3], [0, 1, 0])  # lag <= max gap
    track.add(2 * S, np.eye(4))   # out of order: dropped
    assert len(track) == 4
    sparse = OdometryTrack.from_arrays(np.array([0, 10 * S]), poses[:2], max_gap_s=0.5)
    assert sparse.at(5 * S) is None   # samples too far apart to interpolate


# ------------------------------------------------------------------ pure gate
def test_consistent_track_passes_every_fix():
    stamps, gt, odom = _trajectory(600)
    gate = _gate(stamps, odom)
    rng = np.random.default_rng(1)
    decisions = [gate.check(int(stamps[i]), _noisy(gt[i], rng)) for i in range(0, 600, 20)]
    assert [d.status for d in decisions[:2]] == ['reference', 'consistent']
    assert all(d.published for d in decisions)
    assert gate.stats.held == 0 and gate.stats.consistent == len(decisions) - 1
    assert max(d.translation_error_m for d in decisions[1:]) < 2.0


def test_a_jump_contradicted_by_odometry_is_held_with_the_reason():
    stamps, gt, odom = _trajectory(300)
    gate = _gate(stamps, odom)
    rng = np.random.default_rng(2)
    assert gate.check(int(stamps[0]), _noisy(gt[0], rng)).published
    assert gate.check(int(stamps[20]), _noisy(gt[20], rng)).published
    bad = gate.check(int(stamps[40]), _offset(gt[40], 25.0))   # a wrong place 25 m away
    assert not bad.published and bad.status == 'held'
    assert bad.reason.startswith('odometry_jump') and bad.translation_error_m > 20
    wrong_yaw = gate.check(int(stamps[50]), _offset(gt[50], 0.0, 40.0))   # right place, yaw off
    assert wrong_yaw.status == 'held' and wrong_yaw.yaw_error_deg > 30
    ok = gate.check(int(stamps[60]), _noisy(gt[60], rng))   # agrees with the reference again
    assert ok.published and ok.status == 'consistent' and gate.pending is None
    assert gate.stats.held == 2
    # the reference moved with the published fixes, not the held ones
    assert gate.reference.stamp_ns == int(stamps[60])


def test_a_confirmed_jump_is_published_on_the_next_fix_and_becomes_the_reference():
    """Kidnap: the robot is carried 60 m away; the odometry knows nothing of it."""
    stamps, gt, odom = _trajectory(400)
    kidnap = make_transform(rotation_z(1.2), [60.0, 35.0, 0.0])
    gt_after = np.stack([kidnap @ T for T in gt])
    gate = _gate(stamps, odom)
    rng = np.random.default_rng(3)
    got = [gate.check(int(stamps[i]), _noisy(gt[i], rng)) for i in (0, 20, 40)]
    after = [gate.check(int(stamps[i]), _noisy(gt_after[i], rng)) for i in (60, 80, 100, 120)]
    assert all(d.published for d in got)
    assert [d.status for d in after] == ['held', 'confirmed', 'consistent', 'consistent']
    assert gate.stats.held == 1 and gate.stats.confirmed == 1
    assert gate.reference.stamp_ns == int(stamps[120])
    # a wrong fix, then another wrong fix somewhere else: neither confirms the other
    w1 = gate.check(int(stamps[140]), _offset(gt_after[140], 30.0))
    w2 = gate.check(int(stamps[160]), _offset(gt_after[160], -30.0))
    assert (w1.status, w2.status) == ('held', 'held')
    assert gate.check(int(stamps[180]), _noisy(gt_after[180], rng)).status == 'consistent'


def test_without_odometry_and_speed_bound_the_gate_is_a_no_op():
    stamps, gt, odom = _trajectory(200)
    cfg = OdometryGateConfig()
    for gate in (OdometryGate(cfg, None), OdometryGate(cfg, OdometryTrack()),
                 # odometry that stops before the fixes
                 OdometryGate(cfg, OdometryTrack.from_arrays(stamps[:5], odom[:5]))):
        fixes = [gt[0], _offset(gt[50], 80.0), gt[100], _offset(gt[150], -50.0, 90.0)]
        ds = [gate.check(int(stamps[i]), T) for i, T in zip((20, 50, 100, 150), fixes)]
        assert all(d.published and d.status == 'no_odometry' for d in ds)
        assert gate.stats.held == 0
    off = _gate(stamps, odom, enabled=False)
    assert off.check(int(stamps[0]), gt[0]).status == 'off'
    assert off.check(int(stamps[50]), _offset(gt[50], 80.0)).published


def test_without_odometry_the_speed_bound_holds_jumps_and_confirms_a_kidnap():
    """2 m/s along the trajectory, fixes every 2 s, no odometry: right fixes pass (their
    distance <= 4 m + 5 m/s x 2 s), an isolated 60 m alias is held, a kidnap (two fixes that
    agree with each other, 80 m off) is published one fix late; a reference made with
    odometry is not compared with a fix made without."""
    stamps, gt, odom = _trajectory(400)
    rng = np.random.default_rng(4)
    assert OdometryGateConfig().max_speed_mps == 0.0        # off unless asked for
    gate = OdometryGate(OdometryGateConfig(max_speed_mps=5.0), OdometryTrack())
    seen = [gate.check(int(stamps[i]), _noisy(gt[i], rng)).status for i in (0, 20, 40)]
    assert seen == ['reference', 'consistent', 'consistent']
    alias = gate.check(int(stamps[60]), _offset(gt[60], 60.0))
    assert alias.status == 'held' and not alias.published and 'no odometry' in alias.reason
    assert gate.check(int(stamps[80]), _noisy(gt[80], rng)).status == 'consistent'
    moved = [_offset(gt[i], 80.0) for i in (100, 120, 140)]     # kidnapped: a new consistent
    ds = [gate.check(int(stamps[i]), T) for i, T in zip((100, 120, 140), moved)]
    assert [d.status for d in ds] == ['held', 'confirmed', 'consistent']
    assert gate.stats.held == 2 and gate.stats.confirmed == 1
    # a fast vehicle: raise the bound
    fast = OdometryGate(OdometryGateConfig(max_speed_mps=40.0), OdometryTrack())
    fast.check(int(stamps[0]), gt[0])
    assert fast.check(int(stamps[20]), _offset(gt[20], 60.0)).status == 'consistent'
    # odometry appears: the odometry-made fix becomes the reference (not compared)
    mixed = OdometryGate(OdometryGateConfig(max_speed_mps=5.0),
                         OdometryTrack.from_arrays(stamps[200:],
                                                                         odom[200:]))
    assert mixed.check(int(stamps[100]), gt[100]).status == 'reference'
    assert mixed.check(int(stamps[220]), _offset(gt[220], 300.0)).status == 'reference'
    assert mixed.check(int(stamps[240]), gt[240]).status == 'held'


def test_tolerance_grows_with_the_distance_travelled():
    """The same 6 m disagreement is a jump after 10 m of odometry, drift after 200 m."""
    stamps, gt, odom = _trajectory(1200, speed=2.0, scale_err=0.0, yaw_bias_deg_per_m=0.0)
    cfg = dict(max_translation_m=4.0, translation_per_m=0.02)   # 4.2 m at 10 m, 8 m at 200 m
    short, long_ = _gate(stamps, odom, **cfg), _gate(stamps, odom, **cfg)
    short.check(int(stamps[0]), gt[0])
    long_.check(int(stamps[0]), gt[0])
    d_short = short.check(int(stamps[50]), _offset(gt[50], 6.0))      # 10 m later
    d_long = long_.check(int(stamps[1000]), _offset(gt[1000], 6.0))   # 200 m later
    assert d_short.travelled_m == pytest.approx(10.0, rel=0.02)
    assert d_long.travelled_m == pytest.approx(200.0, rel=0.02)
    assert d_short.status == 'held' and d_long.status == 'consistent'
    assert d_long.tolerance_m > d_short.tolerance_m
    # yaw likewise: 12 deg off is held after 10 m (10.2 deg), fine after 200 m (14 deg)
    ycfg = dict(max_yaw_deg=10.0, yaw_per_m_deg=0.02)
    y_short, y_long = _gate(stamps, odom, **ycfg), _gate(stamps, odom, **ycfg)
    y_short.check(int(stamps[0]), gt[0])
    y_long.check(int(stamps[0]), gt[0])
    assert y_short.check(int(stamps[50]), _offset(gt[50], 0.0, 12.0)).status == 'held'
    assert y_long.check(int(stamps[1000]), _offset(gt[1000], 0.0, 12.0)).status == 'consistent'


def test_a_stale_reference_is_not_trusted():
    stamps, gt, odom = _trajectory(1000)
    gate = _gate(stamps, odom, max_gap_s=30.0)
    gate.check(int(stamps[0]), gt[0])
    far = _offset(gt[400], 70.0)          # 40 s later: reference stale, taken unchecked
    d = gate.check(int(stamps[400]), far)
    assert d.status == 'reference' and d.published
    assert gate.check(int(stamps[420]), _offset(gt[420], 70.0)).status == 'consistent'


def test_apply_withholds_the_pose_but_keeps_the_estimate():
    stamps, gt, odom = _trajectory(200)
    gate = _gate(stamps, odom)
    first = _result(int(stamps[0]), gt[0])
    assert gate.apply(first) is first
    held = gate.apply(_result(int(stamps[40]), _offset(gt[40], 40.0)))
    assert not held.accepted and held.T_map_query is None and held.covariance is None
    assert held.reason.startswith('odometry_jump')
    assert held.registration is not None and held.matched_index == 3
    rejected = _result(int(stamps[60]), None)
    assert gate.apply(rejected) is rejected and gate.last.status == 'not_accepted'
    assert gate.stats.held == 1


def test_pose_difference_is_translation_and_yaw():
    T = make_transform(rotation_z(0.5), [1.0, 2.0, 3.0])
    dt, dyaw = pose_difference(T, _offset(T, 3.0, -20.0))
    assert dt == pytest.approx(3.0) and dyaw == pytest.approx(20.0)


def test_config_section_is_strict():
    cfg = load_config(None, {'accept': {'odometry': {'max_translation_m': 2.5}}})
    assert cfg.accept.odometry.max_translation_m == 2.5 and cfg.accept.odometry.enabled
    with pytest.raises(ConfigError, match='accept.odometry.max_translaton_m'):
        load_config(None, {'accept': {'odometry': {'max_translaton_m': 2.5}}})
    with pytest.raises(ConfigError, match='minimum'):
        load_config(None, {'accept': {'odometry': {'max_gap_s': -1.0}}})


# ------------------------------------------------------------------ replay path
def _kidnap_session(n_odom: int = 300):
    """A session whose ground truth jumps 60 m at submap 5 while odometry runs on smoothly."""
    stamps, gt, odom = _trajectory(n_odom)
    kidnap = make_transform(rotation_z(-0.8), [60.0, 30.0, 0.0])
    sub_idx = np.arange(10, n_odom, 25)                       # 12 submaps, every 2.5 s
    T_map = np.stack([(kidnap @ gt[i]) if k >= 5 else gt[i] for k, i in enumerate(sub_idx)])
    rng = np.random.default_rng(4)
    clouds = [rng.uniform(-20, 20, (50, 3)).astype(np.float32) for _ in sub_idx]
    traj = SimpleNamespace(stamps_ns=stamps)
    return SimpleNamespace(stamps_ns=stamps[sub_idx], submaps=clouds, T_map_body=T_map,
                           trajectory=traj, T_odom_body=odom)


class _Db:
    def __len__(self):
        return 1

    def pose(self, i):
        return np.eye(4)


class _ScriptedLocaliser:
    """Stands in for Localiser: 'accepts' every query at its ground truth except where told."""

    default_reranker = 'msgv'
    top_k = 1
    min_inliers, min_inlier_ratio, min_rerank_score = 10, 0.0, 0.0

    def __init__(self, gt: dict[int, np.ndarray], wrong: set[int]) -> None:
        self.gt, self.wrong = gt, wrong
        self.database = _Db()
        self.priors = []        # the odometry prior each query came with

    def encode(self, submap, keep_points: bool = False):
        return SimpleNamespace(stamp_ns=int(submap.stamp_ns), points=None)

    def localise_encoded(self, query, reranker=None, database=None, prior=None):
        self.priors.append(prior)
        T = self.gt[query.stamp_ns].copy()
        if query.stamp_ns in self.wrong:
            T[1, 3] += 45.0
        return _result(query.stamp_ns, T)


def test_replay_reads_the_bag_odometry_and_gates_like_the_node(tmp_path):
    """hotfloc evaluate's path: the bag's /odom feeds the gate around the localiser; a wrong
    fix is held, the kidnap costs one fix, held fixes are counted."""
    from hotfloc_core.eval.runner import run_evaluation
    from hotfloc_core.io import open_source
    from hotfloc_core.sim.writers import write_bag

    session = _kidnap_session()
    write_bag(tmp_path / 'kidnap', session)
    odo = read_bag_odometry(tmp_path / 'kidnap', exclude=('/gt_pose',))
    assert odo is not None and odo.topic == '/odom' and len(odo.track) == 300
    queries = open_source(tmp_path / 'kidnap')
    gt = {int(s): T for s, T in zip(session.stamps_ns, session.T_map_body)}
    wrong = {int(session.stamps_ns[2])}
    loc = _ScriptedLocaliser(gt, wrong)
    gated = GatedLocaliser(loc, OdometryGateConfig(), odo.track)
    run = run_evaluation(gated, queries, ['msgv'], progress=False)
    accepted = [r.accepted for r in run.records['msgv']]
    #            0     1     2 wrong 3     4     5 kidnap 6 ...
    assert accepted == [True, True, False, True, True, False] + [True] * 6
    assert gated.stats()['msgv']['held'] == 2 and gated.stats()['msgv']['confirmed'] == 1
    # held fixes keep their estimate for the paper-protocol metrics
    assert run.records['msgv'][5].T_map_est is not None
    # the localiser got the odometry prediction from the last published fix: none before the
    # first fix; it puts the robot where it is while the odometry holds (query 3 comes after
    # the held wrong fix 2: predicted from fix 1), off by the kidnap at queries 5 and 6 (the
    # held fix 5 is no reference until 6 confirms it), right again from query 7 on
    stamps = [int(s) for s in session.stamps_ns]
    assert loc.priors[0] is None
    for k in range(1, len(stamps)):
        assert loc.priors[k] is not None and loc.priors[k].stamp_ns == stamps[k]
        assert loc.priors[k].agrees(gt[stamps[k]]) == (k not in (5, 6)), k
    assert loc.priors[3].travelled_m > loc.priors[4].travelled_m > 0
    # with early_accept off the localiser gets no prior (the gate's promotion still has one)
    off = GatedLocaliser(_ScriptedLocaliser(gt, wrong), OdometryGateConfig(early_accept=False),
                         odo.track)
    run_evaluation(off, open_source(tmp_path / 'kidnap'), ['msgv'], progress=False)
    assert not any(off._localiser.priors)
    ungated = run_evaluation(_ScriptedLocaliser(gt, wrong), open_source(tmp_path / 'kidnap'),
                             ['msgv'], progress=False)
    assert all(r.accepted for r in ungated.records['msgv'])
    # a folder dataset or a bag without odometry: no odometry, no gate
    assert read_bag_odometry(tmp_path) is None
    with pytest.raises(Exception, match='odometry topic'):
        read_bag_odometry(tmp_path / 'kidnap', '/wheel_odom')


# ------------------------------------------------------------------ node
@pytest.mark.ros
def test_node_holds_a_jump_and_publishes_the_confirmed_kidnap():
    """LocaliserNode in process (real rclpy, scripted localiser): odometry from the ``odom``
    topic callback gates the poses; /diagnostics carries the reason and the held count."""
    import rclpy
    from nav_msgs.msg import Odometry
    from ros_harness import unique_domain_id

    from hotfloc_core.geometry import matrix_to_quat
    from hotfloc_core.types import Submap
    from hotfloc_ros.conversions import ns_to_stamp
    from hotfloc_ros.diagnostics import OK, WARN, status_values
    from hotfloc_ros.localiser_node import LocaliserNode

    session = _kidnap_session()
    gt = {int(s): T for s, T in zip(session.stamps_ns, session.T_map_body)}
    wrong = int(session.stamps_ns[2])

    class Loc:
        database = _Db()
        priors = []

        def localise(self, submap, prior=None):
            self.priors.append(prior)
            T = gt[submap.stamp_ns].copy()
            if submap.stamp_ns == wrong:
                T[1, 3] += 45.0
            return _result(submap.stamp_ns, T)

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=unique_domain_id())
    node = LocaliserNode(context=ctx)
    try:
        poses, statuses = [], []
        node.pose_pub.publish = poses.append
        node.diag_pub.publish = lambda msg: statuses.extend(msg.status)
        with node._lock:
            node._localiser, node._map_error = Loc(), ''
        for stamp, T in zip(session.trajectory.stamps_ns, session.T_odom_body):
            msg = Odometry()
            msg.header.stamp = ns_to_stamp(int(stamp))
            q = matrix_to_quat(T[:3, :3])
            msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = \
                (float(v) for v in T[:3, 3])
            o = msg.pose.pose.orientation
            o.x, o.y, o.z, o.w = (float(v) for v in q)
            node._on_odom(msg)
        for stamp, pts in zip(session.stamps_ns, session.submaps):
            node._process(Submap(pts, int(stamp)))
        published = [int(p.header.stamp.sec) * S + int(p.header.stamp.nanosec) for p in poses]
        held = [int(session.stamps_ns[2]), int(session.stamps_ns[5])]
        assert published == [int(s) for s in session.stamps_ns if int(s) not in held]
        vals = [status_values(s) for s in statuses]
        assert [v['odometry_gate'] for v in vals] == \
            ['reference', 'consistent', 'held', 'consistent', 'consistent', 'held',
             'confirmed'] + ['consistent'] * 5
        assert vals[2]['reason'].startswith('odometry_jump')
        assert statuses[2].level == WARN and statuses[6].level == OK
        assert vals[-1]['held_odometry'] == '2' and node.counters.accepted == 10
        # the node hands the localiser the odometry prediction of its gate (early_accept)
        assert Loc.priors[0] is None and Loc.priors[1].agrees(gt[int(session.stamps_ns[1])])
        assert sum(p is not None for p in Loc.priors) == len(session.stamps_ns) - 1
    finally:
        node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.mark.ros
def test_via_ros_replay_sends_the_odometry_up_to_each_submap(tmp_path):
    """--via-ros feeds the node's gate the same bag odometry: each submap is preceded by the
    odometry up to the first sample at or after its stamp (the node interpolates there)."""
    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.io import open_source
    from hotfloc_core.sim.writers import write_bag
    from hotfloc_ros.conversions import pose_to_matrix, stamp_to_ns
    from hotfloc_ros.replay_ros import _bag_odometry, _publish_odometry

    session = _kidnap_session()
    write_bag(tmp_path / 'kidnap', session)
    cfg = HotflocConfig()
    odom = _bag_odometry(cfg, tmp_path / 'kidnap', open_source(tmp_path / 'kidnap'))
    assert odom is not None and len(odom[0]) == 300
    sent = []
    pub = SimpleNamespace(publish=sent.append)
    nxt = 0
    for stamp in session.stamps_ns[:3]:
        nxt = _publish_odometry(pub, odom, nxt, int(stamp))
        assert stamp_to_ns(sent[-1].header.stamp) >= stamp
        assert stamp_to_ns(sent[-2].header.stamp) < stamp
    got = [stamp_to_ns(m.header.stamp) for m in sent]
    assert got == sorted(set(got)) and got[0] == int(session.trajectory.stamps_ns[0])
    np.testing.assert_allclose(pose_to_matrix(sent[40].pose.pose), session.T_odom_body[40],
                               atol=1e-6)
    off = load_config(None, {'accept': {'odometry': {'enabled': False}}})
    assert _bag_odometry(off, tmp_path / 'kidnap', open_source(tmp_path / 'kidnap')) is None


def test_a_near_miss_that_the_odometry_confirms_is_published():
    """A fix that the localiser did not accept but whose near miss lies within 1 m / 2 deg of
    the last published fix carried forward by odometry is published (status 'promoted', it
    becomes the reference); one 3 m off, one tilted 8 deg, one without odometry or without a
    reference stay silent; near_miss_m 0 turns it off."""
    import dataclasses

    stamps, gt, odom = _trajectory(300, scale_err=0.0, yaw_bias_deg_per_m=0.0)
    rng = np.random.default_rng(5)

    def near(i, T):
        return dataclasses.replace(_result(int(stamps[i]), None), near_miss=(T, np.eye(6) * 2))

    gate = _gate(stamps, odom)
    assert gate.apply(near(10, gt[10])).accepted is False              # no reference yet
    assert gate.apply(_result(int(stamps[20]), _noisy(gt[20], rng, 0.05, 0.2))).accepted
    out = gate.apply(near(40, _noisy(gt[40], rng, 0.1, 0.3)))
    assert out.accepted and gate.last.status == 'promoted' and gate.stats.promoted == 1
    assert np.allclose(out.T_map_query, out.near_miss[0])
    assert np.allclose(out.covariance, np.eye(6) * 2)
    assert gate.reference.stamp_ns == int(stamps[40])
    assert not gate.apply(near(60, _offset(gt[60], 3.0))).accepted
    tilt = gt[80] @ make_transform(axis_angle_to_matrix([np.radians(8.0), 0, 0]), [0, 0, 0])
    assert not gate.apply(near(80, tilt)).accepted
    assert gate.stats.promoted == 1
    late = OdometryGate(OdometryGateConfig(), OdometryTrack.from_arrays(stamps[:30], odom[:30]))
    late.apply(_result(int(stamps[20]), gt[20]))
    assert not late.apply(near(100, gt[100])).accepted                  # no odometry there
    off = _gate(stamps, odom, near_miss_m=0.0)
    off.apply(_result(int(stamps[20]), gt[20]))
    assert not off.apply(near(40, gt[40])).accepted


def test_confirm_first_holds_an_isolated_first_alias_and_publishes_the_confirmed_fix():
    """confirm_first: the first fix waits for a second that agrees with it by odometry; a first
    alias (a wrong place 60 m off) is never published, and right fixes follow one fix late."""
    stamps, gt, odom = _trajectory(400)
    rng = np.random.default_rng(7)
    gate = _gate(stamps, odom, confirm_first=True)
    alias = gate.check(int(stamps[0]), _offset(gt[0], 60.0, 30.0))
    right = [gate.check(int(stamps[i]), _noisy(gt[i], rng)) for i in (20, 40, 60)]
    assert alias.status == 'held' and not alias.published
    assert 'confirm_first' in alias.reason
    # the first right fix disagrees with the held alias: it is held in its place ...
    assert [d.status for d in right] == ['held', 'confirmed', 'consistent']
    assert gate.reference.stamp_ns == int(stamps[60])
    # ... and without the option the alias is the reference and the right fixes are held
    plain = _gate(stamps, odom)
    assert plain.check(int(stamps[0]), _offset(gt[0], 60.0, 30.0)).status == 'reference'
    assert plain.check(int(stamps[20]), _noisy(gt[20], rng)).status == 'held'
    # a held fix older than max_gap_s confirms nothing: the next fix is a first fix again
    short = _gate(stamps, odom, confirm_first=True, max_gap_s=1.0)
    assert [short.check(int(stamps[i]), _noisy(gt[i], rng)).status
            for i in (0, 20, 25)] == ['held', 'held', 'confirmed']


def test_confirm_first_lets_an_agreeing_near_miss_confirm_the_held_first_fix():
    import dataclasses

    stamps, gt, odom = _trajectory(300, scale_err=0.0, yaw_bias_deg_per_m=0.0)
    rng = np.random.default_rng(6)

    def near(i, T):
        return dataclasses.replace(_result(int(stamps[i]), None), near_miss=(T, np.eye(6)))

    gate = _gate(stamps, odom, confirm_first=True)
    assert not gate.apply(_result(int(stamps[20]), _noisy(gt[20], rng, 0.05, 0.2))).accepted
    assert not gate.apply(near(40, _offset(gt[40], 5.0))).accepted      # disagrees: nothing
    out = gate.apply(near(60, _noisy(gt[60], rng, 0.1, 0.3)))
    assert out.accepted and gate.last.status == 'promoted'
    assert gate.reference.stamp_ns == int(stamps[60]) and gate.pending is None


def test_fixes_behind_odometry_that_drifts_in_yaw_are_published_near_misses_keep_tight():
    """Odometry drifting 0.6 deg/m in yaw (as the independent generator's does): right fixes
    12 m apart disagree with its prediction by ~7 deg. With the old 0.1 deg/m tolerance they
    are all held (and cannot confirm one another); with the default 0.5 they are published.
    Without the yaw bias estimate a near miss 12 m on keeps the tighter
    near_miss_yaw_per_m_deg: the same disagreement is not promoted; with it (the default) the
    bias is taken out of the prediction and the right near miss is promoted."""
    import dataclasses

    stamps, gt, odom = _trajectory(800, speed=2.0, scale_err=0.0, yaw_bias_deg_per_m=0.6)
    every = list(range(0, 740, 60))                      # fixes 12 m apart
    old = _gate(stamps, odom, yaw_per_m_deg=0.1, yaw_bias=False)
    new, unbiased = _gate(stamps, odom), _gate(stamps, odom, yaw_bias=False)
    assert new.cfg.yaw_per_m_deg == 0.5 and new.cfg.near_miss_yaw_per_m_deg == 0.1
    pub_old = [old.check(int(stamps[i]), gt[i]).published for i in every]
    for gate in (new, unbiased):
        assert [gate.check(int(stamps[i]), gt[i]).published for i in every] == \
            [True] * len(every)
    assert sum(pub_old[1:]) <= 2                          # the reference, then held
    assert old.last.status == 'held' and 'deg from the odometry prediction' in old.last.reason
    near = dataclasses.replace(_result(int(stamps[every[-1] + 60]), None),
                               near_miss=(gt[every[-1] + 60], np.eye(6)))
    assert not unbiased.apply(near).accepted              # ~7 deg > 3 + 0.1 x 12 deg
    assert new.last.yaw_bias_deg_per_m == pytest.approx(-0.6, abs=0.05)
    assert new.apply(near).accepted and new.last.status == 'promoted'


def test_yaw_bias_is_learnt_from_published_fixes_and_a_kidnap_is_still_held():
    """Odometry with a 1.4 deg/m yaw bias (a world of bench/foreign_forest.py --set steep drew
    that): right fixes 4-8 m apart miss the raw prediction by 5.6-11 deg, beyond the 5 + 0.5 x
    path tolerance for the longer gaps. The estimate (learnt from the pairs that do pass)
    takes the bias out, every later right fix is published, and a fix 10 m off is still held;
    a wrong fix that passed (at most the 5 + 0.5 x 5 deg tolerance off) moves it little."""
    rng = np.random.default_rng(3)
    stamps, gt, odom = _trajectory(2000, speed=2.0, scale_err=0.01, yaw_bias_deg_per_m=1.4)
    every, i = [], 0
    while i < 1950:
        every.append(i)
        i += int(rng.integers(20, 41))                   # 4-8 m apart
    raw, est = _gate(stamps, odom, yaw_bias=False), _gate(stamps, odom)
    fixes = [_noisy(gt[i], rng, 0.2, 0.5) for i in every]
    pub_raw = [raw.check(int(stamps[i]), T).published for i, T in zip(every, fixes)]
    pub_est = [est.check(int(stamps[i]), T).published for i, T in zip(every, fixes)]
    assert sum(pub_raw) < 0.8 * len(every)              # the long gaps are held
    assert all(pub_est[5:])                               # learnt after the first pairs
    # the odometry turns 1.4 deg/m more to the left than the robot: the fixes lie to the right
    assert est.last.yaw_bias_deg_per_m == pytest.approx(-1.4, abs=0.3)
    pairs = dict(est.last.as_pairs())
    assert pairs['odometry_yaw_bias_deg_per_m'] != ''
    j = every[-1] + 25
    kidnap = gt[j] @ make_transform(np.eye(3), [10.0, 0, 0])
    d = est.check(int(stamps[j]), kidnap)
    assert not d.published and 'yaw bias' in d.reason
    before = est._bias()
    est.yaw_bias.update(before * 5.0 + 7.5, 5.0)          # one odd pair, 7.5 deg off
    assert abs(est._bias() - before) < 0.3


@pytest.mark.ros
def test_node_bench_sends_the_bag_odometry_with_each_submap(tmp_path):
    """bench/node.py --odom auto: each published submap comes with the bag's odometry pose at
    the submap's own stamp (restamped like the submap), so the node's gate and early acceptance
    see what a robot's odometry would give them."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'bench'))
    from _node_common import load_clouds

    from hotfloc_core.sim.writers import write_bag
    from hotfloc_ros.conversions import matrix_to_odometry, odometry_to_matrix

    session = _kidnap_session()
    write_bag(tmp_path / 'kidnap', session)
    clouds, poses = load_clouds(str(tmp_path / 'kidnap'), limit=6, odometry=True)
    assert len(clouds) == len(poses) == 6
    sub = [int(np.searchsorted(session.trajectory.stamps_ns, s)) for s in session.stamps_ns[:6]]
    for T, i in zip(poses, sub):
        np.testing.assert_allclose(T, session.T_odom_body[i], atol=1e-6)
    msg = matrix_to_odometry(poses[3], 123_000_000_456)   # what the bench publishes
    stamp, T = odometry_to_matrix(msg)
    assert stamp == 123_000_000_456 and msg.child_frame_id == 'base_link'
    np.testing.assert_allclose(T, poses[3], atol=1e-9)
    assert load_clouds(str(tmp_path / 'kidnap'), limit=6)[1] is None        # --odom none
