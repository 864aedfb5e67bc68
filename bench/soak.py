"""Soak test of the localiser node (issue 11): 10 minutes at 20 Hz through the node over DDS.

Reports RSS growth (and its slope), latency percentiles and drops, and fails (exit 1) when the
node died, reported internal errors, or its memory kept growing beyond --max-slope MB/min after
warm-up. The short CI form is ``--short`` (20 s).

    .venv/bin/python bench/soak.py                  # 600 s at 20 Hz
    .venv/bin/python bench/soak.py --short          # CI form
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _node_common import add_load_arguments, run_load, write_json  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_load_arguments(p, duration_s=600.0)
    p.add_argument('--short', action='store_true', help='CI form: 20 s instead of 600 s')
    p.add_argument('--max-slope', type=float, default=5.0,
                   help='fail when node RSS grows faster than this (MB/min) over the run')
    args = p.parse_args(argv)
    if args.short:
        args.duration = min(args.duration, 20.0)
    report = run_load(args, 'soak')
    print(report.text())
    failures = []
    if not report.node_alive:
        failures.append('node died')
    if report.errors:
        failures.append(f'{report.errors} ERROR diagnostics')
    if report.processed == 0:
        failures.append('no submap processed')
    # A slope over a short run is dominated by allocator warm-up; judge it on >= 2 min runs.
    if report.duration_s >= 120 and report.rss_slope_mb_per_min > args.max_slope:
        failures.append(f'RSS slope {report.rss_slope_mb_per_min:.2f} MB/min > {args.max_slope}')
    write_json(report, args.json, {'bench': 'soak', 'failures': failures})
    print('soak: ' + ('PASS' if not failures else 'FAIL: ' + '; '.join(failures)))
    return 0 if not failures else 1


if __name__ == '__main__':
    sys.exit(main())
