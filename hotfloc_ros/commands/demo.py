"""`hotfloc demo --out DIR`: simulate a two-session forest, build a map from session 0 with the
shipped weights, evaluate session 1 against it, print the table and write the report.

The `make demo` job. Fails at once, with one clear line, when no trained weights exist.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from hotfloc_core.config import RERANKER_NAMES

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--out', default='demo_out', help='output directory (default: demo_out)')
    p.add_argument('--preset', default='eucalypt_dense', help='simulator preset')
    p.add_argument('--seed', type=int, default=7, help='simulator seed')
    p.add_argument('--submaps', type=int, default=30, help='submaps per session')
    p.add_argument('--weights', default=None, help='weights file (default: shipped weights)')
    p.add_argument('--config', default=None, help='YAML config (default: config/default.yaml)')
    p.add_argument('--reranker', default='all', choices=(*RERANKER_NAMES, 'all'))
    p.add_argument('--peers', nargs='?', const='all', default=None,
                   help='also evaluate the peers (all or a comma list)')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    p.add_argument('--fresh', action='store_true',
                   help='re-simulate even if DIR/sim already holds this run')


def _step(title: str, argv: list[str]) -> None:
    from hotfloc_core.errors import HotflocError
    from hotfloc_ros.cli import build_parser

    print(f'\n== {title}: hotfloc {" ".join(argv)}', flush=True)
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    rc = int(args._run(args) or 0)
    if rc:
        raise HotflocError(f'{title} failed (exit {rc})')
    print(f'== {title}: {time.perf_counter() - t0:.1f} s', flush=True)


def _session(sim: Path, k: int) -> Path:
    bag = sim / 'bags' / f'session_{k:02d}'
    return bag if bag.exists() else sim / 'folders' / f'session_{k:02d}'


def run(args: argparse.Namespace) -> int:
    import os

    # Spinning OpenMP threads slow 2-thread torch ~10x on a shared machine (docs/performance.md);
    # must be set before torch loads libgomp.
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    import json

    from hotfloc_core.model.network import default_weights_path, load_network

    out = Path(args.out)
    weights = Path(args.weights) if args.weights else default_weights_path()
    if not weights.is_file():
        from hotfloc_core.errors import ModelError

        raise ModelError(f'no trained weights at {weights}: the demo needs the shipped weights '
                         '(weights/cpu-small.safetensors, see weights/MODEL_CARD.md) or '
                         '--weights FILE; it will not run with untrained ones')
    load_network(weights)  # corrupt or mismatched weights fail here, before any simulation
    t0 = time.perf_counter()
    sim = out / 'sim'
    stamp = {'preset': args.preset, 'seed': args.seed, 'submaps': args.submaps,
             'storage': args.storage}
    stamp_file = out / 'sim_args.json'
    reuse = (not args.fresh and (sim / 'splits.json').exists() and stamp_file.exists()
             and json.loads(stamp_file.read_text()) == stamp)
    common = ['--weights', str(weights)] + (['--config', args.config] if args.config else [])
    if reuse:
        print(f'== simulate: reusing {sim} ({stamp})')
    else:
        _step('simulate', ['simulate', str(sim), '--preset', args.preset, '--seed',
                           str(args.seed), '--submaps', str(args.submaps), '--storage',
                           args.storage])
        stamp_file.write_text(json.dumps(stamp))
    _step('build-map', ['build-map', str(_session(sim, 0)), '-o', str(out / 'map'),
                        '--overwrite', '--no-progress'] + common)
    peers = ['--peers', args.peers] if args.peers else []
    _step('evaluate', ['evaluate', str(_session(sim, 1)), '--map', str(out / 'map'),
                       '--reranker', args.reranker, '--json', str(out / 'metrics.json'),
                       '--report', str(out / 'report'), '--no-progress'] + common + peers)
    print(f'\ndemo done in {time.perf_counter() - t0:.0f} s: report {out / "report" / "report.md"}'
          f', metrics {out / "metrics.json"}')
    return 0
