"""The held-out benchmark, from scratch: simulate, build maps, evaluate, write docs/evaluation.md.

Worlds are the named simulator presets, which training never sees (bench/make_training_data.py
trains on `mixed` seeds only). Each world has two sessions months apart; single-source benchmarks
map session 0 and query session 1 (ground to ground); cross-source benchmarks map the aerial
(ALS) tiles of the same world and query the ground session 1, at radii 30 and 50 m: the tiles
are 70 m squares every 50 m, so every ground position lies within 36 m of a tile centre (the
paper's 10 m radius would skip most queries). Every benchmark evaluates all
three re-rankers (sharing one encoding per query) and the peers, on the same queries.

Resumable: worlds, maps made with the same weights (fingerprint) and result JSONs made with the
same weights, model config, config tree and hotfloc_core / hotfloc_ros sources (a `.settings`
sidecar) under --out are reused (--fresh redoes everything).

    .venv/bin/python bench/heldout.py                    # full benchmark -> docs/evaluation.md
    .venv/bin/python bench/heldout.py --quick --docs /tmp/eval.md    # minutes-sized smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from _speed_probe import probe_text  # noqa: E402

BEGIN, END = '<!-- heldout:begin (bench/heldout.py) -->', '<!-- heldout:end -->'


@dataclass
class Benchmark:
    name: str
    preset: str
    seed: int
    cross_source: bool = False
    radii: str = '3,10,30'


FULL = [
    Benchmark('eucalypt_dense s1', 'eucalypt_dense', 1),
    Benchmark('pine_plantation s1', 'pine_plantation', 1),
    Benchmark('open_woodland s1', 'open_woodland', 1),
    Benchmark('eucalypt_dense s2', 'eucalypt_dense', 2),
    Benchmark('urban s1 (generalisation)', 'urban', 1, radii='5,20'),  # MulRan radii
    Benchmark('cross-source eucalypt_dense s1', 'eucalypt_dense', 1, True, '30,50'),
    Benchmark('cross-source open_woodland s1', 'open_woodland', 1, True, '30,50'),
]
QUICK = [
    Benchmark('tiny s1', 'tiny', 1),
    Benchmark('cross-source tiny s1', 'tiny', 1, True, '30,50'),
]


def slug(text: str) -> str:
    return ''.join(c if c.isalnum() else '_' for c in text).strip('_')


def hotfloc(argv: list[str]) -> None:
    from hotfloc_ros.cli import main

    print(f'\n$ hotfloc {" ".join(argv)}', flush=True)
    rc = main(argv)
    if rc:
        raise SystemExit(f'hotfloc {argv[0]} failed with exit {rc}')


def session(world: Path, k: int) -> Path:
    bag = world / 'bags' / f'session_{k:02d}'
    return bag if bag.exists() else world / 'folders' / f'session_{k:02d}'


def _stale(path: Path, key: str, fingerprint: str) -> bool:
    """True when ``path`` is missing or was made with another model (JSON ``key``)."""
    try:
        return json.loads(path.read_text()).get(key) != fingerprint
    except (OSError, ValueError):
        return True


def run_benchmark(b: Benchmark, out: Path, args) -> dict:
    world = out / 'worlds' / f'{b.preset}_{b.seed}'
    if args.fresh or not (world / 'splits.json').exists():
        hotfloc(['simulate', str(world), '--preset', b.preset, '--seed', str(b.seed),
                 '--submaps', str(args.submaps), '--no-summary'])
    map_dir = out / 'maps' / slug(b.name)
    source = world / 'aerial' if b.cross_source else session(world, 0)
    common = (['--weights', args.weights] if args.weights else []) + \
        (['--config', args.config] if args.config else [])
    if args.fresh or _stale(map_dir / 'manifest.json', 'fingerprint', args.fingerprint):
        hotfloc(['build-map', str(source), '-o', str(map_dir), '--overwrite',
                 '--no-progress'] + common)
    result = out / 'results' / f'{slug(b.name)}.json'
    settings = result.with_suffix('.settings')  # what else the result depends on
    if args.fresh or _stale(result, 'model_fingerprint', args.fingerprint) or \
            not settings.is_file() or settings.read_text() != args.settings_key:
        extra = ['--limit', str(args.limit)] if args.limit else []
        extra += ['--every', str(args.every)] if args.every > 1 else []
        extra += [] if args.no_peers else ['--peers', 'all', '--map-source', str(source)]
        hotfloc(['evaluate', str(session(world, 1)), '--map', str(map_dir), '--reranker', 'all',
                 '--radii', b.radii, '--json', str(result), '--report',
                 str(out / 'reports' / slug(b.name)), '--no-progress'] + common + extra)
        settings.write_text(args.settings_key)
    return json.loads(result.read_text())


def mean_table(payloads: list[dict], radius: str) -> str:
    """Mean over benchmarks per method: what the node publishes (localised / wrong / silent;
    gated peers on the test half of the queries), then the paper protocol (R@1, R@5 at
    ``radius``, SR succ / all, RTE, RRE)."""
    from hotfloc_core.eval.report import method_rows

    acc: dict[str, list[dict]] = {}
    for p in payloads:
        for label, m in method_rows(p):
            acc.setdefault(label, []).append(m)
        for name, v in p['results'].get('peers', {}).items():
            if 'gated' in v:       # the peer behind a gate tuned to our precision (test half)
                acc.setdefault(f'peer: {name}, gated (tuned to our precision)', []).append(
                    {'published': v['gated']['published'], 'recall_at_1': {},
                     'recall_at_5': {}, 'success_rate_succ': None, 'success_rate_all': None,
                     'rte_m': None, 'rre_deg': None})

    def avg(vals):
        vals = [v for v in vals if v is not None]
        return sum(vals) / len(vals) if vals else None

    lines = ['| method | **localised** | **wrong** | silent | '
             f'R@1 {radius} m | R@5 {radius} m | selected {radius} m | SR succ | '
             'SR all | RTE m | RRE deg | total ms |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for label, ms in acc.items():
        pub = [m.get('published') or {} for m in ms]
        published = [avg([q.get(k) for q in pub]) for k in ('localised', 'wrong', 'silent')]
        r1 = avg([m['recall_at_1'].get(radius) for m in ms])
        r5 = avg([m['recall_at_5'].get(radius) for m in ms])
        sel = avg([m.get('recall_at_1_selected', {}).get(radius) for m in ms])
        cells = [*published, r1, r5, sel, avg([m['success_rate_succ'] for m in ms]),
                 avg([m['success_rate_all'] for m in ms])]
        txt = ['-' if c is None else f'{100 * c:.1f}' for c in cells]
        for key in ('rte_m', 'rre_deg'):
            v = avg([m[key] for m in ms])
            txt.append('-' if v is None else f'{v:.2f}')
        t = avg([m.get('runtime_ms', {}).get('total', {}).get('mean') for m in ms])
        txt.append('-' if t is None else f'{t:.0f}')
        lines.append(f'| {label} | ' + ' | '.join(txt) + ' |')
    return '\n'.join(lines)


def write_docs(path: Path, done: list[tuple[Benchmark, dict]], args, seconds: float) -> None:
    from hotfloc_core.eval.report import results_table, runtime_table

    first = done[0][1]
    single = [p for b, p in done if not b.cross_source and b.preset != 'urban']
    cross = [p for b, p in done if b.cross_source]
    cmd = 'python bench/heldout.py' + ''.join(f' {a}' for a in sys.argv[1:])
    lines = [
        '# Evaluation', '',
        '## Held-out benchmark results', '',
        'Held-out benchmark of the shipped model on simulated worlds that training never saw '
        '(named presets; training uses `mixed` seeds only). Generated by `bench/heldout.py`; '
        'do not edit this section by hand.', '',
        f"- weights: `{first['weights']}`, fingerprint `{first.get('model_fingerprint', '')}`",
        f"- hotfloc {first['hotfloc_version']}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {seconds / 60:.0f} min on "
        f"{os.cpu_count()} CPUs ({platform.processor() or 'cpu'}), "
        f'load average at the end {os.getloadavg()[0]:.1f}, {probe_text()}',
        f'- {args.submaps} submaps per session'
        + (f', every {args.every}-th query' if args.every > 1 else '')
        + (f', first {args.limit} queries per benchmark' if args.limit else ''), '',
        '### Protocol', '',
        'Localised / wrong / silent: what the node publishes with the shipped gates (a published '
        'pose within 2 m / 5 deg / outside / none), over all queries; peers publish every '
        'estimate, and "gated" peers are scored behind a threshold on their own confidence '
        'tuned to our precision on the even queries, on the odd ones (`peer_gate` in the JSON). '
        'Paper protocol (HOTFLoc++ IV-A): Recall@N = a top-N candidate within r metres (2-D); '
        'queries with no map entry within the smallest r are skipped. Registration success = '
        'RTE < 2 m and RRE < 5 deg of the pose of the registration the localiser settled on '
        '(acceptance gates ignored, as in the paper; with the default `accept.selection: '
        'adaptive` that is the first passing attempt, else the one with most inliers); '
        'SR succ counts queries whose top-1 is '
        'within the largest r, SR all every evaluated query. "selected" = the map entry '
        'the settled registration was made against lies within r (not a re-ranker recall: '
        'the inlier count over all registered candidates chose it); "R@1 after reg" = the '
        'ranked candidate nearest the published pose (the ranked top-1 where none was '
        'published) lies within r (`recall_at_1_registered`). RTE/RRE are means over all '
        'estimated poses. `none`/`sgv`/`polar`/`msgv` share one encoding per query. Peers: '
        '`scan_context` = Scan Context (exhaustive up to 2000 map entries), FPFH+RANSAC on '
        'its top-1; '
        '`fpfh_ransac` / `kiss_matcher` = our retrieval and MSGV ranking, registration by open3d '
        'FPFH+RANSAC / KISS-Matcher of exactly the pair ours settled on. Runtimes are per '
        'query on the 2-core machine, preprocess included in total. '
        'Cross-source radii are 30 and 50 m (aerial tiles every 50 m).', '',
        '### Reproduce', '', '```', f'.venv/bin/{cmd}',
        '# one benchmark by hand (what the script runs):',
        '.venv/bin/hotfloc simulate OUT/world --preset eucalypt_dense --seed 1 '
        f'--submaps {args.submaps}',
        '.venv/bin/hotfloc build-map OUT/world/bags/session_00 -o OUT/map',
        '.venv/bin/hotfloc evaluate OUT/world/bags/session_01 --map OUT/map --reranker all '
        '--peers --json OUT/metrics.json --report OUT/report', '```', '',
    ]
    if single:
        lines += ['### Mean over the single-source forest benchmarks (percent)', '',
                  mean_table(single, '3'), '']
    if cross:
        lines += ['### Mean over the cross-source benchmarks (aerial map, ground queries)', '',
                  mean_table(cross, '30'), '']
    for b, p in done:
        lines += [f'### {b.name}', '',
                  f"{'aerial (ALS) map' if b.cross_source else 'session 0 map'}, session 1 "
                  f"queries: {p['num_inputs']} read; preset `{b.preset}`, seed {b.seed}.", '',
                  results_table(p), '', '<details><summary>runtime per stage (ms)</summary>',
                  '', runtime_table(p), '', '</details>', '']
    path.parent.mkdir(parents=True, exist_ok=True)
    body = '\n'.join(lines[2:]) + '\n'        # everything after the '# Evaluation' title
    old = path.read_text() if path.exists() else ''
    if BEGIN in old and END in old:             # keep the hand-written parts of the file
        head, rest = old.split(BEGIN, 1)
        text = head + BEGIN + '\n' + body + END + rest.split(END, 1)[1]
    else:
        text = '\n'.join(lines[:2]) + BEGIN + '\n' + body + END + '\n'
    path.write_text(text)
    print(f'\nwrote {path}')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default=str(REPO / 'bench_out' / 'heldout'))
    ap.add_argument('--docs', default=str(REPO / 'docs' / 'evaluation.md'))
    ap.add_argument('--weights', default=None, help='default: the shipped weights')
    ap.add_argument('--config', default=None)
    ap.add_argument('--submaps', type=int, default=40, help='submaps per session')
    ap.add_argument('--limit', type=int, default=None, help='queries per benchmark')
    ap.add_argument('--every', type=int, default=1, help='every N-th query (faster, spread out)')
    ap.add_argument('--only', default=None, help='comma list of benchmark-name substrings')
    ap.add_argument('--no-peers', action='store_true')
    ap.add_argument('--quick', action='store_true', help='tiny worlds: a smoke run')
    ap.add_argument('--fresh', action='store_true', help='redo worlds, maps and results')
    args = ap.parse_args()

    from hotfloc_core.model.network import default_weights_path

    weights = Path(args.weights) if args.weights else default_weights_path()
    if not weights.is_file():
        print(f'heldout: no trained weights at {weights}; nothing to benchmark', file=sys.stderr)
        return 1
    args.weights = str(weights)
    from hotfloc_core.model.network import load_network

    net = load_network(weights)
    args.fingerprint = net.fingerprint()  # maps/results of other weights: redo
    # The fingerprint leaves the head's inference settings out (maps do not depend on them);
    # results do, and on the config tree and the code itself (constants such as the spectral
    # matrix cap): a change of any of these redoes them.
    from hotfloc_core.config import load_config

    cfg_text = json.dumps(dataclasses.asdict(load_config(args.config)), sort_keys=True)
    key = hashlib.sha256((net.config_json() + cfg_text).encode())
    for src in sorted((REPO / 'hotfloc_core').rglob('*.py')) + \
            sorted((REPO / 'hotfloc_ros').rglob('*.py')):
        key.update(src.read_bytes())
    args.settings_key = key.hexdigest()
    benches = QUICK if args.quick else FULL
    if args.quick and args.submaps == 40:
        args.submaps = 8
    if args.only:
        keys = [k.strip() for k in args.only.split(',')]
        benches = [b for b in benches if any(k in b.name for k in keys)]
    t0 = time.perf_counter()
    out = Path(args.out)
    done = []
    for b in benches:
        print(f'\n######## {b.name}', flush=True)
        done.append((b, run_benchmark(b, out, args)))
        write_docs(Path(args.docs), done, args, time.perf_counter() - t0)  # partial results too
    return 0


if __name__ == '__main__':
    sys.exit(main())
