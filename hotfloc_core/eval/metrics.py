"""Paper-protocol metrics for global localisation (HOTFLoc++ section IV-A).

Place recognition: Recall@N(r) = fraction of evaluated queries for which any of the top-N ranked
candidates lies within r metres (2-D, map-frame x/y) of the query's ground-truth position.
Queries with no database entry within the smallest radius are not evaluated (reference protocol).

Metric localisation: a query is registered successfully when its pose estimate is within
``success_rte_m`` (2 m) and ``success_rre_deg`` (5 deg) of the ground truth. ``success_rate_succ``
counts over the queries whose top-1 candidate is a PR success (within ``pr_success_radius_m``),
``success_rate_all`` over all evaluated queries (a query without any pose estimate is a failure).
``rte_m`` / ``rre_deg`` are means over all estimated poses (all registration pairs).

The estimate scored is the pose of the registration the localiser settled on, accepted by the
gates or not (the paper has no gates); ``accepted_rate`` and ``accepted_precision`` describe the
gates separately.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import rre_deg, rte_m

STAGES = ('preprocess', 'encode', 'retrieve', 'rerank', 'register', 'total')


@dataclass
class QueryRecord:
    """Everything the metrics need about one query, for one method.

    T_map_gt: (4, 4) float64 ground-truth pose of the query body in the map frame.
    ranked_indices: (k,) int64 database indices in final ranked order (best first).
    T_map_est: (4, 4) float64 estimated query pose in the map frame, None when no registration
        produced one.
    accepted: whether the localiser's gates accepted the estimate.
    timings_ms: per-stage wall time in milliseconds (keys from ``STAGES``; missing = not run).
    matched_index: database index of the candidate whose registration gave T_map_est (None:
        unknown or none); the registration peers register exactly this pair.
    confidence: the score the method's acceptance gate thresholds (ours: inliers of the settled
        registration; peers: their registration's inliers); None when there is none.
    passes_other_gates: whether the estimate passes the gates other than the confidence
        threshold (ours: inlier ratio and re-rank score); see hotfloc_core.eval.gates.
    settled: ours: the settled registration's numbers and the localiser's reason
        (``settled_summary``), written per query to the JSON; empty for peers.
    """

    stamp_ns: int
    T_map_gt: np.ndarray
    ranked_indices: np.ndarray
    T_map_est: np.ndarray | None
    accepted: bool = False
    timings_ms: dict[str, float] = field(default_factory=dict)
    matched_index: int | None = None
    confidence: float | None = None
    passes_other_gates: bool = True
    settled: dict = field(default_factory=dict)


def radius_key(r: float) -> str:
    """JSON key of a radius in metres: shortest form, '3', '10', '2.5'."""
    return f'{float(r):g}'


def planar_distances(query_xy: np.ndarray, db_xy: np.ndarray) -> np.ndarray:
    """(2,) query x/y and (M, 2) database x/y (metres, map frame) -> (M,) 2-D distances."""
    return np.linalg.norm(np.asarray(db_xy, dtype=np.float64) - query_xy[None, :2], axis=1)


def pose_errors(T_est: np.ndarray | None, T_gt: np.ndarray) -> tuple[float, float]:
    """(RTE metres, RRE degrees) of an estimate; (inf, inf) when there is none."""
    if T_est is None:
        return float('inf'), float('inf')
    return rte_m(T_est, T_gt), rre_deg(T_est, T_gt)


@dataclass
class PerQuery:
    """Per-query derived values (used by metrics, report and plots)."""

    evaluated: np.ndarray          # (Q,) bool: a database entry lies within min(radii)
    top_dist_m: np.ndarray         # (Q, k) float64 2-D distance of each ranked candidate
    rte_m: np.ndarray              # (Q,) float64, inf without estimate
    rre_deg: np.ndarray            # (Q,) float64, inf without estimate
    reg_success: np.ndarray        # (Q,) bool
    accepted: np.ndarray           # (Q,) bool
    gt_xy: np.ndarray              # (Q, 2) float64 metres
    selected_dist_m: np.ndarray | None = None  # (Q,) 2-D distance of the matched entry (inf:
    #                                              none); None when no record names one
    place_dist_m: np.ndarray | None = None     # (Q,) 2-D distance of the place after
    #                                              registration (``registered_place``)


def registered_place(rec: QueryRecord, db_xy: np.ndarray) -> int | None:
    """The map entry a query's published pose puts it at: of the ranked candidates, the one
    nearest (2-D) to the accepted estimate; the ranked top-1 when no pose was accepted; None
    for an empty list. Registration is a metric position estimate, so it tells apart
    neighbouring entries (~3 m apart along a path) that look alike to every re-ranking
    score."""
    idx = np.asarray(rec.ranked_indices, dtype=np.int64)
    if len(idx) == 0:
        return None
    if not rec.accepted or rec.T_map_est is None:
        return int(idx[0])
    return int(idx[np.argmin(planar_distances(rec.T_map_est[:2, 3], db_xy[idx]))])


def per_query(records: list[QueryRecord], db_xy: np.ndarray, radii_m: list[float],
              success_rte_m: float = 2.0, success_rre_deg: float = 5.0) -> PerQuery:
    """Derive the per-query arrays from the records; ``db_xy`` is (M, 2) map-frame metres."""
    if not records:
        raise InputError('no queries to evaluate')
    db_xy = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    if len(db_xy) == 0:
        raise InputError('the map has no entries')
    k = max(len(r.ranked_indices) for r in records)
    top = np.full((len(records), k), np.inf)
    evaluated = np.zeros(len(records), bool)
    rte = np.full(len(records), np.inf)
    rre = np.full(len(records), np.inf)
    selected = np.full(len(records), np.inf)
    place = np.full(len(records), np.inf)
    for q, rec in enumerate(records):
        d = planar_distances(rec.T_map_gt[:2, 3], db_xy)
        if rec.matched_index is not None:
            selected[q] = d[int(rec.matched_index)]
        at = registered_place(rec, db_xy)
        if at is not None:
            place[q] = d[at]
        evaluated[q] = bool((d <= min(radii_m)).any())
        idx = np.asarray(rec.ranked_indices, dtype=np.int64)
        top[q, :len(idx)] = d[idx]
        rte[q], rre[q] = pose_errors(rec.T_map_est, rec.T_map_gt)
    reg_ok = (rte < success_rte_m) & (rre < success_rre_deg)
    any_selected = any(r.matched_index is not None for r in records)
    return PerQuery(evaluated, top, rte, rre, reg_ok,
                    np.array([r.accepted for r in records], bool),
                    np.array([r.T_map_gt[:2, 3] for r in records], np.float64),
                    selected if any_selected else None, place)


def recall_curve(top_dist_m: np.ndarray, radius_m: float, max_n: int | None = None) -> np.ndarray:
    """(Q, k) ranked candidate distances -> (n,) Recall@1..n within ``radius_m``."""
    hits = top_dist_m <= radius_m
    n = hits.shape[1] if max_n is None else min(max_n, hits.shape[1])
    if hits.shape[0] == 0:
        return np.zeros(n)
    return np.cumsum(hits[:, :n], axis=1).astype(bool).mean(axis=0)


def _mean_std(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {'mean': float('nan'), 'std': float('nan')}
    return {'mean': float(v.mean()), 'std': float(v.std())}


def runtime_summary(records: list[QueryRecord]) -> dict[str, dict[str, float]]:
    """{stage: {mean, std}} in milliseconds over the queries that ran the stage."""
    out = {}
    for stage in STAGES:
        vals = [r.timings_ms[stage] for r in records if stage in r.timings_ms]
        if vals:
            out[stage] = _mean_std(vals)
    return out


def _finite_mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def _finite_median(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


def compute_metrics(records: list[QueryRecord], db_xy: np.ndarray, radii_m: list[float],
                    success_rte_m: float = 2.0, success_rre_deg: float = 5.0,
                    pr_success_radius_m: float | None = None) -> dict:
    """The `results.<method>` object of the metrics JSON (DESIGN.md section 3).

    Keys: recall_at_1, recall_at_5 ({radius_key: fraction}), success_rate_succ, success_rate_all,
    rte_m, rre_deg (means over estimated poses; None if there are none), runtime_ms
    ({stage: {mean, std}}), num_queries (evaluated); extras: num_skipped, recall_curve,
    rte_median_m, rre_median_deg, num_estimates, accepted_rate, accepted_precision,
    recall_at_1_selected ({radius_key: share of evaluated queries whose selected map entry, the
    one the pose was registered against, lies within r}; None without matched indices),
    recall_at_1_registered ({radius_key: share of evaluated queries whose ``registered_place``,
    the ranked candidate nearest to the published pose, else the ranked top-1, lies within r}),
    published ({localised, wrong, silent}: shares of evaluated queries whose pose the gates
    published and that is within the success thresholds / published and outside them / not
    published: what a robot running the node gets).
    Fractions are in [0, 1]; None when their denominator is empty (e.g. no evaluated query).
    ``pr_success_radius_m`` defaults to the largest radius.
    """
    radii = sorted(float(r) for r in radii_m)
    pq = per_query(records, db_xy, radii, success_rte_m, success_rre_deg)
    ev = pq.evaluated
    n_eval = int(ev.sum())
    top = pq.top_dist_m[ev]
    pr_r = radii[-1] if pr_success_radius_m is None else float(pr_success_radius_m)
    pr_ok = top[:, 0] <= pr_r if n_eval else np.zeros(0, bool)
    reg_ok = pq.reg_success[ev]
    acc = pq.accepted[ev]
    has_est = np.isfinite(pq.rte_m[ev])

    def frac(num: np.ndarray, den_mask: np.ndarray | None = None) -> float | None:
        den = int(den_mask.sum()) if den_mask is not None else len(num)
        sel = num[den_mask] if den_mask is not None else num
        return float(sel.sum() / den) if den else None

    return {
        'recall_at_1': {radius_key(r): float(recall_curve(top, r, 1)[-1]) if n_eval else None
                        for r in radii},
        'recall_at_5': {radius_key(r): float(recall_curve(top, r, 5)[-1]) if n_eval else None
                        for r in radii},
        'success_rate_succ': frac(reg_ok, pr_ok),
        'success_rate_all': frac(reg_ok),
        'rte_m': _finite_mean(pq.rte_m[ev]),
        'rre_deg': _finite_mean(pq.rre_deg[ev]),
        'runtime_ms': runtime_summary(records),   # every processed query, evaluated or not
        'num_queries': n_eval,
        'num_skipped': int(len(records) - n_eval),
        'num_estimates': int(has_est.sum()),
        'rte_median_m': _finite_median(pq.rte_m[ev]),
        'rre_median_deg': _finite_median(pq.rre_deg[ev]),
        'accepted_rate': frac(acc),
        'accepted_precision': frac(reg_ok, acc),
        'published': {'localised': frac(acc & reg_ok), 'wrong': frac(acc & ~reg_ok),
                      'silent': frac(~acc)},
        'recall_curve': {radius_key(r): [float(v) for v in recall_curve(top, r)]
                         for r in radii} if n_eval else {},
        'pr_success_radius_m': pr_r,
        'recall_at_1_selected': {
            radius_key(r): float((pq.selected_dist_m[ev] <= r).mean())
            if n_eval and pq.selected_dist_m is not None else None for r in radii},
        'recall_at_1_registered': {
            radius_key(r): float((pq.place_dist_m[ev] <= r).mean()) if n_eval else None
            for r in radii},
    }
