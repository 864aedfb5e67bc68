"""Latency of the whole pipeline on the held-out forests (issue 19): per-stage mean / p50 / p95,
registrations and ICP runs per query, localised / wrong, for one configuration or two.

Runs ``hotfloc evaluate --reranker msgv`` (in process, one thread unless the config says
otherwise) on each held-out forest of ``bench/heldout.py`` (its maps and query bags, with their
odometry) with config A and, with ``--against``, config B right after it on the same forest:
this VM's speed drifts by 20-50 % within an hour, so two configurations are compared per forest,
back to back, never across runs. Timings are over every processed query (also those outside the
recall radius: a robot off the map pays for its attempts too); localised / wrong over the
scored ones, as ``hotfloc evaluate`` reports them. Prints the speed probe and the load.

    OMP_NUM_THREADS=1 .venv/bin/python bench/latency.py [--config A.yaml] [--against B.yaml]
        [--forests eucalypt_dense_1,open_woodland_1] [--out DIR] [--json OUT]
"""

from __future__ import annotations

import os

os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from _speed_probe import load_and_probe_text  # noqa: E402

HELDOUT = REPO / 'bench_out' / 'heldout'
FORESTS = ('eucalypt_dense_1', 'eucalypt_dense_2', 'open_woodland_1', 'pine_plantation_1')
STAGES = ('preprocess', 'encode', 'retrieve', 'rerank', 'register', 'total')


def map_of(world: str, maps: Path | None = None) -> Path:
    """bench/heldout.py's map of a held-out world (``eucalypt_dense_1`` -> ``..._s1``), under
    ``maps`` instead of its maps folder when given."""
    preset, _, seed = world.rpartition('_')
    return (maps or HELDOUT / 'maps') / f'{preset}_s{seed}'


def evaluate(world: str, config: str | None, out: Path, weights: str | None = None,
             maps: Path | None = None) -> dict:
    """One ``hotfloc evaluate --reranker msgv --json`` of a held-out forest -> its JSON."""
    from hotfloc_ros.cli import main

    bag = HELDOUT / 'worlds' / world / 'bags' / 'session_01'
    argv = ['evaluate', str(bag), '--map', str(map_of(world, maps)), '--reranker', 'msgv',
            '--no-progress', '--no-verify', '--json', str(out)]
    if config:
        argv += ['--config', config]
    if weights:
        argv += ['--weights', weights]
    if main(argv) != 0:
        raise SystemExit(f'hotfloc evaluate failed on {world}')
    return json.loads(out.read_text())


def summarise(runs: list[dict]) -> dict:
    """Pooled figures of one configuration's runs (one per forest)."""
    rows = [q for d in runs for q in d['per_query']['msgv']]
    scored = sum(d['results']['msgv']['num_queries'] for d in runs)
    pub = [(d['results']['msgv']['published'], d['results']['msgv']['num_queries'])
           for d in runs]
    out = {'queries': len(rows), 'scored': scored,
           'localised': int(sum(round((p['localised'] or 0) * n) for p, n in pub)),
           'wrong': int(sum(round((p['wrong'] or 0) * n) for p, n in pub)), 'stages': {}}
    for stage in STAGES:
        v = np.array([q['runtime_ms'][stage] for q in rows if stage in q['runtime_ms']])
        if v.size:
            out['stages'][stage] = {'mean': float(v.mean()), 'p50': float(np.median(v)),
                                    'p95': float(np.percentile(v, 95))}
    for key in ('registrations', 'icp_runs'):
        v = [q['settled'][key] for q in rows if key in (q.get('settled') or {})]
        out[key] = float(np.mean(v)) if v else None
    return out


def table(name: str, s: dict) -> str:
    lines = [f'### {name}: {s["queries"]} queries, {s["localised"]} / {s["wrong"]} of '
             f'{s["scored"]} scored localised / wrong; {s["registrations"]:.2f} registrations '
             f'and {s["icp_runs"]:.2f} ICP runs per query', '',
             '| stage | mean ms | p50 | p95 |', '|---|---|---|---|']
    lines += [f'| {k} | {v["mean"]:.1f} | {v["p50"]:.1f} | {v["p95"]:.1f} |'
              for k, v in s['stages'].items()]
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--config', default=None, help='YAML config A (default: config/default.yaml)')
    ap.add_argument('--against', default=None, help='YAML config B, run right after A per forest')
    ap.add_argument('--forests', default=','.join(FORESTS), help='held-out worlds, comma list')
    ap.add_argument('--weights', default=None, help='weights of config A (default: shipped)')
    ap.add_argument('--maps', default=None,
                    help="config A's maps folder (maps built with --weights: `hotfloc build-map "
                         "bench_out/heldout/worlds/W/bags/session_00 -o MAPS/<preset>_s<seed> "
                         "--weights W`)")
    ap.add_argument('--out', default=None, help='keep the evaluate JSONs here')
    ap.add_argument('--json', default=None, help='write the summaries here')
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix='hotfloc_latency_'))
    out.mkdir(parents=True, exist_ok=True)
    configs = {'A': args.config} if args.against is None else \
        {'A': args.config, 'B': args.against}
    runs: dict[str, list[dict]] = {k: [] for k in configs}
    probe = [load_and_probe_text()]
    maps = Path(args.maps) if args.maps else None
    for world in args.forests.split(','):
        for m in {map_of(world), map_of(world, maps)}:
            if not (m / 'manifest.json').exists():
                raise SystemExit(f'{m}: no map; run bench/heldout.py first (or build it)')
        for key, config in configs.items():
            a = key == 'A'
            runs[key].append(evaluate(world, config, out / f'{key}_{world}.json',
                                      args.weights if a else None, maps if a else None))
    probe.append(load_and_probe_text())
    summary = {k: summarise(v) for k, v in runs.items()}
    for key, s in summary.items():
        print(table(f'{key} ({configs[key] or "default config"})', s) + '\n')
    print(f'start: {probe[0]}\nend: {probe[1]}')
    if args.json:
        Path(args.json).write_text(json.dumps({'configs': configs, 'summary': summary,
                                               'probe': probe}, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
