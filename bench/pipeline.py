"""End-to-end localisation latency: encode + retrieve + re-rank + register, per stage.

Default setup (issue 9 acceptance): k = 20 candidates, a 10k-entry map, 20k-point submaps.
The map is a real MapDatabase of 10k entries (unique random unit descriptors, faiss exact
search) whose per-entry local features come from a pool of real encodings of distinct forest
submaps (16 by default): writing 10k full feature pyramids of 20k-point submaps would take
~7 GB of disk, and the pooled entries cost the same to load and re-rank as unique ones.
Registrations per query: --registrations (default 1 = one registration, the issue-9 figure;
the localiser's default pose selection, accept.selection most_inliers, registers
accept.max_registrations = 20 candidates: pass --registrations 20 for that figure).
Weights: --weights FILE, else the shipped weights, else a seeded random network (costs depend
on shapes, not on weight values).

    .venv/bin/python bench/pipeline.py [--entries 10000] [--points 20000] [--k 20]
        [--queries 12] [--reranker msgv] [--registrations 1] [--threads 2] [--profile]
        [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

STAGES = ('preprocess', 'encode', 'retrieve', 'rerank', 'register')
TARGET_MS = 100.0


class PooledDatabase:
    """MapDatabase interface: search/pose/stamp from a real 10k map, levels from a pool."""

    def __init__(self, db, pool_levels):
        self.db, self.pool = db, pool_levels

    def __len__(self):
        return len(self.db)

    def search(self, desc, k):
        return self.db.search(desc, k)

    def pose(self, i):
        return self.db.pose(i)

    def stamp(self, i):
        return self.db.stamp(i)

    def levels(self, i, device='cpu'):
        import torch

        from hotfloc_core.types import LevelFeatures

        # Copy like MapDatabase.levels does from its memory-mapped float16 arrays.
        return [LevelFeatures(torch.from_numpy(np.array(xyz, np.float32)),
                              torch.from_numpy(np.array(f, np.float32)),
                              torch.from_numpy(np.array(p, np.int64)),
                              torch.zeros(len(xyz), dtype=torch.long)).to(device)
                for xyz, f, p in self.pool[int(i) % len(self.pool)]]


def forest(points: int, seed: int) -> np.ndarray:
    try:
        from forest_cloud import forest_submap
    except ImportError:  # fall back to a simple stand-in
        rng = np.random.default_rng(seed)
        pts = rng.uniform(-30, 30, (points, 3))
        pts[:, 2] = rng.uniform(0, 15, points)
        return pts.astype(np.float32)
    return forest_submap(points, 30.0, seed)


def build_map(path: Path, net, entries: int, pool_size: int, raw_points: int, pre, seed: int):
    import torch
    from tqdm import tqdm

    from hotfloc_core.database_writer import MapDatabaseWriter
    from hotfloc_core.types import LevelFeatures

    rng = np.random.default_rng(seed)
    pool, descs, n_pts = [], [], []
    for j in tqdm(range(pool_size), desc='encode pool', unit='submap'):
        pts = pre(forest(raw_points, 1000 + j))
        n_pts.append(len(pts))
        enc = net.encode([torch.from_numpy(pts)])
        lv = enc.cloud(0)
        pool.append([(l.xyz.numpy().copy(), l.feats.numpy().astype(np.float16),
                      l.parent.numpy().copy()) for l in lv])
        descs.append(enc.global_desc[0].numpy())
    tiny = []
    for s in range(len(net.level_dims)):
        parent = torch.zeros(1, dtype=torch.long) if s + 1 < len(net.level_dims) else \
            torch.full((1,), -1)
        tiny.append(LevelFeatures(torch.zeros(1, 3), torch.zeros(1, net.level_dims[s]), parent,
                                  torch.zeros(1, dtype=torch.long)))
    with MapDatabaseWriter(path, net.fingerprint(), net.level_dims, 'bench/pipeline',
                           overwrite=True) as w:
        for i in tqdm(range(entries), desc='write map', unit='entry', mininterval=2):
            d = descs[i] if i < pool_size else rng.normal(size=len(descs[0])).astype(np.float32)
            T = np.eye(4)
            T[:3, 3] = rng.uniform(-2000, 2000, 3) * [1, 1, 0]
            w.add(tiny, d / np.linalg.norm(d), T, i)
    return pool, float(np.mean(n_pts))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--entries', type=int, default=10_000)
    ap.add_argument('--points', type=int, default=20_000, help='points per submap after '
                    'preprocessing (preprocess.max_points)')
    ap.add_argument('--k', type=int, default=20)
    ap.add_argument('--queries', type=int, default=12)
    ap.add_argument('--warmup', type=int, default=2)
    ap.add_argument('--pool', type=int, default=16)
    ap.add_argument('--reranker', default='msgv', choices=('msgv', 'sgv', 'none'))
    ap.add_argument('--registrations', type=int, default=1,
                    help='candidates registered per query (most-inliers selection)')
    ap.add_argument('--candidate-cache', type=int, default=None,
                    help='runtime.candidate_cache entries (default: the config); 0 = every '
                         'query reads and prepares its candidates afresh (cold)')
    ap.add_argument('--weights', default=None)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--device', default='cpu')
    ap.add_argument('--profile', action='store_true', help='torch profiler top ops')
    ap.add_argument('--json', default=None)
    args = ap.parse_args()

    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.database import MapDatabase
    from hotfloc_core.localiser import Localiser, RefineSettings
    from hotfloc_core.model.network import HOTFLoc, default_weights_path, load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.rerank import make_reranker

    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    cfg.preprocess.max_points = args.points
    weights = args.weights or (str(default_weights_path()) if default_weights_path().is_file()
                               else None)
    if weights:
        net = load_network(weights, args.device)
    else:
        torch.manual_seed(0)
        net = HOTFLoc.from_config(cfg.model).eval().to(args.device)
    pre = Preprocessor.from_config(cfg.preprocess)
    raw = int(args.points * 2.2)  # the voxel grid removes about half; the cap trims the rest
    with tempfile.TemporaryDirectory(prefix='hotfloc-bench-') as tmp:
        t0 = time.perf_counter()
        pool, mean_pts = build_map(Path(tmp) / 'map', net, args.entries, args.pool, raw, pre, 0)
        build_s = time.perf_counter() - t0
        db = PooledDatabase(MapDatabase.open(Path(tmp) / 'map'), pool)
        loc = Localiser(net, db, {args.reranker: make_reranker(args.reranker, net, cfg)}, pre,
                        top_k=args.k, default_reranker=args.reranker,
                        max_registrations=args.registrations, selection='most_inliers',
                        min_inliers=0, min_inlier_ratio=0.0,
                        candidate_cache=cfg.runtime.candidate_cache if args.candidate_cache is None
                        else args.candidate_cache,
                        refine=RefineSettings.from_config(cfg.refine), device=args.device)
        queries = [pre(forest(raw, 5000 + q)) for q in range(args.warmup + args.queries)]
        from hotfloc_core.types import Submap

        times = {s: [] for s in STAGES + ('pipeline', 'total')}
        n_points = []
        cpu_ms = []
        for q, pts in enumerate(queries):
            c0 = time.process_time()
            res = loc.localise(Submap(pts, q))
            if q < args.warmup:
                continue
            cpu_ms.append((time.process_time() - c0) * 1e3)
            n_points.append(len(pts))
            for s in STAGES:
                times[s].append(res.timings_ms[s])
            times['pipeline'].append(sum(res.timings_ms[s] for s in STAGES[1:]))
            times['total'].append(res.timings_ms['total'])
        if args.profile:
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU]) as prof:
                loc.localise(Submap(queries[-1], 0))
            print(prof.key_averages().table(sort_by='self_cpu_time_total', row_limit=15))
    rows = {s: {'mean': float(np.mean(v)), 'std': float(np.std(v)),
                'p50': float(np.median(v)), 'p90': float(np.percentile(v, 90))}
            for s, v in times.items()}
    pipe = rows['pipeline']['mean']
    print(f'\nmap {args.entries} entries (built in {build_s:.0f} s), k = {args.k}, '
          f'{np.mean(n_points):.0f} points per query (pool {mean_pts:.0f}), '
          f'reranker {args.reranker}, {args.registrations} registration(s) per query, '
          f'candidate cache {loc.candidate_cache.size} (hits {loc.candidate_cache.hits}, misses '
          f'{loc.candidate_cache.misses}), '
          f'{args.threads} threads, weights '
          f'{weights or "random (seeded)"}, {args.queries} queries after {args.warmup} warm-up, '
          f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs')
    print('| stage | mean ms | std | p50 | p90 | share of pipeline |')
    print('|---|---|---|---|---|---|')
    for s in STAGES + ('pipeline', 'total'):
        r = rows[s]
        share = f"{100 * r['mean'] / pipe:.0f} %" if s in STAGES[1:] else ''
        name = {'pipeline': 'encode+retrieve+rerank+register', 'total': 'total incl. preprocess'
                }.get(s, s)
        print(f"| {name} | {r['mean']:.1f} | {r['std']:.1f} | {r['p50']:.1f} | {r['p90']:.1f} | "
              f'{share} |')
    print(f'\nprocess CPU time per query (all threads): {np.mean(cpu_ms):.0f} ms mean; on an idle '
          f'machine the wall time lies between CPU/{args.threads} and CPU')
    verdict = 'meets' if pipe <= TARGET_MS else 'misses'
    print(f'\npipeline mean {pipe:.0f} ms: {verdict} the {TARGET_MS:.0f} ms (10 Hz) target')
    if args.json:
        Path(args.json).write_text(json.dumps({'args': vars(args), 'stages_ms': rows,
                                               'points': float(np.mean(n_points)),
                                               'cpu_ms_mean': float(np.mean(cpu_ms)),
                                               'weights': weights,
                                               'loadavg': os.getloadavg()}, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
