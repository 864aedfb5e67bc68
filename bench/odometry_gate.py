"""Odometry gate on a kidnapped-robot session: precision of published poses with and without it.

The query session of a simulated world (bench/heldout.py's pine_plantation_1, session 1) is
spliced into a kidnap: submaps A (default 0-15) are driven, then the robot is carried to where
submaps B (default 28-39) start, while the odometry runs on as if nothing happened (it stays
put during the carry; B's odometry increments follow A's end). The spliced session is written as
a rosbag2 (/submap, /gt_pose, /odom) and replayed as ``hotfloc evaluate`` replays a bag: every
submap through the real Localiser, odometry from the bag's /odom (``read_bag_odometry``).

Each query is encoded once and localised twice: with the shipped accept gates, and with the
gates open (``min_inliers`` 3, ``min_inlier_ratio`` 0), where the most-inliers selection settles
on the registration with most inliers, so the fixes the node would accept at ``min_inliers`` T
(ratio gate off) are exactly those with at least T inliers. For each setting the accepted
fixes are published without the gate, and through ``OdometryGate`` (``accept.odometry``
defaults). A published pose is correct within 2 m and 5 deg of the ground truth. Wrong fixes
come from perceptual aliasing (the plantation's rows) and from loosened gates; the gate holds
those that the odometry contradicts.

    OMP_NUM_THREADS=1 .venv/bin/python bench/odometry_gate.py --json bench_out/odometry_gate.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
WORLD = REPO / 'bench_out' / 'heldout' / 'worlds' / 'pine_plantation_1'
MAP = REPO / 'bench_out' / 'heldout' / 'maps' / 'pine_plantation_s1'
CARRY_S = 5.0   # seconds the robot is carried (odometry stands still)


def _span(text: str) -> slice:
    a, b = (int(v) for v in text.split(':'))
    return slice(a, b)


def splice_kidnap(bag: Path, out: Path, part_a: slice, part_b: slice) -> dict:
    """Write the kidnap bag; -> {'kidnap_index': first query after the carry, 'jump_m': ...}."""
    from hotfloc_core.geometry import invert
    from hotfloc_core.io import bags, open_source
    from hotfloc_core.sim.writers import write_bag

    subs = [(s.stamp_ns, s.points, T) for s, T in open_source(bag, '/submap', '/gt_pose')]
    odo_st, odo = bags.read_poses(bag, '/odom')
    a, b = subs[part_a], subs[part_b]
    a_end, b_start = a[-1][0], b[0][0]
    shift = a_end + int(CARRY_S * 1e9) - b_start            # B's stamps follow A's end
    in_a = odo_st <= a_end
    in_b = odo_st >= b_start
    T_a_end = odo[in_a][-1]
    # odometry during B: A's last odometry pose, then B's own increments
    odo_b = [T_a_end @ invert(odo[in_b][0]) @ T for T in odo[in_b]]
    stamps = np.concatenate([odo_st[in_a], odo_st[in_b] + shift])
    poses = np.concatenate([odo[in_a], np.stack(odo_b)])
    session = SimpleNamespace(
        stamps_ns=np.array([s for s, _, _ in a] + [s + shift for s, _, _ in b], np.int64),
        submaps=[p for _, p, _ in a + b],
        T_map_body=np.stack([T for _, _, T in a + b]),
        trajectory=SimpleNamespace(stamps_ns=stamps), T_odom_body=poses)
    write_bag(out, session)
    jump = float(np.linalg.norm(b[0][2][:3, 3] - a[-1][2][:3, 3]))
    return {'kidnap_index': len(a), 'jump_m': jump, 'queries': len(a) + len(b)}


def ensure_map(map_path: Path, world: Path, out: Path, fingerprint: str,
               weights: str | None = None) -> Path:
    """The held-out map when it was made with these weights, else one built here with them."""
    import json

    manifest = map_path / 'manifest.json'
    if manifest.exists() and json.loads(manifest.read_text()).get('fingerprint') == fingerprint:
        return map_path
    from hotfloc_ros.cli import main

    built = out / 'map'
    print(f'building a map of {world.name} session 0 (weights changed since {map_path})')
    if main(['build-map', str(world / 'bags' / 'session_00'), '-o', str(built), '--overwrite',
             '--cloud-topic', '/submap', '--pose-topic', '/gt_pose',
             *(['--weights', weights] if weights else [])]):
        raise SystemExit('build-map failed')
    return built


def _row(res, T_gt: np.ndarray, rte_m, rre_deg) -> dict:
    reg = res.registration
    err = (rte_m(res.T_map_query, T_gt), rre_deg(res.T_map_query, T_gt)) if res.accepted \
        else (None, None)
    return {'stamp': int(res.stamp_ns), 'accepted': bool(res.accepted), 'T': res.T_map_query,
            'correct': bool(res.accepted and err[0] <= 2.0 and err[1] <= 5.0),
            'rte_m': err[0], 'rre_deg': err[1],
            'inliers': 0 if reg is None else int(reg.inlier_count),
            'ratio': 0.0 if reg is None else float(reg.inlier_ratio)}


def score(rows: list[dict], threshold: int, min_ratio: float, gate_cfg, track,
          kidnap: int) -> dict:
    """Publish the fixes with >= threshold inliers (and >= min_ratio inlier ratio), with and
    without the odometry gate."""
    from hotfloc_core.odometry_gate import OdometryGate

    gate = OdometryGate(gate_cfg, track)
    out = {}
    pub = {'without gate': [], 'with gate': []}
    for i, r in enumerate(rows):
        if not (r['accepted'] and r['inliers'] >= threshold and r['ratio'] >= min_ratio):
            continue
        pub['without gate'].append((i, r['correct']))
        if gate.check(r['stamp'], r['T']).published:
            pub['with gate'].append((i, r['correct']))
    for name, got in pub.items():
        correct = sum(c for _, c in got)
        wrong = len(got) - correct
        after = [i for i, c in got if i >= kidnap and c]
        out[name] = {'published': len(got), 'correct': correct, 'wrong': wrong,
                     'precision': correct / len(got) if got else None,
                     'first_after_kidnap': after[0] - kidnap if after else None}
    out['with gate']['stats'] = gate.stats.as_dict()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--world', default=str(WORLD), help='simulated world (bench/heldout.py)')
    ap.add_argument('--map', default=str(MAP), help='map of its session 0 (rebuilt when the '
                                                    'weights changed)')
    ap.add_argument('--weights', default=None)
    ap.add_argument('--part-a', default='0:16', help='query submaps before the kidnap')
    ap.add_argument('--part-b', default='28:40', help='query submaps after the kidnap')
    ap.add_argument('--thresholds', default='70,40,20,3',
                    help='accept.min_inliers values to score with the ratio gate off (the '
                         'shipped gates are always scored)')
    ap.add_argument('--out', default=str(REPO / 'bench_out' / 'odometry_gate'))
    ap.add_argument('--json', default=None)
    args = ap.parse_args(argv)

    import torch

    from hotfloc_core.config import load_config
    from hotfloc_core.eval.report import write_json
    from hotfloc_core.geometry import rre_deg, rte_m
    from hotfloc_core.io import open_source
    from hotfloc_core.localiser import Localiser
    from hotfloc_core.model.network import load_network
    from hotfloc_core.odometry_gate import read_bag_odometry

    torch.set_num_threads(1)
    world, out = Path(args.world), Path(args.out)
    if not (world / 'bags' / 'session_01').exists():
        raise SystemExit(f'{world}: no bags/session_01; run bench/heldout.py first or pass '
                         '--world')
    out.mkdir(parents=True, exist_ok=True)
    kid = splice_kidnap(world / 'bags' / 'session_01', out / 'kidnap', _span(args.part_a),
                        _span(args.part_b))
    print(f"kidnap bag {out / 'kidnap'}: {kid['queries']} queries, carried {kid['jump_m']:.1f} "
          f"m before query {kid['kidnap_index']}")
    fingerprint = load_network(args.weights, 'cpu').fingerprint()
    map_path = ensure_map(Path(args.map), world, out, fingerprint, args.weights)
    cfg = load_config(None, {'accept': {'min_inliers': 3, 'min_inlier_ratio': 0.0}})
    shipped = load_config().accept
    loc = Localiser.from_config(cfg, map_path, args.weights, rerankers=(cfg.reranker,))
    odo = read_bag_odometry(out / 'kidnap', exclude=('/gt_pose',))
    rows, shipped_rows, t0 = [], [], time.perf_counter()
    for submap, T_gt in open_source(out / 'kidnap'):
        query = loc.encode(submap)
        for gates, into in (((3, 0.0), rows),
                            ((shipped.min_inliers, shipped.min_inlier_ratio), shipped_rows)):
            loc.min_inliers, loc.min_inlier_ratio = gates
            into.append(_row(loc.localise_encoded(query), T_gt, rte_m, rre_deg))
    seconds = time.perf_counter() - t0
    print(f'{len(rows)} queries localised in {seconds:.1f} s (reranker {cfg.reranker}, '
          f'1 thread); odometry {odo.topic}: {len(odo.track)} samples')
    settings = [('shipped', shipped_rows, 0, 0.0)]
    settings += [(str(int(t)), rows, int(t), 0.0) for t in args.thresholds.split(',')]
    results = {}
    print(f"\n{'min_inliers':>11} | {'gate':<12} | {'published':>9} | {'wrong':>5} | "
          f"{'precision':>9} | {'held':>4} | first correct after kidnap")
    for label, got, thr, ratio in settings:
        r = score(got, thr, ratio, cfg.accept.odometry, odo.track, kid['kidnap_index'])
        results[label] = r
        for name in ('without gate', 'with gate'):
            m = r[name]
            prec = '-' if m['precision'] is None else f"{100 * m['precision']:.1f} %"
            held = r['with gate']['stats']['held'] if name == 'with gate' else 0
            first = '-' if m['first_after_kidnap'] is None else \
                f"query +{m['first_after_kidnap']}"
            print(f"{label:>11} | {name:<12} | {m['published']:>9} | {m['wrong']:>5} | "
                  f"{prec:>9} | {held:>4} | {first}")
    print('(wrong = more than 2 m / 5 deg off; held = fixes the gate did not publish)')
    if args.json:
        per_query = {name: [{k: v for k, v in r.items() if k != 'T'} for r in got]
                     for name, got in (('open gates', rows), ('shipped gates', shipped_rows))}
        write_json({'world': str(world), 'kidnap': kid, 'map': str(map_path),
                    'queries_s': seconds,
                    'gate_config': vars(cfg.accept.odometry),
                    'results': results, 'per_query': per_query}, args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())
