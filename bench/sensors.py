"""Sensor sweep: the shipped model on named forest presets scanned with other LiDAR models.

For each (preset, sensor) pair: simulate two sessions with ``hotfloc simulate --sensor``, build
the map from session 0 and evaluate session 1 with the default re-ranker through the public CLI,
three times: with the bag's odometry (the odometry gate), without it (``--odom-topic none``,
what a robot without odometry gets by default) and without it behind the gate's speed bound
(``accept.odometry.max_speed_mps`` = --speed-bound). Prints one markdown table: what the node
publishes (localised / wrong / silent) each way, the gate-free R@1 (3 m) and SR all, and the
mean time per query.

    .venv/bin/python bench/sensors.py [--out bench_out/sensors] [--seed 6] [--submaps 30]
        [--pairs pine_plantation:hdl32,open_woodland:os0_128,...] [--speed-bound 5]
        [--json OUT.json]

Resumable: worlds, maps and result JSONs already in --out are reused (--fresh redoes them).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from _speed_probe import load_and_probe_text  # noqa: E402

DEFAULT_PAIRS = ('pine_plantation:hdl32,pine_plantation:vlp16,open_woodland:vlp16,'
                 'open_woodland:os0_128,eucalypt_dense:vlp16,eucalypt_dense:vls128')


def hotfloc(argv: list[str]) -> None:
    from hotfloc_ros.cli import main

    rc = main(argv)
    if rc:
        raise SystemExit(f'hotfloc {argv[0]} failed with exit {rc}')


def run_pair(preset: str, sensor: str, args) -> dict:
    """{'odometry': metrics JSON, 'no odometry': metrics JSON} of one world."""
    world = Path(args.out) / f'{preset}_{sensor}_{args.seed}'
    if args.fresh or not (world / 'splits.json').exists():
        hotfloc(['simulate', str(world), '--preset', preset, '--seed', str(args.seed),
                 '--sensor', sensor, '--submaps', str(args.submaps), '--no-aerial',
                 '--no-summary'])
    common = ['--weights', args.weights] if args.weights else []
    map_dir = world / 'map'
    if args.fresh or not (map_dir / 'manifest.json').exists():
        hotfloc(['build-map', str(world / 'bags' / 'session_00'), '-o', str(map_dir),
                 '--overwrite', '--no-progress'] + common)
    bound = world / 'speed_bound.yaml'
    bound.write_text(f'accept:\n  odometry:\n    max_speed_mps: {args.speed_bound}\n')
    out = {}
    for label, extra in (('odometry', []), ('no odometry', ['--odom-topic', 'none']),
                         ('speed bound', ['--odom-topic', 'none', '--config', str(bound)])):
        result = world / f'result_{label.replace(" ", "_")}.json'
        if label == 'speed bound':
            result = world / f'result_speed_bound_{args.speed_bound:g}.json'
        if args.fresh or not result.exists():
            hotfloc(['evaluate', str(world / 'bags' / 'session_01'), '--map', str(map_dir),
                     '--json', str(result), '--no-progress'] + common + extra)
        out[label] = json.loads(result.read_text())
    return out


def row(preset: str, sensor: str, runs: dict) -> str:
    cells = []
    for label in ('odometry', 'no odometry', 'speed bound'):
        (name, m), = runs[label]['results'].items()
        p = m['published']
        cells.append(f"{100 * p['localised']:.0f} / {100 * p['wrong']:.0f} / "
                     f"{100 * p['silent']:.0f}")
    m = next(iter(runs['odometry']['results'].values()))
    r1 = m['recall_at_1']['3']
    total = m['runtime_ms']['total']
    total = total['mean'] if isinstance(total, dict) else total
    return (f'| {preset} | {sensor} | {cells[0]} | {cells[1]} | {cells[2]} | {100 * r1:.0f} | '
            f"{100 * m['success_rate_all']:.0f} | {total:.0f} | {m['num_queries']} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', default=str(REPO / 'bench_out' / 'sensors'))
    ap.add_argument('--seed', type=int, default=6)
    ap.add_argument('--submaps', type=int, default=30)
    ap.add_argument('--pairs', default=DEFAULT_PAIRS, help='comma list of preset:sensor')
    ap.add_argument('--weights', default=None, help='default: the shipped weights')
    ap.add_argument('--speed-bound', type=float, default=5.0,
                    help='accept.odometry.max_speed_mps of the third run (m/s)')
    ap.add_argument('--fresh', action='store_true')
    ap.add_argument('--json', default=None, help='write {preset:sensor: {...}} here')
    args = ap.parse_args(argv)
    pairs = [p.split(':') for p in args.pairs.split(',') if p]
    if any(len(p) != 2 for p in pairs):
        raise SystemExit(f'--pairs: expected preset:sensor items, got {args.pairs!r}')
    t0 = time.time()
    lines = ['| preset | sensor | with odometry: localised / wrong / silent | without '
             f'odometry | without, speed bound {args.speed_bound:g} m/s | R@1 3 m | SR all | '
             'ms per query | queries |', '|---|---|---|---|---|---|---|---|---|']
    payload = {}
    for preset, sensor in pairs:
        runs = run_pair(preset, sensor, args)
        payload[f'{preset}:{sensor}'] = {k: next(iter(v['results'].values()))
                                         for k, v in runs.items()}
        lines.append(row(preset, sensor, runs))
    print('\n'.join(lines))
    print(f'\nseed {args.seed}, {args.submaps} submaps per session, '
          f'{(time.time() - t0) / 60:.1f} min, {load_and_probe_text()}')
    if args.json:
        Path(args.json).write_text(json.dumps(payload, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
