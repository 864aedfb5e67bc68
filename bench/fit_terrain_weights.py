"""Fit the cross-source re-ranker's cue weights (``rerank.terrain.CUE_WEIGHTS``) on ALS worlds.

Per world: candidates = the world's ALS tiles (every tile when there are at most --top-k, else
the descriptor's top-k, as the localiser retrieves them), queries = every --every-th ground
submap of --session with a tile within --radius. For every list the three cues of
``TerrainReranker.cues`` are standardised over the list; the weights maximise the listwise
log-likelihood of the tiles within --radius (softmax over the list, L2 1e-3), fitted by
L-BFGS. Prints the weights, the training R@1 of each cue and of the fit, and the R@1 of the
fit left one world out; writes the cues (JSON) with --json.

    .venv/bin/python bench/fit_terrain_weights.py weights/cpu-small.safetensors \
        data/aerial/train/mixed_10{00..23} --every 3 --json bench_out/terrain_fit.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from _aerial_worlds import add_world_arguments, load_world  # noqa: E402

CUES = ('rmse', 'grad', 'scan_context')


def fit_weights(rows: list[dict]) -> np.ndarray:
    from scipy.optimize import minimize

    from hotfloc_core.rerank.terrain import standardised_cues

    data = [(standardised_cues(r), np.asarray(r['hit'], float)) for r in rows if any(r['hit'])]

    def loss(w):
        total, grad = 0.0, np.zeros_like(w)
        for x, hit in data:
            s = x @ w
            p = np.exp(s - s.max())
            p /= p.sum()
            total -= np.log((p * hit).sum() + 1e-12)
            q = p * hit / max((p * hit).sum(), 1e-12)
            grad -= x.T @ (q - p)
        n = max(len(data), 1)
        return total / n + 1e-3 * w @ w, grad / n + 2e-3 * w

    return minimize(loss, np.ones(len(CUES)), jac=True, method='L-BFGS-B').x


def recall(rows: list[dict], w: np.ndarray) -> float:
    from hotfloc_core.rerank.terrain import standardised_cues

    return float(np.mean([r['hit'][int(np.argmax(standardised_cues(r) @ w))] for r in rows]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_world_arguments(ap)
    ap.add_argument('--every', type=int, default=3)
    ap.add_argument('--top-k', type=int, default=20)
    args = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.eval.report import write_json
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.rerank.terrain import TerrainReranker, up_from_trunks

    torch.set_num_threads(args.threads)
    net = load_network(args.weights)
    pre = Preprocessor.from_config(HotflocConfig().preprocess)
    terrain = TerrainReranker()
    rows, t0, n_lists = [], time.perf_counter(), 0
    for world in tqdm(args.worlds, desc='worlds', unit='world'):
        w = load_world(world, net, pre, args)
        ground, dist = w.ground, w.dist
        with torch.no_grad():
            for q in w.queries[::args.every]:
                enc = net.encode([torch.from_numpy(ground.points[q])])
                top = np.argsort(-(w.tile_desc @ enc.global_desc[0].numpy()), kind='stable')
                top = top[:args.top_k]
                cues = terrain.cues(enc.cloud(0), [w.tile_levels[c] for c in top],
                                     up_from_trunks(ground.points[q]))
                rows.append({'world': str(world), 'query': int(q),
                             'hit': (dist[q, top] <= args.radius).tolist(),
                             **{k: np.asarray(v, float).tolist() for k, v in cues.items()}})
                n_lists += 1
    print(f'{n_lists} lists from {len(args.worlds)} worlds in {time.perf_counter() - t0:.0f} s')
    w = fit_weights(rows)
    print('weights (rmse, grad, scan_context):', ', '.join(f'{x:.3f}' for x in w))
    for i, name in enumerate(CUES):
        print(f'R@1 by {name:<13s} {recall(rows, np.eye(len(CUES))[i]):.3f}')
    print(f'R@1 equal weights   {recall(rows, np.ones(len(CUES))):.3f}')
    print(f'R@1 fitted (train)  {recall(rows, w):.3f}')
    worlds = sorted({r['world'] for r in rows})
    if len(worlds) > 1:
        held = [recall([r for r in rows if r['world'] == x],
                       fit_weights([r for r in rows if r['world'] != x])) for x in worlds]
        sizes = [sum(r['world'] == x for r in rows) for x in worlds]
        print(f'R@1 fitted, world left out {np.average(held, weights=sizes):.3f}')
    if args.json:
        write_json({'weights': args.weights, 'fitted': w.tolist(), 'cues': list(CUES),
                    'lists': rows}, args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())
