"""Benchmark: re-ranking latency per query (k candidates) for MSGV and SGV on synthetic levels.

Level sizes default to what the backbone gives for a 20k-point 30 m submap (~5k / 1.2k / 0.2k
octants fine -> coarse); features are random (timing does not depend on their values).

    .venv/bin/python bench/rerank.py [--k 20] [--threads 2] [--repeats 10]
        [--sizes 5000,1200,200] [--dims 64,128,64] [--caps 1024,512] [--lambdas 512,256,128 ...]
    .venv/bin/python bench/rerank.py --ablation [--steps 300] [--seeds 3]
    .venv/bin/python bench/rerank.py --proxy [--seeds 12] [--feat-noise 4.0]

Prints one line per configuration: median / min wall ms per query and CPU ms per query.
``--ablation`` instead trains MSGV with soft vs hard matching on synthetic pairs whose features
carry a dominant nuisance component (so the feature MLPs must learn to ignore it) and prints the
held-out pairwise accuracy P(beta_pos > beta_neg) and BCE of each. ``--proxy`` compares
SGV (level, cap, d) and untrained MSGV on toy-forest views with oracle (smooth, noisy) features:
1 positive (<= 6 m away) against 1 other-forest and 4 partly overlapping (14 m) negatives.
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


def _ablation_cloud(gen: torch.Generator, worlds: list[tuple[torch.Tensor, torch.Tensor]],
                    nuisance: float, keep: float = 0.8) -> list[LevelFeatures]:
    """One observation of a world: random rigid pose, ``keep`` share of each level, noisy feats.

    worlds: per level (W_s, 3) metres and (W_s, d) unit identity features; feats =
    [ids, nuisance * N(0, 1)] so raw cosine similarity is dominated by the nuisance.
    """
    yaw = float(torch.rand(1, generator=gen)) * 6.283
    c, s = float(np.cos(yaw)), float(np.sin(yaw))
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = (torch.rand(3, generator=gen) - 0.5) * 10.0
    out = []
    for world, ids in worlds:
        n = int(round(keep * len(world)))
        pick = torch.randperm(len(world), generator=gen)[:n]
        xyz = world[pick] @ rot.T + shift + 0.05 * torch.randn(n, 3, generator=gen)
        feats = torch.cat([ids[pick], nuisance * torch.randn(n, ids.shape[1], generator=gen)], 1)
        out.append(LevelFeatures(xyz, feats, torch.full((n,), -1, dtype=torch.long),
                                 torch.zeros(n, dtype=torch.long)))
    return out


def _ablation_triplet(gen: torch.Generator, sizes: list[int], nuisance: float):
    """(query, positive, negative) levels: the positive observes the query's world."""
    def worlds():
        box = torch.tensor([40.0, 40.0, 8.0])
        return [((torch.rand(n, 3, generator=gen) - 0.5) * box,
                 torch.nn.functional.normalize(torch.randn(n, 8, generator=gen), dim=1))
                for n in sizes]
    same, other = worlds(), worlds()
    return (_ablation_cloud(gen, same, nuisance), _ablation_cloud(gen, same, nuisance),
            _ablation_cloud(gen, other, nuisance))


def ablation(steps: int, seeds: int, nuisance: float, lr: float) -> None:
    """Soft vs hard matching: train on synthetic triplets, report held-out accuracy and BCE."""
    sizes, lam = [160, 80, 40], [48, 24, 12]
    print(f'ablation: steps={steps} seeds={seeds} sizes={sizes} lambda={lam} '
          f'nuisance={nuisance} lr={lr}')
    fixed = MSGV.fixed_identity(lam, [2.0, 2.0, 2.0])
    test_gen = torch.Generator().manual_seed(10_000)
    with torch.no_grad():
        wins = sum(int(b[0] > b[1]) for b in (
            fixed(q, [p, n]) for q, p, n in (_ablation_triplet(test_gen, sizes, nuisance)
                                             for _ in range(50))))
    print(f'fixed identity weights (no training): held-out accuracy {wins / 50:.3f}')
    for soft in (True, False):
        accs, bces = [], []
        for seed in range(seeds):
            torch.manual_seed(seed)
            msgv = MSGV([16, 16, 16], lam, [2.0, 2.0, 2.0], feat_dim=16,
                        soft_matching=soft)
            opt = torch.optim.Adam(msgv.parameters(), lr=lr)
            gen = torch.Generator().manual_seed(100 + seed)
            target = torch.tensor([1.0, 0.0])
            for _ in tqdm(range(steps), desc=f'{"soft" if soft else "hard"} seed {seed}',
                          leave=False):
                q, p, n = _ablation_triplet(gen, sizes, nuisance)
                loss = torch.nn.functional.binary_cross_entropy_with_logits(
                    msgv.logits(q, [p, n]), target)
                opt.zero_grad()
                loss.backward()
                opt.step()
            test_gen = torch.Generator().manual_seed(10_000)
            wins, bce = 0, 0.0
            with torch.no_grad():
                for _ in range(50):
                    q, p, n = _ablation_triplet(test_gen, sizes, nuisance)
                    logit = msgv.logits(q, [p, n])
                    wins += int(logit[0] > logit[1])
                    bce += float(torch.nn.functional.binary_cross_entropy_with_logits(
                        logit, target))
            accs.append(wins / 50)
            bces.append(bce / 50)
        print(f'{"soft" if soft else "hard"} matching: held-out accuracy '
              f'{np.mean(accs):.3f} (per seed {accs}), BCE {np.mean(bces):.3f}')


def _proxy_view(world: np.ndarray, center: np.ndarray, rng: np.random.Generator,
                feat_seed: int, noise: float) -> list[LevelFeatures]:
    """A 30 m-radius view of ``world`` at ``center`` in a random yaw frame, voxel levels
    1.875 / 3.75 / 7.5 m (like the cpu-small octree), oracle Fourier features plus noise."""
    from hotfloc_core.geometry import apply, invert
    from hotfloc_core.model.oracle_levels import random_fourier_features, voxel_pyramid

    sel = np.linalg.norm(world[:, :2] - center[:2], axis=1) < 30.0
    yaw = rng.uniform(0.0, 2 * np.pi)
    T_world_body = np.eye(4)
    T_world_body[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T_world_body[:2, 3] = center[:2]
    pts = apply(invert(T_world_body), world[sel]) + rng.normal(0, 0.03, (int(sel.sum()), 3))
    f = random_fourier_features(world[sel], 32, 2.0, seed=feat_seed) * 4
    f = f + noise * rng.normal(size=f.shape) * np.abs(f).mean()
    return voxel_pyramid(pts, [1.875, 3.75, 7.5], f)


def proxy(seeds: int, noise: float) -> None:
    """Top-1 of the positive among 6 candidates for SGV settings and untrained MSGV."""
    from hotfloc_core.model.oracle_levels import toy_forest

    results: dict[str, list[np.ndarray]] = {}
    for seed in tqdm(range(seeds), desc='proxy', leave=False):
        rng = np.random.default_rng(seed)
        world = toy_forest(rng, num_trees=220, size_m=100.0, ground_points=12000)
        other = toy_forest(rng, num_trees=220, size_m=100.0, ground_points=12000)
        a = rng.uniform(-15, 15, 3)
        query = _proxy_view(world, a, rng, seed, noise)
        cands = [_proxy_view(world, a + np.r_[rng.uniform(-6, 6, 2), 0], rng, seed, noise),
                 _proxy_view(other, rng.uniform(-15, 15, 3), rng, 1000 + seed, noise)]
        cands += [_proxy_view(world, a + np.r_[d, 0.0], rng, seed, noise)
                  for d in ([14.0, 0.0], [0.0, -14.0], [-14.0, 0.0], [0.0, 14.0])]
        for level in (0, 1):
            for cap in (512, 4096):
                for d in (1.6, 3.0):
                    sgv = SGVReranker(level=level, d_thresh_m=d, max_points=cap,
                                      offset_sigma_m=0.0)
                    results.setdefault(f'sgv level={level} cap={cap} d={d}', []).append(
                        sgv.scores(query, cands).numpy())
        for cap in (512, 4096):
            msgv = MSGV.fixed_identity([256, 128, 64], [5.0] * 3, max_points_per_level=cap)
            with torch.no_grad():
                results.setdefault(f'msgv fixed-identity cap={cap}', []).append(
                    msgv(query, cands).numpy())
    print(f'proxy: seeds={seeds} feat_noise={noise}; octants per level '
          f'{[len(lv) for lv in query]} (last query)')
    for name, rows in results.items():
        v = np.array(rows)
        print(f'{name:34s} top-1 {np.mean(v.argmax(1) == 0):.2f}  positive {v[:, 0].mean():.3f}'
              f'  negatives {v[:, 1:].mean():.3f}')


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
    ap.add_argument('--ablation', action='store_true', help='soft vs hard matching training')
    ap.add_argument('--steps', type=int, default=150)
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--nuisance', type=float, default=0.8)
    ap.add_argument('--lr', type=float, default=3e-3)
    ap.add_argument('--proxy', action='store_true', help='SGV/MSGV on toy-forest views')
    ap.add_argument('--feat-noise', type=float, default=4.0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.ablation:
        ablation(args.steps, args.seeds, args.nuisance, args.lr)
        return
    if args.proxy:
        proxy(args.seeds, args.feat_noise)
        return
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
                        cfg.model.msgv.feat_dim, cfg.model.msgv.power_iterations, cap,
                        soft).eval()
            med, best, cpu = time_reranker(MSGVReranker(msgv), query, cands, args.repeats)
            label = f'msgv cap={cap} lambda={lam} {"soft" if soft else "hard"}'
        else:
            sgv = SGVReranker.from_config(cfg.sgv)
            med, best, cpu = time_reranker(sgv, query, cands, args.repeats)
            label = f'sgv  level={cfg.sgv.level} cap={cap} d={cfg.sgv.d_thresh_m} m'
        print(f'{label:52s} median {med:7.1f} ms  min {best:7.1f} ms  cpu {cpu:7.1f} ms')


if __name__ == '__main__':
    main()
