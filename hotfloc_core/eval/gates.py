"""Confidence gates of an evaluation: precision-recall over the acceptance threshold, and the
gate given to each peer that has a confidence.

A record's ``confidence`` is the score its gate thresholds: ours, the inlier count of the
registration the localiser settled on (the ``accept.min_inliers`` gate); the registration peers,
their registration's inlier count (open3d RANSAC inlier correspondences, KISS-Matcher final
inliers). At threshold t a query is published when its confidence >= t and it passes the other
gates (``QueryRecord.passes_other_gates``: ours, ``accept.min_inlier_ratio`` and
``accept.min_rerank_score``; peers have none). Over the evaluated queries:

- precision(t) = published and within the success thresholds / published (None: none published);
- recall(t) = published and within the success thresholds / evaluated queries, i.e. the
  *localised* rate of the operating table (at the lowest threshold it is SR all restricted to the
  queries passing the other gates);
- wrong(t) = published and outside the success thresholds / evaluated queries.

At our shipped threshold this re-gating reproduces the localiser's inlier-gate decision (the
settled registration is the most-inliers one among those passing); fixes published below it
(an agreeing pair of map entries, a near miss that the odometry confirms: during registration,
``accept.odometry.early_accept``, or after it, the gate's promotion) count only at thresholds at
or below their inliers, so the curve's operating point can lie below the published rate; at
other thresholds it re-gates
the settled registration only (with ``most_inliers`` exact above the shipped threshold; below it,
a query whose settled registration fails another gate stays silent even where a weaker attempt
would have passed).

Peer gate, tuned the way ours is judged: the evaluated queries, in query order, alternate between
a tuning split (even positions) and a test split (odd positions). The precision target is the
precision our shipped gate reaches on the tuning split (``reference``: the ranking the peers
register; ``FALLBACK_PRECISION_TARGET`` when ours publishes nothing there). A peer's threshold is
the lowest of its recorded confidences at which its precision on the tuning split reaches the
target (the most queries published at that precision); None when no threshold does (the gated
peer then publishes nothing). The gated peer and ours are both scored on the test split.
"""

from __future__ import annotations

import numpy as np

from hotfloc_core.eval.metrics import QueryRecord, per_query

FALLBACK_PRECISION_TARGET = 0.95
SPLIT = 'evaluated queries in query order alternate: even positions tune, odd positions are scored'


def gate_arrays(records: list[QueryRecord], evaluated: np.ndarray, success: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(confidence (E,) float64, -inf without one; passes other gates (E,) bool; success (E,)
    bool) over the evaluated queries, or None when no record carries a confidence."""
    if not any(r.confidence is not None for r in records):
        return None
    conf = np.array([-np.inf if r.confidence is None else float(r.confidence) for r in records])
    other = np.array([bool(r.passes_other_gates) for r in records])
    return conf[evaluated], other[evaluated], np.asarray(success, bool)[evaluated]


def published_counts(conf: np.ndarray, other_ok: np.ndarray, success: np.ndarray,
                     thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(published (T,) int, published and successful (T,) int) at each threshold."""
    sel = other_ok & np.isfinite(conf)
    pub = np.sort(conf[sel])
    loc = np.sort(conf[sel & success])
    t = np.asarray(thresholds, dtype=np.float64)
    return (len(pub) - np.searchsorted(pub, t, 'left'),
            len(loc) - np.searchsorted(loc, t, 'left'))


def _ratio(num: int, den: int) -> float | None:
    return float(num) / den if den else None


def pr_curve(conf: np.ndarray, other_ok: np.ndarray, success: np.ndarray,
             operating_threshold: float | None, confidence_name: str, operating_label: str
             ) -> dict | None:
    """The ``pr_curve`` object: thresholds (every recorded confidence and the operating one,
    ascending) with precision / recall / wrong, and the operating point; None without any
    finite confidence or evaluated query."""
    n = len(conf)
    finite = conf[np.isfinite(conf)]
    if n == 0 or finite.size == 0:
        return None
    ts = np.unique(finite)
    if operating_threshold is not None and np.isfinite(operating_threshold):
        ts = np.unique(np.r_[ts, float(operating_threshold)])
    n_pub, n_loc = published_counts(conf, other_ok, success, ts)
    out = {'confidence': confidence_name, 'threshold': [float(t) for t in ts],
           'precision': [_ratio(a, b) for a, b in zip(n_loc, n_pub)],
           'recall': [float(a) / n for a in n_loc],
           'wrong': [float(b - a) / n for a, b in zip(n_loc, n_pub)],
           'num_queries': n, 'operating_point': None}
    if operating_threshold is not None:
        p, lo = published_counts(conf, other_ok, success, np.array([operating_threshold]))
        out['operating_point'] = {'label': operating_label, 'threshold': float(
            operating_threshold), 'precision': _ratio(lo[0], p[0]), 'recall': float(lo[0]) / n,
            'wrong': float(p[0] - lo[0]) / n}
    return out


def tune_threshold(conf: np.ndarray, other_ok: np.ndarray, success: np.ndarray,
                   target: float) -> tuple[float | None, float | None]:
    """(lowest recorded confidence whose precision reaches ``target``, that precision); (None,
    None) when no threshold reaches it."""
    ts = np.unique(conf[np.isfinite(conf)])
    if ts.size == 0:
        return None, None
    n_pub, n_loc = published_counts(conf, other_ok, success, ts)
    for t, p, lo in zip(ts, n_pub, n_loc):
        if p and lo / p >= target - 1e-12:
            return float(t), float(lo / p)
    return None, None


def published(accepted: np.ndarray, success: np.ndarray) -> dict[str, float | None]:
    """{localised, wrong, silent} shares of the given queries (None when there are none)."""
    n = len(accepted)
    if n == 0:
        return {'localised': None, 'wrong': None, 'silent': None}
    return {'localised': float((accepted & success).sum() / n),
            'wrong': float((accepted & ~success).sum() / n),
            'silent': float((~accepted).sum() / n)}


def split_masks(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(tuning (n,) bool, test (n,) bool): even / odd positions."""
    tune = np.arange(n) % 2 == 0
    return tune, ~tune


def gate_summary(records: dict[str, list[QueryRecord]], db_xy: np.ndarray, radii_m: list[float],
                 peer_names: tuple[str, ...], reference: str | None,
                 gate_thresholds: dict[str, float], confidence_names: dict[str, str],
                 success_rte_m: float = 2.0, success_rre_deg: float = 5.0) -> dict:
    """{'curves': {method: pr_curve}, 'peers': {peer: gated object}, 'tuning': object or None}.

    ``gate_thresholds`` holds the shipped threshold of the gated methods (ours); each peer with a
    confidence gets the tuned one (its curve's operating point).
    """
    arrays, evaluated = {}, None
    for method, recs in records.items():
        pq = per_query(recs, db_xy, radii_m, success_rte_m, success_rre_deg)
        evaluated = pq.evaluated
        got = gate_arrays(recs, pq.evaluated, pq.reg_success)
        if got is not None:
            arrays[method] = got + (pq.accepted[pq.evaluated],)
    curves, peers, tuning = {}, {}, None
    for method, (conf, other, ok, _) in arrays.items():
        if method in peer_names:
            continue
        curve = pr_curve(conf, other, ok, gate_thresholds.get(method),
                         confidence_names.get(method, 'confidence'), 'shipped accept.min_inliers')
        if curve is not None:
            curves[method] = curve
    gated_peers = [p for p in arrays if p in peer_names]
    if gated_peers and evaluated is not None and evaluated.any():
        tune, test = split_masks(int(evaluated.sum()))
        target, source = FALLBACK_PRECISION_TARGET, 'fixed (no reference)'
        ref_pub = None
        if reference in arrays:
            _, _, ok, acc = arrays[reference]
            ref_precision = _ratio(int((acc & ok)[tune].sum()), int(acc[tune].sum()))
            thr = gate_thresholds.get(reference)
            if ref_precision is not None:
                target = ref_precision
                at = '' if thr is None else f' at accept.min_inliers = {thr:g}'
                source = f'precision of {reference}{at}'
            else:
                source = f'fixed: {reference} publishes nothing there'
            ref_pub = published(acc[test], ok[test])
        tuning = {'split': SPLIT, 'tuning_queries': int(tune.sum()),
                  'test_queries': int(test.sum()), 'precision_target': target,
                  'target_from': source, 'reference': reference,
                  'reference_published': ref_pub}
        for p in gated_peers:
            conf, other, ok, _ = arrays[p]
            thr, prec = tune_threshold(conf[tune], other[tune], ok[tune], target)
            acc = other & (conf >= thr) if thr is not None else np.zeros(len(conf), bool)
            name = confidence_names.get(p, 'confidence')
            peers[p] = {'gate': f'{name} >= {thr:g}' if thr is not None else
                        f'{name}: target precision not reached, publishes nothing',
                        'confidence': name, 'threshold': thr, 'precision_tuning': prec,
                        'published': published(acc[test], ok[test]),
                        'accepted_precision': _ratio(int((acc & ok)[test].sum()),
                                                     int(acc[test].sum())),
                        'num_queries': int(test.sum())}
            curve = pr_curve(conf, other, ok, thr, name, 'tuned gate')
            if curve is not None:
                curves[p] = curve
    return {'curves': curves, 'peers': peers, 'tuning': tuning}
