"""Cross-source retrieval on simulator worlds: ground submaps against each world's ALS tiles.

Per world (as `hotfloc build-map WORLD/aerial` + `hotfloc evaluate` would see it): database =
the world's aerial tiles, queries = every ground submap of --session with a tile within
--radius (2-D); hit = the top-1 tile within --radius. Rows: the network's descriptor, its
re-rankers over all tiles (top-k = every tile; polar / msgv) and exhaustive Scan Context.
Prints a table (queries pooled over the worlds) and writes JSON.

    .venv/bin/python bench/cross_source.py weights/cpu-small.safetensors \
        data/aerial/val/mixed_410{0,1,2,3} --json bench_out/cross_source.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from _aerial_worlds import add_world_arguments, load_world  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_world_arguments(ap)
    ap.add_argument('--rerankers', default='polar,msgv,terrain')
    args = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.eval.peers.scan_context import ScanContextIndex, scan_context
    from hotfloc_core.eval.report import write_json
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.rerank import make_reranker
    from hotfloc_core.rerank.polar import PolarMaps
    from hotfloc_core.rerank.terrain import up_from_trunks

    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    net = load_network(args.weights)
    pre = Preprocessor.from_config(cfg.preprocess)
    rerankers = {n: make_reranker(n, net, cfg) for n in args.rerankers.split(',') if n}
    needs_up = any(getattr(r, 'needs_up', False) for r in rerankers.values())
    hits: dict[str, list[bool]] = {'descriptor': [], **{n: [] for n in rerankers},
                                   'scan_context exhaustive': []}
    per_world = []
    for world in args.worlds:
        w = load_world(world, net, pre, args)
        tiles, ground, dist, queries = w.tiles, w.ground, w.dist, w.queries
        with torch.no_grad():
            sc_index = ScanContextIndex(np.stack([scan_context(p) for p in tiles.points]))
            first = len(hits['descriptor'])
            for q in tqdm(queries, desc=Path(world).name, leave=False):
                enc = net.encode([torch.from_numpy(ground.points[q])])
                sim = w.tile_desc @ enc.global_desc[0].numpy()
                top = np.argsort(-sim, kind='stable')
                ranked = {'descriptor': top[0]}
                up = up_from_trunks(ground.points[q]) if needs_up else None
                for name, rr in rerankers.items():
                    extra = {} if not getattr(rr, 'needs_polar', False) else \
                        {'polar': PolarMaps(enc.polar_maps[0], w.tile_polar_maps[top],
                                            net.polar_weighted)}
                    if getattr(rr, 'needs_up', False):
                        extra['up'] = up      # as the localiser's encode gives it
                    order, _ = rr.rerank(enc.cloud(0), [w.tile_levels[c] for c in top],
                                         sim[top], **extra)
                    ranked[name] = top[order[0]]
                ranked['scan_context exhaustive'] = sc_index.search(
                    scan_context(ground.points[q]), 1)[0][0]
                for name, best in ranked.items():
                    hits[name].append(bool(dist[q, best] <= args.radius))
        per_world.append({'world': world, 'tiles': len(tiles), 'queries': len(queries),
                          **{k: float(np.mean(v[first:])) if len(queries) else 0.0
                             for k, v in hits.items()}})
    rows = {k: float(np.mean(v)) if v else 0.0 for k, v in hits.items()}
    n = len(hits['descriptor'])
    print(f"{n} ground queries against their world's ALS tiles "
          f'({sum(w["tiles"] for w in per_world)} tiles in {len(per_world)} worlds); '
          f'hit = top-1 within {args.radius:g} m')
    for name, r in rows.items():
        print(f'{name:<26s} R@1 {r:.3f}')
    if args.json:
        write_json({'weights': args.weights, 'fingerprint': net.fingerprint(),
                    'radius_m': args.radius, 'queries': n, 'recall_at_1': rows,
                    'worlds': per_world}, args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())
