"""Benchmark: re-ranking latency per query (k candidates) for MSGV and SGV on synthetic levels.

Level sizes default to what the backbone gives for a 20k-point 30 m submap (~5k / 1.2k / 0.2k
octants fine -> coarse); features are random (timing does not depend on their values).

    .venv/bin/python bench/rerank.py [--k 20] [--threads 2] [--repeats 10]
        [--sizes 5000,1200,200] [--dims 64,128,64] [--caps 1024,512] [--lambdas 512,256,128 ...]

Prints one line per configuration: median / min wall ms per query and CPU ms per query.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.config import HotflocConfig
from hotfloc_core.model.msgv import MSGV
from hotfloc_core.rerank import MSGVReranker, SGVReranker
from hotfloc_core.types import LevelFeatures


def synthetic_levels(gen: torch.Generator, sizes: list[int], dims: list[int]
                     ) -> list[LevelFeatures]:
    """One cloud: uniform centroids in a 60 m x 60 m x 10 m box (metres), Gaussian features."""
    box = torch.tensor([60.0, 60.0, 10.0])
    return [LevelFeatures((torch.rand(n, 3, generator=gen) - 0.5) * box,
                          torch.randn(n, d, generator=gen),
                          torch.full((n,), -1, dtype=torch.long), torch.zeros(n, dtype=torch.long))
            for n, d in zip(sizes, dims)]


def time_reranker(reranker, query, cands, repeats: int) -> tuple[float, float, float]:
    """(median wall ms, min wall ms, median process CPU ms) of reranker.rerank per query."""
    retrieval = np.linspace(1.0, 0.5, len(cands))
    reranker.rerank(query, cands, retrieval)                  # warm-up (allocator, kernels)
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        reranker.rerank(query, cands, retrieval)
        walls.append((time.perf_counter() - w0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
    return statistics.median(walls), min(walls), statistics.median(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--k', type=int, default=20)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--repeats', type=int, default=10)
    ap.add_argument('--sizes', default='5000,1200,200')
    ap.add_argument('--dims', default='64,128,64')
    ap.add_argument('--caps', default='', help='MSGV max_points_per_level values to try')
    ap.add_argument('--lambdas', nargs='*', default=[],
                    help='MSGV num_correspondences settings to try, e.g. 512,256,128')
    ap.add_argument('--hard', action='store_true', help='also time hard (argmax) matching')
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [int(x) for x in args.sizes.split(',')]
    dims = [int(x) for x in args.dims.split(',')]
    gen = torch.Generator().manual_seed(0)
    query = synthetic_levels(gen, sizes, dims)
    cands = [synthetic_levels(gen, sizes, dims) for _ in range(args.k)]
    cfg = HotflocConfig()
    caps = [int(c) for c in args.caps.split(',')] if args.caps else [
        cfg.model.msgv.max_points_per_level]
    lambdas = [[int(x) for x in lam.split(',')] for lam in args.lambdas] or [
        cfg.model.msgv.num_correspondences]
    runs = []
    for cap in caps:
        for lam in lambdas:
            for soft in ([True, False] if args.hard else [cfg.model.msgv.soft_matching]):
                runs.append(('msgv', cap, lam, soft))
    runs.append(('sgv', cfg.sgv.max_points, None, None))
    print(f'k={args.k} threads={args.threads} level sizes={sizes} dims={dims} '
          f'repeats={args.repeats}')
    for kind, cap, lam, soft in tqdm(runs, desc='configs', leave=False):
        if kind == 'msgv':
            msgv = MSGV(dims, lam, cfg.model.msgv.sigma_d_m[:len(lam)] or [5.0] * len(lam),
                        cfg.model.msgv.feat_dim, cfg.model.msgv.power_iterations, cap, soft,
                        cfg.model.msgv.temperature).eval()
            med, best, cpu = time_reranker(MSGVReranker(msgv), query, cands, args.repeats)
            label = f'msgv cap={cap} lambda={lam} {"soft" if soft else "hard"}'
        else:
            sgv = SGVReranker.from_config(cfg.sgv)
            med, best, cpu = time_reranker(sgv, query, cands, args.repeats)
            label = f'sgv  level={cfg.sgv.level} cap={cap} d={cfg.sgv.d_thresh_m} m'
        print(f'{label:52s} median {med:7.1f} ms  min {best:7.1f} ms  cpu {cpu:7.1f} ms')


if __name__ == '__main__':
    main()
