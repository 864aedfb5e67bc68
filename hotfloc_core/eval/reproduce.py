"""The paper's benchmark protocols on Wild-Places and CS-Wild-Places, and its tables.

``run_protocol`` rebuilds the evaluation splits from the poses (io/wild_places.py), builds one
map database per database sequence, replays each database/query pair through
``eval.runner.run_evaluation`` (the same code as ``hotfloc evaluate``), and averages the
per-pair metrics over the pairs of each environment, as the reference scripts average their
per-pair recalls. ``tables`` formats the result in the paper's layout with its numbers beside.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.io import wild_places as wp

log = logging.getLogger(__name__)

# HOTFLoc++ rows of the paper (hotfloc_pp.tex): {dataset: {env: {reranker: metrics}}}.
# Wild-Places (tab:wp_results, 3 m): r1, r5, sr_succ, sr_all, rte, rre.
# CS-Wild-Places (tab:cswp_baseline_results / tab:cswp_unseen_results): r1_10, r5_10, r1_30,
# r5_30, sr_succ, sr_all, rte, rre. Percentages, metres, degrees.
_WP = ('r1', 'r5', 'sr_succ', 'sr_all', 'rte', 'rre')
_CS = ('r1_10', 'r5_10', 'r1_30', 'r5_30', 'sr_succ', 'sr_all', 'rte', 'rre')
PAPER = {
    'wild-places': {
        'Karawatha': {'none': (71.1, 93.4, 89.2, 88.9, 0.88, 4.53),
                      'sgv': (91.7, 98.0, 96.6, 96.6, 0.38, 2.49),
                      'msgv': (89.4, 97.8, 96.6, 96.3, 0.39, 2.39)},
        'Venman': {'none': (79.9, 96.9, 95.7, 95.7, 0.52, 2.66),
                   'sgv': (95.9, 99.6, 99.4, 99.4, 0.29, 1.57),
                   'msgv': (94.0, 99.6, 99.6, 99.6, 0.28, 1.28)},
    },
    'cs-wild-places': {
        'Karawatha': {'none': (44.4, 71.2, 72.0, 84.1, 82.9, 59.1, 2.32, 5.74),
                      'sgv': (67.5, 82.4, 85.9, 89.0, 85.9, 70.6, 1.70, 3.37),
                      'msgv': (66.1, 81.1, 81.6, 88.2, 88.9, 70.1, 1.11, 1.57)},
        'Venman': {'none': (38.4, 68.1, 65.2, 82.1, 96.9, 63.6, 0.58, 1.47),
                   'sgv': (70.9, 84.1, 91.0, 92.5, 98.7, 88.9, 0.42, 1.00),
                   'msgv': (77.8, 86.1, 93.5, 93.9, 99.0, 91.6, 0.38, 0.85)},
        'QCAT': {'none': (19.7, 44.5, 46.7, 66.0, 95.8, 51.3, 1.31, 2.40),
                 'sgv': (61.1, 68.8, 71.2, 79.8, 98.2, 70.4, 0.51, 0.78),
                 'msgv': (72.8, 83.5, 92.2, 95.0, 96.7, 88.8, 0.77, 1.55)},
        'Samford': {'none': (48.4, 79.4, 81.4, 89.5, 96.3, 79.6, 1.56, 1.93),
                    'sgv': (65.4, 90.5, 94.5, 95.2, 96.8, 90.0, 1.32, 1.47),
                    'msgv': (71.6, 94.1, 95.3, 96.5, 99.1, 93.8, 1.17, 0.97)},
    },
}
PAPER_KEYS = {'wild-places': _WP, 'cs-wild-places': _CS}
RADII = {'wild-places': (wp.WP_EVAL_RADIUS_M,), 'cs-wild-places': wp.CS_RADII_M}


def paper_row(dataset: str, env: str, reranker: str) -> dict[str, float] | None:
    vals = PAPER.get(dataset, {}).get(env, {}).get(reranker)
    return None if vals is None else dict(zip(PAPER_KEYS[dataset], vals))


def _queries(seq: wp.Sequence, index: np.ndarray):
    from hotfloc_core.io.folders import load_cloud
    from hotfloc_core.types import Submap

    for i in index:
        try:
            pts = load_cloud(seq.files[i])
        except InputError as exc:          # counted as a failed query by the runner
            log.warning('%s: %s', seq.files[i], exc)
            pts = np.zeros((0, 3), np.float32)
        yield Submap(pts, int(seq.stamps_ns[i]), 'base_link'), seq.poses[i]


def pair_metrics(records, db_xy, dataset: str, success_rte_m: float,
                 success_rre_deg: float) -> dict:
    """Our table cells for one pair from its QueryRecords: recalls at each radius over the
    queries with a database entry within that radius (reference protocol), SR / RTE / RRE
    over the queries evaluated at the largest radius (SR succ: top-1 within it)."""
    from hotfloc_core.eval.metrics import compute_metrics, radius_key

    radii = RADII[dataset]
    out: dict[str, float | None] = {}
    m = None
    for r in radii:
        m = compute_metrics(records, db_xy, [r], success_rte_m, success_rre_deg, max(radii))
        k = radius_key(r)
        sfx = '' if dataset == 'wild-places' else f'_{k}'
        out[f'r1{sfx}'] = _pct(m['recall_at_1'][k])
        out[f'r5{sfx}'] = _pct(m['recall_at_5'][k])
        out[f'num_queries{sfx}'] = m['num_queries']
    out.update(sr_succ=_pct(m['success_rate_succ']), sr_all=_pct(m['success_rate_all']),
               rte=m['rte_m'], rre=m['rre_deg'])
    return out


def _pct(x):
    return None if x is None else 100.0 * float(x)


def _mean_rows(rows: list[dict]) -> dict:
    out = {}
    for k in rows[0]:
        vals = [r[k] for r in rows if r.get(k) is not None]
        if k.startswith('num_queries'):
            out[k] = int(sum(vals))
        else:
            out[k] = float(np.mean(vals)) if vals else None
    return out


def run_protocol(root: str | Path, dataset: str, out_dir: str | Path, cfg, *,
                 weights: str | None = None, device: str | None = None,
                 rerankers: tuple[str, ...] = ('none', 'sgv', 'msgv'), every: int = 1,
                 limit: int | None = None, envs: list[str] | None = None,
                 rebuild: bool = False, progress: bool = True) -> dict:
    """Run the inter-sequence protocol (and, on Wild-Places, intra-sequence) on ``root``.

    Maps go to ``out_dir/maps/<env>/<sequence>`` (reused when present unless ``rebuild``);
    each pair's evaluate JSON to ``out_dir/pairs/<env>/<db>__<query>.json``. ``every`` keeps
    every n-th query, ``limit`` caps the queries per pair (quick looks, not the protocol).
    Returns {dataset, root, splits: {env: {...}}, results: {env: {reranker: cells}},
    pairs: [...], intra: {sequence: {...}}}.
    """
    from hotfloc_core import __version__
    from hotfloc_core.config_base import to_dict
    from hotfloc_core.eval.report import build_payload, write_json
    from hotfloc_core.eval.runner import run_evaluation
    from hotfloc_core.localiser import Localiser
    from hotfloc_core.mapping import build_map
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor

    layout = wp.open_layout(root)
    if layout.kind != dataset:
        raise InputError(f'{root}: holds a {layout.kind} layout, not {dataset}')
    pairs = [p for p in wp.inter_sequence_pairs(layout) if not envs or p.env in envs]
    if not pairs:
        raise InputError(f'{root}: no database/query pair with test-region queries '
                         f'(environments found: {", ".join(layout.envs())})')
    out = Path(out_dir)
    dev = device or cfg.runtime.device
    network = load_network(weights, dev)
    pre = Preprocessor.from_config(cfg.preprocess)
    maps: dict[str, Path] = {}
    localisers: dict[str, Localiser] = {}

    def map_of(seq: wp.Sequence, env: str) -> Path:
        key = str(seq.path)
        if key not in maps:
            path = out / 'maps' / env / seq.name
            if rebuild or not (path / 'manifest.json').is_file():
                log.info('building the map of %s/%s (%d submaps)', env, seq.name, len(seq))
                build_map(seq.path, path, network.encode, network.fingerprint(),
                          network.level_dims, pre, cfg, overwrite=True, progress=progress)
            maps[key] = path
        return maps[key]

    radii = RADII[dataset]
    per_pair, pair_rows = [], {}
    for pair in pairs:
        map_path = map_of(pair.database, pair.env)
        if str(map_path) not in localisers:
            localisers.clear()             # one map open at a time
            localisers[str(map_path)] = Localiser.from_config(
                cfg, map_path, weights, device=dev, rerankers=tuple(rerankers),
                verify_map=False)
        loc = localisers[str(map_path)]
        names = [r for r in rerankers if r in loc.rerankers]
        idx = pair.query_index[::max(1, every)]
        if limit:
            idx = idx[:limit]
        log.info('%s: database %s (%d), queries %s (%d)', pair.env, pair.database.name,
                 len(loc.database), pair.query.name, len(idx))
        run = run_evaluation(loc, _queries(pair.query, idx), names, total=len(idx),
                             progress=progress)
        payload = build_payload(
            run, radii_m=list(radii), map_path=str(map_path), queries=str(pair.query.path),
            weights=weights or 'shipped default', config=to_dict(cfg), version=__version__,
            success_rte_m=cfg.eval.success_rte_m, success_rre_deg=cfg.eval.success_rre_deg,
            pr_success_radius_m=max(radii), model_fingerprint=network.fingerprint(),
            extra={'protocol_pair': {'dataset': dataset, 'env': pair.env,
                                     'database': pair.database.name,
                                     'query': pair.query.name,
                                     'query_indices': [int(i) for i in idx]}})
        json_path = write_json(payload, out / 'pairs' / pair.env /
                               f'{pair.database.name}__{pair.query.name}.json')
        cells = {m: pair_metrics(run.records[m], run.db_xy, dataset, cfg.eval.success_rte_m,
                                 cfg.eval.success_rre_deg) for m in names}
        per_pair.append({'env': pair.env, 'database': pair.database.name,
                         'query': pair.query.name, 'num_queries': len(idx),
                         'json': str(json_path), 'results': cells})
        for m, c in cells.items():
            pair_rows.setdefault(pair.env, {}).setdefault(m, []).append(c)
    results = {env: {m: _mean_rows(rows) for m, rows in by.items()}
               for env, by in pair_rows.items()}
    intra = {}
    if dataset == 'wild-places':
        from hotfloc_core.database import MapDatabase

        for env, seqs in layout.envs().items():
            if envs and env not in envs:
                continue
            for seq in seqs:
                if seq.name not in wp.WP_INTRA_SEQUENCES:
                    continue
                with MapDatabase.open(map_of(seq, env)) as db:
                    intra[f'{env}/{seq.name}'] = wp.intra_sequence_recall(
                        np.asarray(db.global_descriptors), np.asarray(db.poses)[:, :2, 3],
                        np.asarray(db.stamps, dtype=np.float64) * 1e-9)
    splits = {env: {'pairs': sum(1 for p in pairs if p.env == env),
                    'queries': int(sum(len(p.query_index) for p in pairs if p.env == env)),
                    'database_sizes': sorted({len(p.database) for p in pairs if p.env == env})}
              for env in results}
    return {'dataset': dataset, 'root': str(root), 'weights': weights or 'shipped default',
            'model_fingerprint': network.fingerprint(), 'every': every, 'limit': limit,
            'radii_m': list(radii), 'splits': splits, 'results': results, 'pairs': per_pair,
            'intra': intra, 'hotfloc_version': __version__}


def _cell(x, fmt='.1f') -> str:
    return '-' if x is None else format(x, fmt)


def tables(summary: dict) -> str:
    """Markdown in the paper's layout: per environment, ours and the paper's HOTFLoc++ row
    for each re-ranker."""
    dataset = summary['dataset']
    lines = []
    label = {'none': '---', 'sgv': 'SGV', 'msgv': 'MSGV', 'polar': 'polar'}
    for env, by in summary['results'].items():
        if dataset == 'wild-places':
            head = ['Method', 'Re-Ranker', 'R1 (3 m)', 'R5 (3 m)', 'SR (succ. / all)',
                    'RTE [m]', 'RRE [deg]', 'queries']
        else:
            head = ['Method', 'Re-Ranker', 'R1 (10 m)', 'R5 (10 m)', 'R1 (30 m)', 'R5 (30 m)',
                    'SR (succ. / all)', 'RTE [m]', 'RRE [deg]', 'queries']
        kind = '' if dataset == 'wild-places' else \
            ' (baseline set)' if env in wp.CS_BASELINE_SPLITS else \
            ' (unseen set)' if env in wp.CS_UNSEEN_SPLITS else ''
        lines += [f'### {env}{kind}', '', '| ' + ' | '.join(head) + ' |',
                  '|' + '---|' * len(head)]
        for m in ('none', 'sgv', 'polar', 'msgv'):
            rows = []
            if m in by:
                rows.append(('hotfloc (ours)', by[m]))
            paper = paper_row(dataset, env, m)
            if paper is not None:
                rows.append(('HOTFLoc++ (paper)', paper))
            for who, c in rows:
                pr = [c.get('r1'), c.get('r5')] if dataset == 'wild-places' else \
                    [c.get('r1_10'), c.get('r5_10'), c.get('r1_30'), c.get('r5_30')]
                n = c.get('num_queries', c.get('num_queries_10'))
                cells = [who, label.get(m, m), *(_cell(v) for v in pr),
                         f"{_cell(c.get('sr_succ'))}% / {_cell(c.get('sr_all'))}%",
                         _cell(c.get('rte'), '.2f'), _cell(c.get('rre'), '.2f'),
                         '-' if n is None else str(n)]
                lines.append('| ' + ' | '.join(cells) + ' |')
        lines.append('')
    if summary.get('intra'):
        lines += ['### Intra-sequence (3 m, revisits older than 600 s; global descriptors, '
                  'no re-ranking; not in the paper)', '',
                  '| Sequence | R1 | R5 | revisits |', '|---|---|---|---|']
        for name, r in summary['intra'].items():
            lines.append(f"| {name} | {_cell(_pct(r['recall_at_1']))} | "
                         f"{_cell(_pct(r['recall_at_5']))} | {r['num_revisits']} |")
        lines.append('')
    return '\n'.join(lines)
