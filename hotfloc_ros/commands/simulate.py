"""`hotfloc simulate OUT --preset NAME`: synthetic forest / urban LiDAR sessions."""

from __future__ import annotations

import argparse

PRESETS = ('eucalypt_dense', 'pine_plantation', 'open_woodland', 'urban', 'tiny', 'mixed')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('out', help='output directory (world.json, bags/, folders/, aerial/, '
                                    'splits.json, summary.md)')
    parser.add_argument('--preset', default='eucalypt_dense',
                        help=f"world preset: {', '.join(PRESETS)} (mixed: randomised by seed)")
    parser.add_argument('--seed', type=int, default=0, help='random seed (deterministic output)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='rosbag2 storage plugin')
    parser.add_argument('--sessions', type=int, default=2,
                        help='sessions of the same world months apart (first = database)')
    parser.add_argument('--submaps', type=int, default=None,
                        help="submaps per session (default: the preset's)")
    parser.add_argument('--no-bags', action='store_true', help='skip the rosbag2 output')
    parser.add_argument('--no-aerial', action='store_true', help='skip the aerial ALS tiles')
    parser.add_argument('--no-summary', action='store_true', help='skip summary.md and PNGs')


def run(args: argparse.Namespace) -> int:
    from hotfloc_core.sim import generate

    res = generate(args.out, args.preset, args.seed, num_sessions=args.sessions,
                   num_submaps=args.submaps, storage=args.storage, write_bags=not args.no_bags,
                   aerial=not args.no_aerial, summary=not args.no_summary, progress=True)
    n = sum(len(s.submaps) for s in res.sessions)
    print(f'simulated {len(res.sessions)} sessions, {n} submaps, '
          f'{len(res.aerial.tiles) if res.aerial else 0} aerial tiles in '
          f"{res.timings_s.get('total', 0.0):.1f} s -> {args.out}")
    return 0
