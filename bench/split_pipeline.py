"""The issue-18 validation split through the public CLI, registration included.

Split: database = session 0 of every validation world, pooled into one map; queries = every
session-1 submap (evaluated when a map entry lies within --radius, 3 m); hit = within 3 m.
The worlds are pooled by shifting each world's poses --shift-m metres along x (the submap
clouds are body-frame, so nothing else changes and no two worlds overlap), written as two
folder datasets (links to the submap files), then `hotfloc build-map` and
`hotfloc evaluate --reranker all`. Prints, per re-ranker, R@1 / R@5 of its ranking, R@1 after
registration (the ranked candidate nearest the published pose, else the ranked top-1:
`recall_at_1_registered`), SR all and what the node publishes.

    .venv/bin/python bench/split_pipeline.py data/train/val/mixed_200{0,1,2,3} \
        --out bench_out/split_pipeline [--weights W]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

STAMP_SHIFT_NS = 10 ** 13     # 10^4 s between worlds, so stamps stay ordered and unique


def pooled_folder(worlds: list[Path], session: int, out: Path, shift_m: float) -> Path:
    """Write OUT (poses.csv + submaps/ links) pooling ``session`` of every world."""
    from hotfloc_core.io.folders import POSES_HEADER

    sub = out / 'submaps'
    sub.mkdir(parents=True, exist_ok=True)
    rows = []
    for w, world in enumerate(worlds):
        src = world / 'folders' / f'session_{session:02d}'
        with open(src / 'poses.csv', newline='') as f:
            for row in csv.DictReader(f):
                name = f'w{w}_{Path(row["file"]).name}'
                link = sub / name
                if not link.is_symlink():
                    link.symlink_to((src / row['file']).resolve())
                row = dict(row, file=f'submaps/{name}',
                           stamp_ns=str(int(row['stamp_ns']) + w * STAMP_SHIFT_NS),
                           x=repr(float(row['x']) + w * shift_m))
                rows.append([row[k] for k in POSES_HEADER])
    with open(out / 'poses.csv', 'w', newline='') as f:
        csv.writer(f).writerows([POSES_HEADER] + rows)
    return out


def summary_rows(payload: dict) -> list[tuple[str, dict]]:
    """(re-ranker, metrics) of every re-ranker in the evaluate JSON (peers left out)."""
    return [(name, m) for name, m in payload['results'].items()
            if name != 'peers' and 'recall_at_1' in m]


def per_world(payload: dict, out: Path, shift_m: float, radius: float) -> dict[str, list]:
    """{re-ranker: [(world, queries, top-1 hits, localised)]} of the evaluated queries (a map
    entry within ``radius``), the world told by the shifted x of the ground truth."""
    import numpy as np

    from hotfloc_core.eval.metrics import planar_distances

    db_xy = np.load(out / 'map' / 'poses.npy')[:, :2, 3]
    with open(out / 'query_session' / 'poses.csv', newline='') as f:
        gt = {int(r['stamp_ns']): np.array([float(r['x']), float(r['y'])])
              for r in csv.DictReader(f)}
    table = {}
    for name, queries in payload.get('per_query', {}).items():
        counts: dict[int, list[int]] = {}
        for q in queries:
            xy = gt[int(q['stamp_ns'])]
            d = planar_distances(xy, db_xy)
            if d.min() > radius:
                continue
            c = counts.setdefault(int(round(xy[0] / shift_m)), [0, 0, 0])
            c[0] += 1
            c[1] += bool(q['top5']) and bool(d[q['top5'][0]] <= radius)
            c[2] += bool(q['accepted'] and q['success'])
        table[name] = [(w, *c) for w, c in sorted(counts.items())]
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('worlds', nargs='+', type=Path, help='validation worlds (simulator runs)')
    ap.add_argument('--out', type=Path, default=Path('bench_out/split_pipeline'))
    ap.add_argument('--weights', default=None)
    ap.add_argument('--config', default=None)
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--shift-m', type=float, default=10000.0)
    args = ap.parse_args(argv)

    from hotfloc_ros.cli import main as hotfloc

    out = args.out
    db_src = pooled_folder(args.worlds, 0, out / 'database_session', args.shift_m)
    q_src = pooled_folder(args.worlds, 1, out / 'query_session', args.shift_m)
    common = (['--weights', args.weights] if args.weights else []) + \
        (['--config', args.config] if args.config else [])
    radius = f'{args.radius:g}'
    result = out / 'evaluate.json'
    for argv_ in (['build-map', str(db_src), '-o', str(out / 'map'), '--overwrite'] + common,
                  ['evaluate', str(q_src), '--map', str(out / 'map'), '--reranker', 'all',
                   '--radii', radius, '--json', str(result)] + common):
        print(f'$ hotfloc {" ".join(argv_)}', flush=True)
        rc = hotfloc(argv_)
        if rc:
            raise SystemExit(f'hotfloc {argv_[0]} failed with exit {rc}')
    payload = json.loads(result.read_text())
    rows = summary_rows(payload)
    n = rows[0][1]['num_queries'] if rows else 0
    print(f'\n{n} queries, {len(args.worlds)} worlds pooled, hit = within {radius} m '
          f'(weights {payload.get("weights")})')
    print(f"{'re-ranker':<10} {'R@1':>6} {'R@5':>6} {'R@1 after reg':>14} {'SR all':>7} "
          f"{'localised':>10} {'wrong':>6}")
    for name, m in rows:
        pub = m.get('published') or {}
        print(f"{name:<10} {m['recall_at_1'][radius]:6.3f} {m['recall_at_5'][radius]:6.3f} "
              f"{m['recall_at_1_registered'][radius]:14.3f} {m['success_rate_all']:7.3f} "
              f"{pub.get('localised', 0):10.3f} {pub.get('wrong', 0):6.3f}")
    print('\nper world (queries / top-1 within the radius / localised):')
    for name, rows_ in per_world(payload, out, args.shift_m, args.radius).items():
        cells = '  '.join(f'{args.worlds[w].name} {n} / {hit} / {loc}' for w, n, hit, loc in rows_)
        print(f'{name:<10} {cells}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
