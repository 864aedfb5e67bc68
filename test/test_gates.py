"""Acceptance-threshold gates of an evaluation: precision-recall curves, the peers' tuned gates,
and how the JSON and report carry them (hand-made records, seeded)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hotfloc_core.eval.gates import (
    gate_summary,
    pr_curve,
    published_counts,
    split_masks,
    tune_threshold,
)
from hotfloc_core.eval.metrics import QueryRecord, compute_metrics
from hotfloc_core.eval.peers import PEER_NAMES
from hotfloc_core.eval.report import (
    build_payload,
    gated_peers_table,
    operating_table,
    write_json,
    write_markdown,
)
from hotfloc_core.eval.runner import EvalRun
from hotfloc_core.geometry import make_transform

DB_XY = np.c_[np.arange(0.0, 200.0, 5.0), np.zeros(40)]     # 40 entries, 5 m apart


def pose(x: float) -> np.ndarray:
    return make_transform(np.eye(3), [x, 0.0, 0.0])


def test_pr_curve_known_values():
    conf = np.array([10.0, 20.0, 30.0, 40.0, -np.inf, 50.0])
    success = np.array([False, True, False, True, False, True])
    other = np.array([True, True, True, True, True, False])   # the 50-inlier one fails a gate
    c = pr_curve(conf, other, success, 25.0, 'inliers', 'shipped')
    assert c['threshold'] == [10.0, 20.0, 25.0, 30.0, 40.0, 50.0]
    assert c['precision'] == pytest.approx([0.5, 2 / 3, 0.5, 0.5, 1.0, None])
    assert c['recall'] == pytest.approx([2 / 6, 2 / 6, 1 / 6, 1 / 6, 1 / 6, 0.0])
    assert c['wrong'] == pytest.approx([2 / 6, 1 / 6, 1 / 6, 1 / 6, 0.0, 0.0])
    op = c['operating_point']
    assert op['threshold'] == 25.0 and op['precision'] == 0.5 and op['recall'] == 1 / 6
    assert pr_curve(np.full(3, -np.inf), np.ones(3, bool), np.ones(3, bool), 5.0, 'x', 'y') \
        is None


def test_tune_threshold_takes_the_lowest_reaching_the_target():
    conf = np.array([10.0, 20.0, 30.0, 40.0])
    success = np.array([False, True, False, True])
    other = np.ones(4, bool)
    assert tune_threshold(conf, other, success, 0.6) == (20.0, pytest.approx(2 / 3))
    assert tune_threshold(conf, other, success, 0.7) == (40.0, 1.0)
    assert tune_threshold(conf, other, success, 0.5) == (10.0, 0.5)
    assert tune_threshold(conf, other, np.zeros(4, bool), 0.1) == (None, None)
    assert tune_threshold(np.full(2, -np.inf), np.ones(2, bool), np.ones(2, bool), 0.1) == \
        (None, None)


def test_published_counts_match_brute_force():
    rng = np.random.default_rng(5)
    conf = rng.integers(0, 30, 200).astype(float)
    conf[rng.random(200) < 0.1] = -np.inf
    other, success = rng.random(200) < 0.8, rng.random(200) < 0.5
    ts = np.arange(-1.0, 32.0)
    n_pub, n_loc = published_counts(conf, other, success, ts)
    for t, p, lo in zip(ts, n_pub, n_loc):
        pub = other & (conf >= t)
        assert p == pub.sum() and lo == (pub & success).sum()


def _records(rng, n: int, far: set[int]):
    """Ours (msgv, 70-inlier gate) and two peers on n queries; queries in ``far`` lie 100 m
    beyond the map (not evaluated). Right estimates have more inliers on average."""
    ours, kiss, sc = [], [], []
    for q in range(n):
        x = 500.0 if q in far else 5.0 * (q % 40)
        T_gt = pose(x)
        right = rng.random() < 0.7
        est = T_gt if right else pose(x + 12.0)
        inl = float(rng.normal(110 if right else 50, 30))
        other = bool(rng.random() < 0.9)
        ours.append(QueryRecord(q, T_gt, np.array([q % 40]), est, bool(inl >= 70 and other),
                                confidence=inl, passes_other_gates=other))
        k_right = rng.random() < 0.5
        k_conf = float(rng.normal(40 if k_right else 15, 10))
        kiss.append(QueryRecord(q, T_gt, np.array([q % 40]), T_gt if k_right else pose(x + 9.0),
                                True, confidence=k_conf))
        s_est = T_gt if rng.random() < 0.3 else pose(x - 20.0)
        sc.append(QueryRecord(q, T_gt, np.array([q % 40]), s_est, True))   # no confidence
    return {'msgv': ours, 'kiss_matcher': kiss, 'scan_context': sc}


def _run(seed: int = 0, n: int = 60, far=frozenset({3, 17, 40})) -> EvalRun:
    records = _records(np.random.default_rng(seed), n, set(far))
    return EvalRun(records, DB_XY, num_inputs=n, pair_method='msgv',
                   gate_thresholds={'msgv': 70.0},
                   confidence_names={'msgv': 'inliers', 'kiss_matcher': 'KISS inliers'})


def test_peer_gate_is_tuned_on_even_queries_and_scored_on_odd():
    run = _run()
    g = gate_summary(run.records, run.db_xy, [3.0], PEER_NAMES, 'msgv', run.gate_thresholds,
                     run.confidence_names)
    ev = np.array([r.T_map_gt[0, 3] < 300 for r in run.records['msgv']])
    assert ev.sum() == 57
    tune, test = split_masks(57)
    t = g['tuning']
    assert t['tuning_queries'] == 29 and t['test_queries'] == 28

    def arrays(method):
        recs = [r for r, e in zip(run.records[method], ev) if e]
        ok = np.array([np.linalg.norm(r.T_map_est[:3, 3] - r.T_map_gt[:3, 3]) < 2 for r in recs])
        conf = np.array([np.inf if r.confidence is None else r.confidence for r in recs])
        return recs, ok, conf

    ours, ok, conf = arrays('msgv')
    acc = np.array([r.accepted for r in ours])
    assert t['precision_target'] == pytest.approx((acc & ok)[tune].sum() / acc[tune].sum())
    assert t['reference_published']['wrong'] == pytest.approx((acc & ~ok)[test].mean())
    # our curve's operating point is exactly the accept decision (all evaluated queries)
    op = g['curves']['msgv']['operating_point']
    assert op['threshold'] == 70.0
    assert op['recall'] == pytest.approx((acc & ok).mean())
    assert op['wrong'] == pytest.approx((acc & ~ok).mean())

    _, k_ok, k_conf = arrays('kiss_matcher')
    gated = g['peers']['kiss_matcher']
    # brute force: the lowest tuning confidence reaching the target precision
    best = None
    for thr in sorted(set(k_conf[tune])):
        pub = k_conf[tune] >= thr
        if pub.any() and (pub & k_ok[tune]).sum() / pub.sum() >= t['precision_target'] - 1e-12:
            best = thr
            break
    assert best is not None and gated['threshold'] == best
    pub_test = k_conf[test] >= best
    assert gated['published']['localised'] == pytest.approx((pub_test & k_ok[test]).mean())
    assert gated['published']['wrong'] == pytest.approx((pub_test & ~k_ok[test]).mean())
    assert gated['num_queries'] == 28 and 'KISS inliers >= ' in gated['gate']
    assert g['curves']['kiss_matcher']['operating_point']['threshold'] == best
    # a peer without a confidence gets neither a gate nor a curve
    assert 'scan_context' not in g['peers'] and 'scan_context' not in g['curves']


def test_payload_report_and_plot_carry_the_gates(tmp_path):
    from hotfloc_core.eval.plots import write_plots

    run = _run(seed=1)
    payload = build_payload(run, radii_m=[3.0, 10.0], map_path='m', queries='q', weights='w',
                            config={}, version='0')
    res = payload['results']
    # existing keys unchanged: the same object compute_metrics gives, plus the new keys
    plain = compute_metrics(run.records['msgv'], DB_XY, [3.0, 10.0])
    assert {k: v for k, v in res['msgv'].items() if k != 'pr_curve'} == plain
    assert 'gated' not in res['msgv'] and 'pr_curve' in res['msgv']
    assert set(res['peers']['kiss_matcher']) >= {'gated', 'pr_curve', 'published'}
    # the ungated peer publishes every estimate: its wrong rate is all its wrong estimates
    sc = res['peers']['scan_context']
    assert sc['published']['silent'] == 0.0
    assert sc['published']['wrong'] == pytest.approx(1.0 - sc['success_rate_all'])
    assert sc['published']['wrong'] > 0.3
    assert f"| peer: scan_context | {100 * sc['published']['localised']:.1f} | " \
        f"{100 * sc['published']['wrong']:.1f} |" in operating_table(payload)
    table = gated_peers_table(payload)
    assert '| msgv | inliers >= 70 (shipped)' in table and '| peer: kiss_matcher |' in table
    assert 'scan_context' not in table
    assert payload['peer_gate']['reference'] == 'msgv'
    path = write_json(payload, tmp_path / 'metrics.json')
    back = json.loads(path.read_text())
    assert back['results']['peers']['kiss_matcher']['gated']['threshold'] == \
        res['peers']['kiss_matcher']['gated']['threshold']
    plots = write_plots(run, tmp_path, [3.0, 10.0])
    assert (tmp_path / 'precision_recall.png').stat().st_size > 1000
    text = write_markdown(payload, tmp_path / 'report.md', plots).read_text()
    assert text.index('What the node publishes') < text.index('Peers behind a gate') < \
        text.index('paper protocol')
    assert 'precision_recall.png' in text and 'Acceptance threshold operating points' in text


def test_no_confidence_no_gate_sections(tmp_path):
    run = _run(seed=2)
    for recs in run.records.values():
        for r in recs:
            r.confidence = None
    payload = build_payload(run, radii_m=[3.0], map_path='m', queries='q', weights='w',
                            config={}, version='0')
    assert payload['peer_gate'] is None and gated_peers_table(payload) is None
    assert 'pr_curve' not in payload['results']['msgv']
    text = write_markdown(payload, tmp_path / 'r.md').read_text()
    assert 'Peers behind a gate' not in text
