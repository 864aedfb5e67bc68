"""Metrics JSON (DESIGN.md section 3), the Markdown report and the console table."""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np

from hotfloc_core.eval.gates import gate_summary
from hotfloc_core.eval.metrics import compute_metrics, radius_key
from hotfloc_core.eval.peers import PEER_NAMES
from hotfloc_core.eval.runner import EvalRun

STAGE_ORDER = ('preprocess', 'encode', 'retrieve', 'rerank', 'register')


def build_payload(run: EvalRun, *, radii_m: list[float], map_path: str, queries: str,
                  weights: str, config: dict, version: str, success_rte_m: float = 2.0,
                  success_rre_deg: float = 5.0, pr_success_radius_m: float | None = None,
                  model_fingerprint: str = '', extra: dict | None = None) -> dict:
    """The evaluate JSON: top-level map, queries, weights, config, hotfloc_version, results.

    results.<reranker> and results.peers.<peer> each hold compute_metrics' object, plus
    ``pr_curve`` (methods with a confidence; hotfloc_core.eval.gates) and, for peers with a
    confidence, ``gated`` (the peer behind a gate tuned to our precision); ``peer_gate``
    describes that tuning (None without such peers).
    """
    gates = gate_summary(run.records, run.db_xy, radii_m, PEER_NAMES, run.pair_method,
                         run.gate_thresholds, run.confidence_names, success_rte_m,
                         success_rre_deg)
    results: dict = {}
    for method, records in run.records.items():
        m = compute_metrics(records, run.db_xy, radii_m, success_rte_m, success_rre_deg,
                            pr_success_radius_m)
        if method in gates['curves']:
            m['pr_curve'] = gates['curves'][method]
        if method in gates['peers']:
            m['gated'] = gates['peers'][method]
        if method in PEER_NAMES:
            results.setdefault('peers', {})[method] = m
        else:
            results[method] = m
    payload = {
        'map': str(map_path), 'queries': str(queries), 'weights': str(weights),
        'config': config, 'hotfloc_version': version,
        'model_fingerprint': model_fingerprint,
        'created_utc': _dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds'),
        'protocol': {'recall_radii_m': [float(r) for r in radii_m],
                     'success_rte_m': success_rte_m, 'success_rre_deg': success_rre_deg,
                     'pr_success_radius_m': pr_success_radius_m or max(radii_m),
                     'distance': '2-D (map x/y)',
                     'peers_register_ranking_of': run.pair_method,
                     'peer_settings': dict(run.peer_settings)},
        'num_inputs': run.num_inputs, 'input_errors': run.input_errors,
        'results': results,
        'peer_gate': gates['tuning'],
        'per_query': per_query_rows(run, success_rte_m, success_rre_deg),
    }
    if extra:
        payload.update(extra)
    return payload


def per_query_rows(run: EvalRun, success_rte_m: float = 2.0, success_rre_deg: float = 5.0
                   ) -> dict[str, list[dict]]:
    """{method: [{stamp_ns, top5 (map indices), T_map_est (16 floats row-major or None),
    accepted, rte_m, rre_deg, success, runtime_ms[, settled]}]} in query order (for re-scoring,
    cross-checks and latency percentiles); ``runtime_ms``: {stage: ms} of this query (the
    stages it ran, ``total`` included); ``settled`` (ours only): the settled registration's map
    entry, inliers, correspondences, inlier ratio, fitness, yaw flatness, guided, refined and
    the reason."""
    from hotfloc_core.eval.metrics import pose_errors

    out = {}
    for method, records in run.records.items():
        rows = []
        for r in records:
            rte, rre = pose_errors(r.T_map_est, r.T_map_gt)
            rows.append({'stamp_ns': int(r.stamp_ns),
                         'top5': [int(i) for i in r.ranked_indices[:5]],
                         'T_map_est': None if r.T_map_est is None else
                         [float(v) for v in np.asarray(r.T_map_est).reshape(-1)],
                         'accepted': bool(r.accepted), 'rte_m': rte, 'rre_deg': rre,
                         'success': bool(rte < success_rte_m and rre < success_rre_deg),
                         'runtime_ms': {k: float(v) for k, v in r.timings_ms.items()}})
            if r.settled:
                rows[-1]['settled'] = dict(r.settled)
        out[method] = rows
    return out


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def write_json(payload: dict, path: str | Path) -> Path:
    """Write the payload (NaN/inf become null) atomically via a temporary file."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + '.tmp')
    tmp.write_text(json.dumps(_json_safe(payload), indent=2, allow_nan=False) + '\n')
    tmp.replace(p)
    return p


def method_rows(payload: dict) -> list[tuple[str, dict]]:
    """(label, metrics) rows: re-rankers in none/sgv/polar/msgv order, then peers."""
    res = payload['results']
    rows = [(m, res[m]) for m in ('none', 'sgv', 'polar', 'msgv') if m in res]
    rows += [(m, v) for m, v in res.items() if m not in ('none', 'sgv', 'polar', 'msgv', 'peers')]
    rows += [(f'peer: {m}', v) for m, v in res.get('peers', {}).items()]
    return rows


def _pct(x) -> str:
    return '-' if x is None else f'{100 * x:.1f}'


def _num(x, fmt: str = '.2f') -> str:
    return '-' if x is None or (isinstance(x, float) and not math.isfinite(x)) else \
        format(x, fmt)


def operating_table(payload: dict) -> str:
    """Markdown table of what the node publishes per method: localised / wrong / silent."""
    lines = ['| method | localised | wrong | silent | total ms | queries |',
             '|---|---|---|---|---|---|']
    for label, m in method_rows(payload):
        pub = m.get('published') or {}
        total = m.get('runtime_ms', {}).get('total', {}).get('mean')
        lines.append(f"| {label} | {_pct(pub.get('localised'))} | {_pct(pub.get('wrong'))} | "
                     f"{_pct(pub.get('silent'))} | {_num(total, '.0f')} | {m['num_queries']} |")
    return '\n'.join(lines)


def gated_peers_table(payload: dict) -> str | None:
    """Markdown table of the peers behind their tuned gates next to ours, on the test split
    (None when no peer has a confidence)."""
    tuning = payload.get('peer_gate')
    peers = {m: v['gated'] for m, v in payload['results'].get('peers', {}).items()
             if 'gated' in v}
    if not tuning or not peers:
        return None
    lines = ['| method | gate | localised | wrong | silent | precision | queries |',
             '|---|---|---|---|---|---|---|']
    ref = tuning.get('reference_published')
    if ref is not None:
        m = payload['results'][tuning['reference']]
        thr = m.get('pr_curve', {}).get('operating_point') or {}
        gate = f"inliers >= {thr['threshold']:g} (shipped)" if thr else 'shipped'
        den = (ref['localised'] or 0) + (ref['wrong'] or 0)
        lines.append(f"| {tuning['reference']} | {gate} | {_pct(ref['localised'])} | "
                     f"{_pct(ref['wrong'])} | {_pct(ref['silent'])} | "
                     f"{_pct(ref['localised'] / den if den else None)} | "
                     f"{tuning['test_queries']} |")
    for name, g in peers.items():
        pub = g['published']
        lines.append(f"| peer: {name} | {g['gate']} | {_pct(pub['localised'])} | "
                     f"{_pct(pub['wrong'])} | {_pct(pub['silent'])} | "
                     f"{_pct(g['accepted_precision'])} | {g['num_queries']} |")
    return '\n'.join(lines)


def pr_table(payload: dict) -> str | None:
    """Markdown table of each curve's operating point (None without curves)."""
    rows = [(label, m['pr_curve']) for label, m in method_rows(payload) if m.get('pr_curve')]
    if not rows:
        return None
    lines = ['| method | confidence | operating point | threshold | precision | localised | '
             'wrong | best localised at >= that precision |', '|---|---|---|---|---|---|---|---|']
    for label, c in rows:
        op = c.get('operating_point') or {}
        best = None
        if op.get('precision') is not None:
            best = max((r for p, r in zip(c['precision'], c['recall'])
                        if p is not None and p >= op['precision'] - 1e-12), default=None)
        lines.append(f"| {label} | {c['confidence']} | {op.get('label', '-')} | "
                     f"{_num(op.get('threshold'), 'g')} | {_pct(op.get('precision'))} | "
                     f"{_pct(op.get('recall'))} | {_pct(op.get('wrong'))} | {_pct(best)} |")
    return '\n'.join(lines)


def results_table(payload: dict) -> str:
    """Markdown table of every method (percentages for recalls and success rates)."""
    radii = [radius_key(r) for r in payload['protocol']['recall_radii_m']]
    head = (['method'] + [f'R@1 {r} m' for r in radii] + [f'R@5 {r} m' for r in radii]
            + [f'selected {radii[0]} m', f'R@1 after reg {radii[0]} m', 'SR succ', 'SR all',
               'RTE m', 'RRE deg', 'total ms', 'queries'])
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for label, m in method_rows(payload):
        total = m.get('runtime_ms', {}).get('total', {}).get('mean')
        cells = ([label] + [_pct(m['recall_at_1'].get(r)) for r in radii]
                 + [_pct(m['recall_at_5'].get(r)) for r in radii]
                 + [_pct(m.get('recall_at_1_selected', {}).get(radii[0])),
                    _pct(m.get('recall_at_1_registered', {}).get(radii[0]))]
                 + [_pct(m['success_rate_succ']), _pct(m['success_rate_all']),
                    _num(m['rte_m']), _num(m['rre_deg']), _num(total, '.0f'),
                    str(m['num_queries'])])
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def runtime_table(payload: dict) -> str:
    """Markdown table of per-stage mean +- std milliseconds per method."""
    stages = list(STAGE_ORDER) + ['total']
    lines = ['| method | ' + ' | '.join(stages) + ' |', '|' + '---|' * (len(stages) + 1)]
    for label, m in method_rows(payload):
        rt = m.get('runtime_ms', {})
        cells = [f"{rt[s]['mean']:.1f} ± {rt[s]['std']:.1f}" if s in rt else '-'
                 for s in stages]
        lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def latency_table(payload: dict) -> str:
    """Markdown table of per-query latency percentiles (ms) of the whole query and of the
    registration, per method, from the per-query rows (``runtime_ms``), every processed query
    (the means of the runtime table are over the same queries)."""
    lines = ['| method | queries | total p50 | total p95 | total max | register p50 | '
             'register p95 | registrations / query | ICP runs / query |',
             '|---|---|---|---|---|---|---|---|---|']
    for method, queries in payload.get('per_query', {}).items():
        total = [q['runtime_ms']['total'] for q in queries if 'total' in q.get('runtime_ms', {})]
        reg = [q['runtime_ms']['register'] for q in queries
               if 'register' in q.get('runtime_ms', {})]
        if not total:
            continue
        t50, t95, tmax = np.percentile(total, [50, 95, 100])
        r50, r95 = np.percentile(reg, [50, 95]) if reg else (None, None)
        work = [_mean_of(queries, k) for k in ('registrations', 'icp_runs')]
        lines.append(f'| {method} | {len(total)} | {t50:.0f} | {t95:.0f} | {tmax:.0f} | '
                     f"{_num(r50, '.0f')} | {_num(r95, '.0f')} | "
                     + ' | '.join(_num(w) for w in work) + ' |')
    return '\n'.join(lines)


def _mean_of(queries: list[dict], key: str) -> float | None:
    """Mean of a per-query ``settled`` count over the queries that have it (ours only)."""
    v = [q['settled'][key] for q in queries if key in (q.get('settled') or {})]
    return float(np.mean(v)) if v else None


def wrong_poses_table(payload: dict) -> str | None:
    """Markdown table of every pose one of our re-rankers accepted outside the success
    thresholds, with its settled registration (per_query ``settled``); None when there is none.
    """
    rows = []
    for method, queries in payload.get('per_query', {}).items():
        for i, q in enumerate(queries):
            s = q.get('settled')
            if s is None or not q['accepted'] or q['success']:
                continue
            flat = s.get('yaw_flatness')
            rows.append(f"| {method} | {i} | {q['stamp_ns']} | {q['rte_m']:.2f} | "
                        f"{q['rre_deg']:.1f} | {s.get('matched_index')} | {s.get('inliers')} | "
                        f"{s.get('correspondences')} | {s.get('fitness', float('nan')):.3f} | "
                        f"{'-' if flat is None else f'{flat:.2f}'} | "
                        f"{'yes' if s.get('guided') else 'no'} |")
    if not rows:
        return None
    return '\n'.join(['| method | query | stamp ns | RTE m | RRE deg | map entry | inliers | '
                      'correspondences | fitness | yaw flatness | guided |',
                      '|---|---|---|---|---|---|---|---|---|---|---|', *rows])


def _gate_sections(payload: dict) -> list[str]:
    out = []
    gated = gated_peers_table(payload)
    if gated is not None:
        t = payload['peer_gate']
        out += ['## Peers behind a gate as precise as ours (test split)', '',
                f"Each peer's confidence threshold is the lowest whose precision on the tuning "
                f"split ({t['tuning_queries']} queries; {t['split']}) reaches "
                f"{_pct(t['precision_target'])} % ({t['target_from']} there); every row is "
                f"scored on the {t['test_queries']} test queries.", '', gated, '']
    pr = pr_table(payload)
    if pr is not None:
        out += ['## Acceptance threshold operating points (all evaluated queries)', '', pr, '']
    wrong = wrong_poses_table(payload)
    if wrong is not None:
        out += ['## Wrong accepted poses (ours) and their settled registrations', '',
                'Query = position in the evaluated order (`per_query` of the JSON); yaw '
                'flatness "-" = not computed (an agreement or a near miss).', '', wrong, '']
    return out


def write_markdown(payload: dict, path: str | Path, plots: list[Path] | None = None) -> Path:
    """The human report: sources, protocol, results and runtime tables, plots."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    pr = payload['protocol']
    lines = [
        '# hotfloc evaluation report', '',
        f"- map: `{payload['map']}`", f"- queries: `{payload['queries']}`",
        f"- weights: `{payload['weights']}` (fingerprint `{payload.get('model_fingerprint')}`)",
        f"- hotfloc {payload['hotfloc_version']}, {payload.get('created_utc', '')}",
        f"- {payload['num_inputs']} queries read, {len(payload['input_errors'])} unusable", '',
        '## Protocol', '',
        f"Recall@N: a top-N candidate within r metres ({pr['distance']}), r in "
        f"{', '.join(radius_key(r) for r in pr['recall_radii_m'])} m; queries with no map entry "
        f"within {radius_key(min(pr['recall_radii_m']))} m are skipped. Registration success: "
        f"RTE < {pr['success_rte_m']:g} m and RRE < {pr['success_rre_deg']:g} deg; SR succ over "
        f"queries whose top-1 is within {radius_key(pr['pr_success_radius_m'])} m, SR all over "
        'all queries. RTE/RRE are means over all estimated poses. Peers fpfh_ransac and '
        f"kiss_matcher register exactly the pairs ranked by `{pr['peers_register_ranking_of']}`.",
        *[f'- peer {k}: {v}' for k, v in pr.get('peer_settings', {}).items()],
        '', '## What the node publishes (percent of queries)', '',
        'localised = a published pose within the success thresholds, wrong = a published pose '
        'outside them, silent = no pose published (gates as configured). Peers have no gate: '
        'they publish every estimate.', '', operating_table(payload), '',
        *_gate_sections(payload),
        '## Results, paper protocol (percent; gates ignored)', '', results_table(payload), '',
        '## Runtime (ms, mean ± std per query)', '', runtime_table(payload), '',
        '## Latency (ms per query: percentiles)', '', latency_table(payload), '',
        '## Gates', '', '| method | accepted | precision of accepted |', '|---|---|---|',
    ]
    for label, m in method_rows(payload):
        lines.append(f"| {label} | {_pct(m.get('accepted_rate'))} | "
                     f"{_pct(m.get('accepted_precision'))} |")
    if plots:
        pr = [q for q in plots if q.name == 'precision_recall.png']
        if pr:
            lines += ['', '## Precision-recall over the acceptance threshold', '',
                      'Each curve sweeps its confidence threshold over the recorded values '
                      '(ours: `accept.min_inliers` over the inliers of the settled '
                      'registrations); recall = localised share of all evaluated queries. '
                      'Marked: the shipped gate (ours) and the tuned gates (peers).', '',
                      f'![precision_recall]({pr[0].name})']
        lines += ['', '## Plots', '']
        lines += [f'![{q.stem}]({q.name})' for q in plots]
    p.write_text('\n'.join(lines) + '\n')
    return p
