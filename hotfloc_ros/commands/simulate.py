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
    parser.add_argument('--overlap', type=float, default=None,
                        help='fraction of each query session that revisits the database path '
                             "(default: the preset's, 0.8 for forests)")
    parser.add_argument('--sensor', default=None,
                        help='LiDAR model override: vlp16, hdl32, os1_32, os1_64, os0_128, vls128')
    parser.add_argument('--no-bags', action='store_true', help='skip the rosbag2 output')
    parser.add_argument('--no-aerial', action='store_true', help='skip the aerial ALS tiles')
    parser.add_argument('--no-summary', action='store_true', help='skip summary.md and PNGs')


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from hotfloc_core.errors import ConfigError
    from hotfloc_core.sim import generate, get_preset
    from hotfloc_core.sim.presets import SENSORS

    preset = get_preset(args.preset, args.seed)
    if args.overlap is not None:
        if not 0.0 <= args.overlap <= 1.0:
            raise ConfigError(f'--overlap: {args.overlap} is not in [0, 1]')
        preset.trajectory.overlap = args.overlap
    if args.sensor is not None:
        if args.sensor not in SENSORS:
            raise ConfigError(f"--sensor: unknown model '{args.sensor}'; choose one of "
                              f"{', '.join(SENSORS)}")
        s = preset.sensor
        preset.sensor = dataclasses.replace(SENSORS[args.sensor], mount_height_m=s.mount_height_m,
                                            mount_tilt_deg=s.mount_tilt_deg,
                                            mount_spin=s.mount_spin)
    res = generate(args.out, preset, args.seed, num_sessions=args.sessions,
                   num_submaps=args.submaps, storage=args.storage, write_bags=not args.no_bags,
                   aerial=not args.no_aerial, summary=not args.no_summary, progress=True)
    n = sum(len(s.submaps) for s in res.sessions)
    print(f'simulated {len(res.sessions)} sessions, {n} submaps, '
          f'{len(res.aerial.tiles) if res.aerial else 0} aerial tiles in '
          f"{res.timings_s.get('total', 0.0):.1f} s -> {args.out}")
    return 0
