"""Which re-rank evidence adds to which: listwise fusions of per-candidate scores (an experiment).

``lists`` encodes simulator worlds once and writes, for every query's descriptor top-k, the
candidate scores that the re-rankers compute (MSGV logit, yaw-aligned polar similarity,
retrieval cosine, SpectralGV fitness on the local context features without the retrieval
prior) with the labels (candidate within the radius) to an npz. Two ways to pick database and
queries: ``--split pooled`` = bench/descriptor_split.py's validation split (every world's first
session in one database); ``--split per-world`` = train/fusion.py's lists (one database per
world, as the polar stage fits the fusion).

``fit`` fits a linear listwise fusion (train/fusion.py's loss) of each subset of the columns
on one npz (training worlds) and prints R@1 on it and on another (the validation split), beside
the single scores and SGV's shipped rule (fitness x cosine^3).

    .venv/bin/python bench/fusion_features.py lists weights/cpu-small.safetensors \
        data/fusion/train/mixed_30* --split per-world --out bench_out/fusion_lists.npz
    .venv/bin/python bench/fusion_features.py lists weights/cpu-small.safetensors \
        data/train/val/mixed_200{0,1,2,3} --split pooled --out bench_out/split_lists.npz
    .venv/bin/python bench/fusion_features.py fit bench_out/fusion_lists.npz \
        bench_out/split_lists.npz
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

COLUMNS = ('msgv_logit', 'polar_similarity', 'retrieval_score', 'sgv_fitness')
NAMES = ('msgv', 'polar', 'retrieval', 'sgv', 'log sgv', 'log retrieval')


def make_lists(args) -> dict:
    import torch
    from tqdm import tqdm

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import load_network
    from hotfloc_core.model.polar import aligned_similarity
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.rerank import SGVReranker
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.validation import ValidationSplit

    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    net = load_network(args.weights).eval()
    sgv = SGVReranker.from_config(cfg.sgv, local_context=net.local_context)
    data = SubmapSet.load(args.data, Preprocessor.from_config(cfg.preprocess), args.cache)
    if args.split == 'pooled':
        split = ValidationSplit.make(data, args.radius, 10 ** 9)
        groups = [(split.database, split.queries)]
    else:
        groups = []
        for w in np.unique(data.world):
            ids = np.flatnonzero(data.world == w)
            first = data.session[ids].min()
            db, qs = ids[data.session[ids] == first], ids[data.session[ids] != first]
            near = data.distance(qs[:, None], db[None, :]).min(1) <= args.radius
            groups.append((db, qs[near]))
    needed = np.unique(np.concatenate([np.concatenate(g) for g in groups]))
    enc = {}
    t0 = time.perf_counter()
    with torch.inference_mode():
        for i in tqdm(needed, desc='encode', leave=False):
            e = net.encode([torch.from_numpy(data.points[i])])
            enc[int(i)] = (e.global_desc[0], e.polar_maps[0], e.cloud(0))
    encode_ms = (time.perf_counter() - t0) * 1e3 / len(needed)
    feats, labels, dists = [], [], []
    with torch.inference_mode():
        for db, qs in groups:
            desc = torch.stack([enc[int(i)][0] for i in db])
            for q in tqdm(qs, desc='lists', leave=False):
                best = (desc @ enc[int(q)][0]).topk(min(args.top_k, len(db)))
                top = db[best.indices.numpy()]
                cands = [enc[int(c)][2] for c in top]
                logit = net.msgv.logits(enc[int(q)][2], cands)
                polar, _ = aligned_similarity(enc[int(q)][1],
                                              torch.stack([enc[int(c)][1] for c in top]),
                                              net.polar_weighted)
                fitness = sgv.scores(enc[int(q)][2], cands)
                feats.append(torch.stack([logit, polar, best.values, fitness], 1).float()
                             .numpy())
                d = data.distance(np.full(len(top), q), top)
                dists.append(d)
                labels.append(d <= args.radius)
    k = min(len(f) for f in feats)
    return {'features': np.stack([f[:k] for f in feats]),
            'labels': np.stack([lb[:k] for lb in labels]),
            'dist': np.stack([d[:k] for d in dists]).astype(np.float32),
            'columns': np.array(COLUMNS), 'encode_ms': np.array(encode_ms)}


def fit_subset(x, y, cols: list[int], steps: int = 200):
    """Linear listwise fusion of columns ``cols`` of x (Q, k, C) on labels y (Q, k)."""
    import torch

    from hotfloc_core.train.fusion import listwise_loss
    lin = torch.nn.Linear(len(cols), 1)
    xs = torch.from_numpy(x[..., cols])
    mu, sd = xs.flatten(0, 1).mean(0), xs.flatten(0, 1).std(0).clamp(min=1e-6)
    yt = torch.from_numpy(y)
    opt = torch.optim.LBFGS(lin.parameters(), lr=1.0, max_iter=steps,
                            line_search_fn='strong_wolfe')

    def closure():
        opt.zero_grad()
        loss = listwise_loss(lin((xs - mu) / sd)[..., 0], yt)
        loss.backward()
        return loss

    opt.step(closure)
    return lambda z: lin((torch.from_numpy(z[..., cols]) - mu) / sd)[..., 0].detach().numpy()


def recall(scores: np.ndarray, y: np.ndarray) -> float:
    return float(np.take_along_axis(y, scores.argmax(1)[:, None], 1).mean())


def with_logs(x: np.ndarray) -> np.ndarray:
    """Appends log(max(fitness, 1e-4)) and log(max(cosine, 1e-3)) as columns 4 and 5: a linear
    fusion of those is SGV's multiplicative rule (fitness x cosine^e) with a learned e."""
    return np.concatenate([x, np.log(np.maximum(x[..., 3:4], 1e-4)),
                           np.log(np.maximum(x[..., 2:3], 1e-3))], -1).astype(np.float32)


def fit(args) -> int:
    train, evals = np.load(args.train), [np.load(p) for p in args.eval]
    xt, yt = with_logs(train['features']), train['labels']
    evals = [{'features': with_logs(e['features']), 'labels': e['labels']} for e in evals]
    rows = {}

    def add(name, fn):
        rows[name] = [recall(fn(xt), yt)] + [recall(fn(e['features']), e['labels'])
                                             for e in evals]

    add('descriptor', lambda z: z[..., 2])
    add('sgv shipped (fitness x cos^3)',
        lambda z: z[..., 3] * np.clip(z[..., 2], 0, 1) ** 3)
    for c in (0, 1, 3):
        add(f'{COLUMNS[c]} alone', lambda z, c=c: z[..., c])
    for r in (2, 3, 4):
        for cols in itertools.combinations(range(4), r):
            if 2 not in cols and r < 3:
                continue
            add('fused ' + '+'.join(COLUMNS[c].split('_')[0] for c in cols),
                fit_subset(xt, yt, list(cols)))
    for cols in ((4, 5), (1, 4, 5), (0, 1, 4, 5), (1, 2, 4), (1, 2, 4, 5)):
        add('fused ' + '+'.join(NAMES[c] for c in cols), fit_subset(xt, yt, list(cols)))
    head = ['train (' + Path(args.train).stem + f', {len(yt)})'] + \
        [Path(p).stem + f' ({len(e["labels"])})' for p, e in zip(args.eval, evals)]
    print(f'{"scorer":<40}' + ''.join(f'{h:>26}' for h in head))
    for name, vals in rows.items():
        print(f'{name:<40}' + ''.join(f'{v:>26.3f}' for v in vals))
    if args.json:
        Path(args.json).write_text(json.dumps({'columns': head, 'recall_at_1': rows}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    a = sub.add_parser('lists')
    a.add_argument('weights')
    a.add_argument('data', nargs='+')
    a.add_argument('--split', choices=('pooled', 'per-world'), default='pooled')
    a.add_argument('--out', required=True)
    a.add_argument('--radius', type=float, default=3.0)
    a.add_argument('--top-k', type=int, default=20)
    a.add_argument('--cache', default='cache/train')
    a.add_argument('--threads', type=int, default=2)
    b = sub.add_parser('fit')
    b.add_argument('train')
    b.add_argument('eval', nargs='+')
    b.add_argument('--json', default=None)
    args = ap.parse_args(argv)
    if args.cmd == 'lists':
        out = make_lists(args)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        np.savez(args.out, **out)
        y = out['labels']
        print(f'{len(y)} lists of {y.shape[1]}; any true {y.any(1).mean():.3f}; '
              f'descriptor R@1 {recall(out["features"][..., 2], y):.3f}; '
              f'encode {float(out["encode_ms"]):.0f} ms per submap')
        return 0
    return fit(args)


if __name__ == '__main__':
    sys.exit(main())
