"""Retrieval and re-ranking on the validation split, against exhaustive Scan Context.

Split (issue 18): database = session 0 of every validation world, pooled; queries = every later
session submap with a database submap within --radius (3 m); hit = a top-N entry within 3 m.
Rows: the network's descriptor (the real inference path, ``net.encode``), each re-ranker of its
top-k (none / sgv / msgv, plus the yaw-aligned polar comparison and the registration head's
inlier count when asked), and Scan Context exhaustive / with the usual ring-key pre-filter.
Prints a table and writes JSON.

    .venv/bin/python bench/descriptor_split.py weights/cpu-small.safetensors \
        data/train/val/mixed_200{0,1,2,3} --json bench_out/split.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def recall_rows(ranked: np.ndarray, dist: np.ndarray, radius: float) -> dict[str, float]:
    """ranked (Q, k) database positions best first; dist (Q, M) metres."""
    hit = np.take_along_axis(dist, ranked, 1) <= radius
    return {'recall_at_1': float(hit[:, 0].mean()),
            'recall_at_5': float(hit[:, :5].any(1).mean()),
            f'recall_at_{ranked.shape[1]}': float(hit.any(1).mean())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('data', nargs='+', help='validation worlds (simulator runs)')
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--top-k', type=int, default=20, help='candidates the re-rankers see')
    ap.add_argument('--rerankers', default='none,sgv,polar,msgv')
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--no-scan-context', action='store_true')
    ap.add_argument('--json', default=None)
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
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.validation import ValidationSplit

    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    net = load_network(args.weights)
    data = SubmapSet.load(args.data, Preprocessor.from_config(cfg.preprocess), args.cache)
    split = ValidationSplit.make(data, args.radius, 10 ** 9)
    db, qs = split.database, split.queries
    dist = data.distance(qs[:, None], db[None, :])
    out: dict = {'weights': args.weights, 'fingerprint': net.fingerprint(), 'data': args.data,
                 'database': len(db), 'queries': len(qs), 'radius_m': args.radius}

    def encode(indices, desc):
        descs, levels, maps = [], [], []
        t0 = time.perf_counter()
        for i in tqdm(indices, desc=desc, leave=False):
            enc = net.encode([torch.from_numpy(data.points[i])])
            descs.append(enc.global_desc[0].numpy())
            levels.append(enc.cloud(0))
            maps.append(None if enc.polar_maps is None else enc.polar_maps[0])
        return np.stack(descs), levels, maps, (time.perf_counter() - t0) * 1e3 / len(indices)

    d_db, l_db, m_db, _ = encode(db, 'encode database')
    d_q, l_q, m_q, ms = encode(qs, 'encode queries')
    out['encode_ms'] = ms
    sim = d_q @ d_db.T
    k = min(args.top_k, len(db))
    top = np.argsort(-sim, axis=1, kind='stable')[:, :k]
    rows = {'descriptor': recall_rows(top, dist, args.radius)}
    for name in [n for n in args.rerankers.split(',') if n]:
        rr = make_reranker(name, net, cfg)

        def polar(q, rr=rr):
            if not getattr(rr, 'needs_polar', False):
                return {}
            return {'polar': PolarMaps(m_q[q], torch.stack([m_db[c] for c in top[q]]),
                                       net.polar_weighted)}

        t0 = time.perf_counter()
        ranked, probs = [], []
        for q in tqdm(range(len(qs)), desc=name, leave=False):
            order, scores = rr.rerank(l_q[q], [l_db[c] for c in top[q]], sim[q, top[q]],
                                      **polar(q))
            ranked.append(top[q][order])
            probs.append(scores)
        ms = (time.perf_counter() - t0) * 1e3 / len(qs)
        rows[f'rerank {name}'] = recall_rows(np.stack(ranked), dist, args.radius)
        rows[f'rerank {name}']['ms_per_query'] = ms
        if name == 'msgv':    # its score is a probability: BCE against within-radius labels
            p = np.clip(np.stack(probs), 1e-7, 1 - 1e-7)
            y = np.take_along_axis(dist, top, 1) <= args.radius
            rows[f'rerank {name}']['bce'] = float(-np.mean(np.where(y, np.log(p),
                                                                    np.log(1 - p))))
    if not args.no_scan_context:
        sc_db = np.stack([scan_context(data.points[i]) for i in db])
        sc_q = [scan_context(data.points[i]) for i in qs]
        for label, index in (('scan_context exhaustive', ScanContextIndex(sc_db)),
                             ('scan_context ring-key 10', ScanContextIndex(sc_db, 10, 0))):
            ranked = np.stack([index.search(d, k)[0] for d in tqdm(sc_q, desc=label,
                                                                    leave=False)])
            rows[label] = recall_rows(ranked, dist, args.radius)
    out['rows'] = rows
    width = max(len(r) for r in rows)
    print(f'{len(qs)} queries, {len(db)}-entry pooled database, hit = within '
          f'{args.radius:g} m; top-{k} re-ranked')
    print(f"{'method':<{width}}  R@1    R@5    R@{k}")
    for name, r in rows.items():
        bce = f"  BCE {r['bce']:.3f} (ln 2 = 0.693)" if 'bce' in r else ''
        print(f"{name:<{width}}  {r['recall_at_1']:.3f}  {r['recall_at_5']:.3f}  "
              f"{r[f'recall_at_{k}']:.3f}{bce}")
    if args.json:
        write_json(out, args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())
