"""Odometry consistency gate: successive published fixes must agree with the odometry between them.

A fix is an accepted ``LocalisationResult`` (``T_map_query`` = T_map_body at the submap stamp).
With the last published fix (the *reference*, stamp t1) and odometry ``T_odom_body`` at both
stamps, the new fix at t2 is predicted as

    T_map_body(t2) = T_map_body(t1) @ inv(T_odom_body(t1)) @ T_odom_body(t2)

and published only when its translation and yaw lie within the tolerances of that prediction.
The tolerances grow with the odometry path length since the reference (odometry drifts):
``max_translation_m + translation_per_m * travelled`` and ``max_yaw_deg + yaw_per_m_deg *
travelled``. The odometry's own yaw bias (a heading error that grows with the path, e.g. a
wheel-odometry or gyro bias) is estimated from the published fixes and taken out of the
prediction (``yaw_bias``, ``YawBias``). A fix that disagrees is held back (``accepted=False``,
reason ``odometry_jump: ...``) and kept as *pending*; when the next fix agrees with the
pending one carried forward by odometry, that next fix is published (``confirmed``) and
becomes the reference: this is how a kidnapped robot (or a wrong first fix) recovers, one fix
late. A next fix that agrees with the
reference instead drops the pending one.

Without odometry at the fix's stamp (no odometry topic, or none near that stamp) the robot is
only assumed to move at most ``max_speed_mps``: the prediction is the reference fix itself,
the translation tolerance ``max_translation_m + max_speed_mps * seconds since the reference``,
and the yaw is not checked. A reference made with odometry is not compared with a fix made
without it (or the other way round): the new fix becomes the reference.

No-op cases (the fix passes unchanged): the gate is disabled, there is no odometry at the fix's
stamp and ``max_speed_mps`` is 0, there is no reference yet, or the reference (and pending fix)
is older than ``max_gap_s``; in the last two cases the fix becomes the reference, unless
``confirm_first``: then it is held as pending too, and the next fix that agrees with it is
published (``confirmed``) and becomes the reference. A result the
localiser did not accept passes unchanged and does not touch the gate's state.

Pure numpy, no ROS: the node feeds ``OdometryTrack`` from its ``odom`` subscription, the offline
replay from the bag's odometry topic (``read_bag_odometry``).
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hotfloc_core.config import OdometryGateConfig
from hotfloc_core.geometry import interpolate_pose, invert, rotation_z, rre_deg
from hotfloc_core.types import LocalisationResult

log = logging.getLogger(__name__)

REASON = 'odometry_jump'
ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'
# Gate statuses (GateDecision.status and the node's diagnostics key ``odometry_gate``).
STATUSES = ('off', 'not_accepted', 'no_odometry', 'reference', 'consistent', 'confirmed', 'held',
            'promoted')


class OdometryTrack:
    """Thread-safe, appendable odometry samples (stamp ns, T_odom_body (4, 4) float64).

    ``at(stamp)`` interpolates between the two samples around ``stamp`` when they are at most
    ``2 * max_gap_s`` apart, else returns the nearest sample within ``max_gap_s`` (the newest
    odometry may lag a submap slightly), else None. ``travelled(t0, t1)`` is the odometry path
    length between two stamps in metres. Out-of-order and duplicate samples are dropped; the
    oldest samples go beyond ``max_samples``.
    """

    def __init__(self, max_gap_s: float = 0.5, max_samples: int = 200_000) -> None:
        self.max_gap_ns = int(round(max_gap_s * 1e9))
        self.max_samples = int(max_samples)
        self._lock = threading.Lock()
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []
        self._cum: list[float] = []   # odometry path length up to each sample (metres)

    def __len__(self) -> int:
        with self._lock:
            return len(self._stamps)

    @classmethod
    def from_arrays(cls, stamps_ns: np.ndarray, poses: np.ndarray,
                    max_gap_s: float = 0.5) -> OdometryTrack:
        track = cls(max_gap_s, max(200_000, 2 * len(stamps_ns)))
        for order in np.argsort(np.asarray(stamps_ns, np.int64), kind='stable'):
            track.add(int(stamps_ns[order]), poses[order])
        return track

    def add(self, stamp_ns: int, T_odom_body: np.ndarray) -> None:
        T = np.asarray(T_odom_body, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            return
        with self._lock:
            if self._stamps and stamp_ns <= self._stamps[-1]:
                return
            step = float(np.linalg.norm(T[:3, 3] - self._poses[-1][:3, 3])) if self._poses \
                else 0.0
            self._cum.append((self._cum[-1] if self._cum else 0.0) + step)
            self._stamps.append(int(stamp_ns))
            self._poses.append(T)
            if len(self._stamps) > self.max_samples + self.max_samples // 4:
                drop = len(self._stamps) - self.max_samples
                del self._stamps[:drop], self._poses[:drop], self._cum[:drop]

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the samples: stamps (M,) int64 ns, T_odom_body (M, 4, 4) float64."""
        with self._lock:
            return (np.asarray(self._stamps, np.int64),
                    np.asarray(self._poses, np.float64).reshape(-1, 4, 4))

    def _bracket(self, stamp_ns: int) -> tuple[int, int, float] | None:
        """(i, j, alpha) of the samples to interpolate at ``stamp_ns`` (lock held)."""
        st = self._stamps
        if not st:
            return None
        i = bisect.bisect_left(st, stamp_ns)
        if i < len(st) and st[i] == stamp_ns:
            return i, i, 0.0
        if 0 < i < len(st) and st[i] - st[i - 1] <= 2 * self.max_gap_ns:
            return i - 1, i, (stamp_ns - st[i - 1]) / (st[i] - st[i - 1])
        near = min((k for k in (i - 1, i) if 0 <= k < len(st)),
                   key=lambda k: abs(st[k] - stamp_ns))
        if abs(st[near] - stamp_ns) <= self.max_gap_ns:
            return near, near, 0.0
        return None

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """T_odom_body at ``stamp_ns`` (see the class doc), or None."""
        with self._lock:
            b = self._bracket(int(stamp_ns))
            if b is None:
                return None
            i, j, alpha = b
            if i == j:
                return self._poses[i].copy()
            return interpolate_pose(self._poses[i], self._poses[j], alpha)

    def _cum_at(self, stamp_ns: int) -> float | None:
        b = self._bracket(int(stamp_ns))
        if b is None:
            return None
        i, j, alpha = b
        return self._cum[i] + alpha * (self._cum[j] - self._cum[i])

    def travelled(self, t0_ns: int, t1_ns: int) -> float | None:
        """Odometry path length (metres) between two stamps; None without odometry at both."""
        with self._lock:
            a, b = self._cum_at(t0_ns), self._cum_at(t1_ns)
        return None if a is None or b is None else abs(b - a)


class YawBias:
    """Running estimate of the odometry's yaw bias (degrees of heading error per metre).

    Each pair of successive published fixes (odometry-checked, at least ``MIN_PAIR_M`` of path
    apart) gives the signed yaw of the uncorrected prediction's error and the path between
    them; the estimate is their exponentially forgotten ratio (``FORGETTING`` per pair: long
    baselines weigh more, one odd pair moves it little), 0 until ``MIN_BASE_M`` of path has
    been observed. The gate clamps it to +-``accept.odometry.max_yaw_bias_per_m_deg``."""

    FORGETTING = 0.8
    MIN_PAIR_M = 1.0
    MIN_BASE_M = 5.0

    def __init__(self) -> None:
        self._err_deg = self._path_m = 0.0

    @property
    def deg_per_m(self) -> float:
        return 0.0 if self._path_m < self.MIN_BASE_M else self._err_deg / self._path_m

    def update(self, raw_yaw_error_deg: float, travelled_m: float) -> None:
        if travelled_m < self.MIN_PAIR_M or not math.isfinite(raw_yaw_error_deg):
            return
        self._err_deg = self.FORGETTING * self._err_deg + raw_yaw_error_deg
        self._path_m = self.FORGETTING * self._path_m + travelled_m


@dataclass
class Fix:
    """A fix the gate remembers: stamp, T_map_body and the odometry pose at that stamp (None:
    checked by the speed bound, without odometry)."""

    stamp_ns: int
    T_map_body: np.ndarray
    T_odom_body: np.ndarray | None


@dataclass(frozen=True)
class OdometryPrior:
    """Where the odometry since the last published fix puts the robot at one stamp, and the
    near-miss tolerances around it (``accept.odometry.near_miss_*`` + drift): a pose that
    ``agrees`` is confirmed by the odometry. The gate's promotion of a near miss and the
    localiser's early acceptance (``early_accept``) apply this same test."""

    stamp_ns: int
    T_map_body: np.ndarray        # (4, 4) float64, the prediction (yaw bias taken out)
    T_odom_body: np.ndarray       # (4, 4) float64, odometry at ``stamp_ns``
    tolerance_m: float
    tolerance_deg: float
    travelled_m: float

    def errors(self, T_map_body: np.ndarray) -> tuple[float, float]:
        """(translation m, whole rotation deg) of a pose from the prediction (a near miss may
        be tilted: all three axes count)."""
        return pose_difference(self.T_map_body, T_map_body)[0], rre_deg(self.T_map_body,
                                                                          T_map_body)

    def agrees(self, T_map_body: np.ndarray) -> bool:
        dt, drot = self.errors(T_map_body)
        return dt <= self.tolerance_m and drot <= self.tolerance_deg


@dataclass
class GateDecision:
    """What the gate decided about one result (``status`` one of STATUSES).

    translation_error_m / yaw_error_deg: distance of the fix to the prediction it was checked
    against (the reference's, or the pending fix's when ``confirmed``); tolerance_m /
    tolerance_deg the limits applied; travelled_m the odometry path length since that fix.
    """

    status: str
    published: bool
    reason: str = ''
    translation_error_m: float | None = None
    yaw_error_deg: float | None = None
    tolerance_m: float | None = None
    tolerance_deg: float | None = None
    travelled_m: float | None = None
    yaw_bias_deg_per_m: float | None = None   # the estimate the prediction was corrected by

    def as_pairs(self) -> list[tuple[str, str]]:
        """Diagnostics key/value pairs (empty values where not measured)."""
        def f(v):
            return '' if v is None else f'{v:.3f}'
        return [('odometry_gate', self.status),
                ('odometry_translation_error_m', f(self.translation_error_m)),
                ('odometry_yaw_error_deg', f(self.yaw_error_deg)),
                ('odometry_tolerance_m', f(self.tolerance_m)),
                ('odometry_tolerance_deg', f(self.tolerance_deg)),
                ('odometry_travelled_m', f(self.travelled_m)),
                ('odometry_yaw_bias_deg_per_m', f(self.yaw_bias_deg_per_m))]


@dataclass
class GateStats:
    """Running totals of one gate (``held`` = fixes the gate did not publish)."""

    checked: int = 0
    consistent: int = 0
    held: int = 0
    confirmed: int = 0
    unchecked: int = 0     # published without a check (no odometry, no / stale reference)
    promoted: int = 0      # near misses published because the odometry confirmed them
    early: int = 0         # near misses the localiser accepted early on the odometry prior

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


def yaw_deg(R: np.ndarray) -> float:
    """Yaw (degrees, about map z) of a rotation matrix."""
    return math.degrees(math.atan2(float(R[1, 0]), float(R[0, 0])))


def pose_difference(T_pred: np.ndarray, T_fix: np.ndarray) -> tuple[float, float]:
    """(translation metres, |yaw| degrees) between a predicted and an observed T_map_body."""
    dt = float(np.linalg.norm(T_fix[:3, 3] - T_pred[:3, 3]))
    return dt, abs(signed_yaw_error_deg(T_pred, T_fix))


def signed_yaw_error_deg(T_pred: np.ndarray, T_fix: np.ndarray) -> float:
    """Yaw (degrees, about the predicted body's z) that turns the prediction into the fix."""
    return yaw_deg(T_pred[:3, :3].T @ T_fix[:3, :3])


def predict(ref: Fix, T_odom_body: np.ndarray, yaw_correction_deg: float = 0.0) -> np.ndarray:
    """T_map_body now = T_map_body(ref) @ inv(T_odom_body(ref)) @ T_odom_body(now), turned by
    ``yaw_correction_deg`` about its own z (the odometry's estimated yaw bias x path)."""
    T = ref.T_map_body @ invert(ref.T_odom_body) @ T_odom_body
    if yaw_correction_deg:
        T[:3, :3] = T[:3, :3] @ rotation_z(math.radians(yaw_correction_deg))
    return T


class OdometryGate:
    """Holds back fixes that the odometry contradicts (module doc). One gate per fix stream.

    cfg: ``accept.odometry`` (may be replaced while running); track: the odometry samples
    (None = no odometry: the gate is a no-op).
    """

    def __init__(self, cfg: OdometryGateConfig | None = None,
                 track: OdometryTrack | None = None) -> None:
        self.cfg = cfg if cfg is not None else OdometryGateConfig()
        self.track = track
        self.stats = GateStats()
        self.reference: Fix | None = None
        self.pending: Fix | None = None
        self.last: GateDecision = GateDecision('off', True)
        self.yaw_bias = YawBias()

    def reset(self) -> None:
        """Forget the reference and any pending fix (e.g. after a map swap)."""
        self.reference = self.pending = None

    def _tolerance(self, travelled: float) -> tuple[float, float]:
        c = self.cfg
        return (c.max_translation_m + c.translation_per_m * travelled,
                c.max_yaw_deg + c.yaw_per_m_deg * travelled)

    def _bias(self) -> float:
        """Yaw bias (deg per m) the predictions are corrected by (0 when not estimated)."""
        limit = self.cfg.max_yaw_bias_per_m_deg
        return float(np.clip(self.yaw_bias.deg_per_m, -limit, limit)) if self.cfg.yaw_bias \
            else 0.0

    def _travelled(self, ref: Fix, stamp_ns: int, T_odom: np.ndarray) -> float:
        travelled = self.track.travelled(ref.stamp_ns, stamp_ns)
        if travelled is None:   # odometry at ref's stamp was known; fall back to displacement
            travelled = float(np.linalg.norm(T_odom[:3, 3] - ref.T_odom_body[:3, 3]))
        return travelled

    def _against(self, ref: Fix, stamp_ns: int, T_map_body: np.ndarray,
                 T_odom: np.ndarray | None) -> tuple[bool, float, float, float, float, float]:
        if T_odom is None:      # the speed bound: at most max_speed_mps since the reference
            travelled = self.cfg.max_speed_mps * abs(stamp_ns - ref.stamp_ns) * 1e-9
            dt, dyaw = pose_difference(ref.T_map_body, T_map_body)
            tol_t = self.cfg.max_translation_m + travelled
            return dt <= tol_t, dt, dyaw, tol_t, 180.0, travelled
        travelled = self._travelled(ref, stamp_ns, T_odom)
        dt, dyaw = pose_difference(predict(ref, T_odom, self._bias() * travelled), T_map_body)
        tol_t, tol_yaw = self._tolerance(travelled)
        return dt <= tol_t and dyaw <= tol_yaw, dt, dyaw, tol_t, tol_yaw, travelled

    def _bias_text(self) -> str:
        b = self._bias()
        return f'; odometry yaw bias {b:+.2f} deg/m taken out' if abs(b) >= 0.005 else ''

    def _learn_bias(self, ref: Fix, fix: Fix, travelled: float) -> None:
        """Feed the yaw error of ``fix`` against ``ref``'s uncorrected odometry prediction
        (both published, both with odometry; ``travelled``: the path between them, as
        ``_against`` measured it) to the bias estimate."""
        if ref.T_odom_body is None or fix.T_odom_body is None:
            return
        self.yaw_bias.update(signed_yaw_error_deg(predict(ref, fix.T_odom_body), fix.T_map_body),
                             travelled)

    def _fresh(self, fix: Fix | None, stamp_ns: int, odometry: bool) -> bool:
        return fix is not None and abs(stamp_ns - fix.stamp_ns) <= self.cfg.max_gap_s * 1e9 \
            and (fix.T_odom_body is not None) == odometry

    def check(self, stamp_ns: int, T_map_body: np.ndarray) -> GateDecision:
        """Decide about one fix (T_map_body at ``stamp_ns``) and update the gate's state."""
        T_map_body = np.asarray(T_map_body, dtype=np.float64)
        if not self.cfg.enabled:
            return self._set(GateDecision('off', True))
        T_odom = self.track.at(stamp_ns) if self.track is not None else None
        if T_odom is None and self.cfg.max_speed_mps <= 0:
            self.stats.unchecked += 1
            return self._set(GateDecision('no_odometry', True))
        fix = Fix(int(stamp_ns), T_map_body, T_odom)
        odometry = T_odom is not None
        if not self._fresh(self.pending, stamp_ns, odometry):
            self.pending = None
        if not self._fresh(self.reference, stamp_ns, odometry):
            if not self.cfg.confirm_first:
                self.reference, self.pending = fix, None
                self.stats.unchecked += 1
                return self._set(GateDecision('reference', True))
            if self.pending is not None:
                self.stats.checked += 1
                confirmed = self._confirm_pending(fix, T_odom)
                if confirmed is not None:
                    return confirmed
            self.pending = fix
            self.stats.held += 1
            return self._set(GateDecision(
                'held', False, f'{REASON}: no earlier fix to check this one against '
                '(accept.odometry.confirm_first); held until the next fix confirms it'))
        self.stats.checked += 1
        ok, dt, dyaw, tol_t, tol_yaw, travelled = self._against(self.reference, stamp_ns,
                                                                T_map_body, T_odom)
        if ok:
            self._learn_bias(self.reference, fix, travelled)
            self.reference, self.pending = fix, None
            self.stats.consistent += 1
            return self._set(GateDecision('consistent', True, '', dt, dyaw, tol_t, tol_yaw,
                                          travelled))
        if self.pending is not None:
            confirmed = self._confirm_pending(fix, T_odom)
            if confirmed is not None:
                return confirmed
        self.pending = fix
        self.stats.held += 1
        if odometry:
            reason = (f'{REASON}: {dt:.1f} m / {dyaw:.1f} deg from the odometry prediction '
                      f'(tolerance {tol_t:.1f} m / {tol_yaw:.1f} deg after {travelled:.1f} m'
                      f'{self._bias_text()}); held until the next fix confirms it')
        else:
            seconds = abs(stamp_ns - self.reference.stamp_ns) * 1e-9
            reason = (f'{REASON}: {dt:.1f} m from the last published fix {seconds:.1f} s '
                      f'earlier, no odometry (tolerance {tol_t:.1f} m at '
                      f'{self.cfg.max_speed_mps:g} m/s); held until the next fix confirms it')
        return self._set(GateDecision('held', False, reason, dt, dyaw, tol_t, tol_yaw,
                                      travelled))

    def _confirm_pending(self, fix: Fix, T_odom: np.ndarray | None) -> GateDecision | None:
        """'confirmed' (``fix`` becomes the reference) when it agrees with the pending fix
        carried forward, else None."""
        p_ok, *p_vals = self._against(self.pending, fix.stamp_ns, fix.T_map_body, T_odom)
        if not p_ok:
            return None
        self._learn_bias(self.pending, fix, p_vals[-1])     # p_vals ends with the path
        self.reference, self.pending = fix, None
        self.stats.confirmed += 1
        return self._set(GateDecision('confirmed', True, '', *p_vals))

    def _set(self, decision: GateDecision) -> GateDecision:
        if decision.status not in ('off', 'not_accepted', 'no_odometry'):
            decision = dataclasses.replace(decision, yaw_bias_deg_per_m=self._bias())
        self.last = decision
        if decision.status == 'held':
            log.info('fix held back: %s', decision.reason)
        return decision

    def apply(self, result: LocalisationResult) -> LocalisationResult:
        """``result`` itself when it passes (or was not accepted); a held fix comes back as a
        copy with ``accepted=False``, no pose and the gate's reason (``registration`` and
        ``matched_index`` kept, so evaluation still scores the estimate)."""
        if not result.accepted or result.T_map_query is None:
            promoted = self._promote(result)
            if promoted is None:
                self.last = GateDecision('not_accepted', False)
                return result
            return promoted
        decision = self.check(result.stamp_ns, result.T_map_query)
        if decision.published:
            self.stats.early += int(result.odometry_confirmed)
            return result
        return dataclasses.replace(result, accepted=False, T_map_query=None, covariance=None,
                                   reason=decision.reason)


    def prior(self, stamp_ns: int) -> OdometryPrior | None:
        """The odometry prediction at ``stamp_ns`` from the (fresh) reference (with
        ``confirm_first`` and no reference: the held first fix) with the near-miss tolerances
        ``near_miss_m`` / ``near_miss_deg`` (+ drift: ``translation_per_m`` and
        ``near_miss_yaw_per_m_deg``); None when the gate is off, ``near_miss_m`` is 0, or
        there is no odometry at the stamp or no fix to predict from. Reads the state only."""
        c = self.cfg
        if not c.enabled or c.near_miss_m <= 0 or self.track is None:
            return None
        T_odom = self.track.at(stamp_ns)
        if T_odom is None:
            return None
        ref = self.reference
        if not self._fresh(ref, stamp_ns, True):
            # confirm_first: a held first fix that the near miss agrees with confirms it
            if not (c.confirm_first and self._fresh(self.pending, stamp_ns, True)):
                return None
            ref = self.pending
        travelled = self._travelled(ref, stamp_ns, T_odom)
        return OdometryPrior(int(stamp_ns), predict(ref, T_odom, self._bias() * travelled),
                             T_odom, c.near_miss_m + c.translation_per_m * travelled,
                             c.near_miss_deg + c.near_miss_yaw_per_m_deg * travelled, travelled)

    def early_prior(self, stamp_ns: int) -> OdometryPrior | None:
        """``prior`` for the localiser's early acceptance (None unless ``early_accept``)."""
        return self.prior(stamp_ns) if self.cfg.early_accept else None

    def _promote(self, result: LocalisationResult) -> LocalisationResult | None:
        """The near miss of ``result`` as an accepted fix when it ``agrees`` with the
        odometry ``prior`` at its stamp, else None."""
        prior = None if result.near_miss is None else self.prior(result.stamp_ns)
        if prior is None:
            return None
        T, cov = result.near_miss
        if not prior.agrees(T):
            return None
        dt, drot = prior.errors(T)
        self.reference = Fix(int(result.stamp_ns), np.asarray(T), prior.T_odom_body)
        self.pending = None
        self.stats.checked += 1
        self.stats.promoted += 1
        self._set(GateDecision('promoted', True, '', dt, drot, prior.tolerance_m,
                               prior.tolerance_deg, prior.travelled_m))
        return dataclasses.replace(result, accepted=True, T_map_query=np.asarray(T),
                                   covariance=np.asarray(cov), reason='')


class GatedLocaliser:
    """A Localiser whose accepted results pass an OdometryGate, one gate per re-ranker (each
    re-ranker is its own stream of fixes); every other attribute is the wrapped localiser's.
    The offline replay (``hotfloc evaluate``) wraps its localiser in this, so it publishes
    what the node publishes."""

    def __init__(self, localiser, cfg: OdometryGateConfig, track: OdometryTrack | None) -> None:
        self._localiser = localiser
        self._cfg, self._track = cfg, track
        self.gates: dict[str, OdometryGate] = {}

    def __getattr__(self, name: str):
        return getattr(self._localiser, name)

    def gate(self, reranker: str | None) -> OdometryGate:
        name = reranker or self._localiser.default_reranker
        if name not in self.gates:
            self.gates[name] = OdometryGate(self._cfg, self._track)
        return self.gates[name]

    def localise(self, submap, reranker: str | None = None) -> LocalisationResult:
        gate = self.gate(reranker)
        return gate.apply(self._localiser.localise(submap, reranker,
                                                   prior=gate.early_prior(submap.stamp_ns)))

    def localise_encoded(self, query, reranker: str | None = None,
                         database=None) -> LocalisationResult:
        gate = self.gate(reranker)
        res = self._localiser.localise_encoded(query, reranker, database=database,
                                               prior=gate.early_prior(query.stamp_ns))
        return gate.apply(res)

    def stats(self) -> dict[str, dict[str, int]]:
        """{re-ranker: GateStats as a dict}."""
        return {name: g.stats.as_dict() for name, g in self.gates.items()}


@dataclass
class BagOdometry:
    """The odometry of a bag: topic and its samples (``track``)."""

    topic: str
    track: OdometryTrack = field(repr=False)


def read_bag_odometry(path: str | Path, topic: str | None = None,
                      exclude: tuple[str, ...] = ()) -> BagOdometry | None:
    """nav_msgs/Odometry of a bag as an OdometryTrack, or None when there is none.

    ``topic`` None picks the only Odometry topic not in ``exclude`` (e.g. the ground-truth
    topic), preferring ``/odom``; a named topic that is missing raises InputError. A folder
    dataset (not a bag) has no odometry.
    """
    from hotfloc_core.errors import InputError
    from hotfloc_core.io import bags

    if not bags.is_bag(path):
        if topic:
            raise InputError(f'{path}: odometry topic {topic!r} needs a bag')
        return None
    topics = bags.list_topics(path)
    found = sorted(t for t, ty in topics.items() if ty == ODOMETRY_TYPE and t not in exclude)
    if topic:
        if topics.get(topic) != ODOMETRY_TYPE:
            raise InputError(f'odometry topic {topic!r} not found in {path}; Odometry topics '
                             f'found: {", ".join(found) or "none"}')
    elif '/odom' in found:
        topic = '/odom'
    elif len(found) == 1:
        topic = found[0]
    else:
        if found:
            log.warning('%s: several odometry topics (%s); none used (pass one)', path,
                        ', '.join(found))
        return None
    stamps, poses = bags.read_poses(path, topic)
    return BagOdometry(topic, OdometryTrack.from_arrays(stamps, poses))
