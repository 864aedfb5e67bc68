"""SpectralGV variants on the validation split, from cached encodings (an experiment bench).

Encodes the split once (bench/descriptor_split.py's split: session 0 pooled as the database,
later-session submaps within 3 m as queries), caches each submap's level-0 / level-1 centroids
and the descriptor's top-k to an npz, then scores SGV variants of the local context features
(keypoint level, cap, distance threshold, offset prior, pose verification) in seconds each.

    .venv/bin/python bench/sgv_sweep.py weights/cpu-small.safetensors \
        data/train/val/mixed_200{0,1,2,3} --cache-npz bench_out/split_levels.npz \
        --variants a0,a1,a2,a3,a4,a6,a8,a16 --json bench_out/sgv_prior_val.json
    .venv/bin/python bench/sgv_sweep.py plot docs/img/sgv_retrieval_prior.png \
        bench_out/sgv_prior_fusion.json:fusion bench_out/sgv_prior_val.json:validation
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def encode_split(args) -> dict:
    import torch
    from tqdm import tqdm

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.validation import ValidationSplit

    cfg = HotflocConfig()
    net = load_network(args.weights)
    data = SubmapSet.load(args.data, Preprocessor.from_config(cfg.preprocess), args.cache)
    split = ValidationSplit.make(data, args.radius, 10 ** 9)
    db, qs = split.database, split.queries
    out = {'dist': data.distance(qs[:, None], db[None, :]).astype(np.float32)}
    descs, l0, l1 = [], [], []
    with torch.inference_mode():
        for i in tqdm(np.concatenate([db, qs]), desc='encode', leave=False):
            enc = net.encode([torch.from_numpy(data.points[i])])
            descs.append(enc.global_desc[0].numpy())
            lv = enc.cloud(0)
            l0.append(lv[0].xyz.numpy())
            l1.append(lv[1].xyz.numpy())
    descs = np.stack(descs)
    out['sim'] = descs[len(db):] @ descs[:len(db)].T
    out['n0'] = np.array([len(x) for x in l0])
    out['n1'] = np.array([len(x) for x in l1])
    out['l0'] = np.concatenate(l0)
    out['l1'] = np.concatenate(l1)
    out['n_db'] = np.array(len(db))
    return out


def split_levels(cache: dict) -> tuple[list[np.ndarray], list[np.ndarray]]:
    o0 = np.concatenate([[0], np.cumsum(cache['n0'])])
    o1 = np.concatenate([[0], np.cumsum(cache['n1'])])
    l0 = [cache['l0'][o0[i]:o0[i + 1]] for i in range(len(cache['n0']))]
    l1 = [cache['l1'][o1[i]:o1[i + 1]] for i in range(len(cache['n1']))]
    return l0, l1


def variant_scores(q, cands, v, retrieval=None):
    """Scores (k,) of one query against its candidates for variant v (a dict)."""
    import torch
    import torch.nn.functional as F

    from hotfloc_core.rerank.spectral import (
        consistency_matrix,
        leading_eigenvector,
        spectral_score,
        weighted_kabsch,
    )
    q_xyz, q_feat, q_ref = q
    fq = F.normalize(q_feat, dim=-1)
    n = len(q_xyz)
    corr, valid = [], []
    for c in cands:
        fp = F.normalize(c[1], dim=-1)
        s = fq @ fp.t()
        best = s.max(1)
        ok = torch.ones(n, dtype=torch.bool)
        if v.get('mutual'):
            ok &= s.max(0).indices[best.indices] == torch.arange(n)
        if v.get('ratio'):
            two = s.topk(2, dim=1).values
            ok &= (1 - two[:, 0]) < v['ratio'] * (1 - two[:, 1])
        corr.append(c[0][best.indices])
        valid.append(ok)
    corr, valid = torch.stack(corr), torch.stack(valid)
    m = consistency_matrix(q_xyz[None], corr, v['d'], valid, transposed=True)
    ev = leading_eigenvector(m, valid, 5, transposed=True)
    score = spectral_score(m, ev, valid, transposed=True)
    top = min(v.get('top', 64), n)
    w, idx = torch.where(valid, ev, torch.zeros_like(ev)).topk(top, dim=1)
    g = idx[..., None].expand(-1, -1, 3)
    a = q_xyz.expand(len(cands), n, 3).gather(1, g).double()
    c = corr.gather(1, g).double()
    rot, t = weighted_kabsch(a, c, w.double())
    if v.get('refine'):
        # point-to-point ICP of the query's reference centroids onto the candidate's
        for _ in range(v['refine']):
            new_r, new_t = [], []
            for b, cand in enumerate(cands):
                src = (q_ref.double() @ rot[b].T) + t[b]
                dd, nn = torch.cdist(src.float(), cand[2]).min(1)
                keep = dd < v.get('icp_max', 2.0)
                if int(keep.sum()) < 3:
                    new_r.append(rot[b])
                    new_t.append(t[b])
                    continue
                r2, t2 = weighted_kabsch(
                    q_ref.double()[keep][None], cand[2].double()[nn[keep]][None],
                    torch.ones((1, int(keep.sum())), dtype=torch.float64))
                new_r.append(r2[0])
                new_t.append(t2[0])
            rot, t = torch.stack(new_r), torch.stack(new_t)
    offset = t[:, :2].norm(dim=1).float()
    if v.get('inlier'):
        fr = []
        for b, cand in enumerate(cands):
            src = (q_ref.double() @ rot[b].T) + t[b]
            dd = torch.cdist(src.float(), cand[2]).min(1).values
            fr.append((dd < v['inlier']).float().mean())
        base = torch.stack(fr)
        score = base if v.get('inlier_only') else score * base
    if v.get('alpha'):
        score = score * torch.as_tensor(retrieval).float().clamp(min=0) ** v['alpha']
    if v.get('sigma', 0) > 0:
        score = score * torch.exp(-offset.square() / (2.0 * v['sigma'] ** 2))
    return score


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('data', nargs='+')
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--top-k', type=int, default=20)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--cache-npz', default=str(REPO / 'bench_out' / 'split_levels.npz'))
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--variants', default='base',
                    help='comma list: base, nosigma, cap1024, d2, ..., a<exponent> (the '
                         'retrieval prior, e.g. a3), a<e>s0 (without the offset prior)')
    ap.add_argument('--json', default=None, help='write {variant: R@1} here')
    args = ap.parse_args(argv)

    import torch

    from hotfloc_core.model.network import load_network
    from hotfloc_core.rerank.sgv import keypoint_features
    from hotfloc_core.rerank.spectral import coordinate_subset

    torch.set_num_threads(args.threads)
    path = Path(args.cache_npz)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **encode_split(args))
    cache = dict(np.load(path))
    l0, l1 = split_levels(cache)
    n_db = int(cache['n_db'])
    sim, dist = cache['sim'], cache['dist']
    k = args.top_k
    top = np.argsort(-sim, axis=1, kind='stable')[:, :k]
    head = load_network(args.weights).local_context.eval()
    hit0 = np.take_along_axis(dist, top, 1)[:, 0] <= args.radius
    print(f'{len(top)} queries; descriptor R@1 {hit0.mean():.3f}')

    variants = {
        'base': dict(level=1, cap=512, d=3.0, sigma=3.0),
        'nosigma': dict(level=1, cap=512, d=3.0, sigma=0.0),
        'cap1024': dict(level=1, cap=1024, d=3.0, sigma=3.0),
        'l0cap1024': dict(level=0, cap=1024, d=3.0, sigma=3.0),
        'l0cap2048': dict(level=0, cap=2048, d=3.0, sigma=3.0),
        'd2': dict(level=1, cap=512, d=2.0, sigma=3.0),
        'd4': dict(level=1, cap=512, d=4.0, sigma=3.0),
        's2': dict(level=1, cap=512, d=3.0, sigma=2.0),
        'ref1': dict(level=1, cap=512, d=3.0, sigma=3.0, refine=3, ref=1),
        'ref1s2': dict(level=1, cap=512, d=3.0, sigma=2.0, refine=3, ref=1),
        'ref1inl': dict(level=1, cap=512, d=3.0, sigma=3.0, refine=3, ref=1, inlier=1.0),
        'ref0inl': dict(level=1, cap=512, d=3.0, sigma=3.0, refine=3, ref=0, inlier=0.75),
        'ref0inlonly': dict(level=1, cap=512, d=3.0, sigma=3.0, refine=3, ref=0, inlier=0.75,
                            inlier_only=True),
        'mutual': dict(level=1, cap=512, d=3.0, sigma=3.0, mutual=True),
        'ratio9': dict(level=1, cap=512, d=3.0, sigma=3.0, ratio=0.9),
        'ratio8': dict(level=1, cap=512, d=3.0, sigma=3.0, ratio=0.8),
        'mutual1024': dict(level=1, cap=1024, d=3.0, sigma=3.0, mutual=True),
    }
    for a in (0, 1, 2, 3, 4, 6, 8, 12, 16, 24):
        variants[f'a{a}'] = dict(level=1, cap=512, d=3.0, sigma=3.0, alpha=float(a))
        variants[f'a{a}s0'] = dict(level=1, cap=512, d=3.0, sigma=0.0, alpha=float(a))
        variants[f'a{a}c1024'] = dict(level=1, cap=1024, d=3.0, sigma=3.0, alpha=float(a))
    feats: dict = {}
    results = {'queries': len(top), 'descriptor': float(hit0.mean()), 'variants': {}}
    for name in args.variants.split(','):
        v = variants[name]
        key = (v['level'], v['cap'])
        if key not in feats:
            t0 = time.perf_counter()
            kps = l0 if v['level'] == 0 else l1
            with torch.no_grad():
                feats[key] = [keypoint_features(head, torch.from_numpy(kp),
                                                torch.from_numpy(c0), v['cap'])
                              for kp, c0 in zip(kps, l0)]
            print(f'  features level {key[0]} cap {key[1]}: '
                  f'{(time.perf_counter() - t0) * 1e3 / len(kps):.1f} ms per cloud')
        f = feats[key]
        ref = l0 if v.get('ref', 1) == 0 else l1
        ref = [torch.from_numpy(r[coordinate_subset(torch.from_numpy(r), 2048)])
               for r in ref]
        t0 = time.perf_counter()
        hits, picked = [], []
        with torch.no_grad():
            for qi in range(len(top)):
                q = (*f[n_db + qi], ref[n_db + qi])
                cands = [(*f[c], ref[c]) for c in top[qi]]
                s = variant_scores(q, cands, v, sim[qi, top[qi]]).numpy()
                best = top[qi][int(np.argmax(s))]
                picked.append(dist[qi, best])
                hits.append(dist[qi, best] <= args.radius)
        ms = (time.perf_counter() - t0) * 1e3 / len(top)
        hits, picked = np.array(hits), np.array(picked)
        results['variants'][name] = {'recall_at_1': float(hits.mean()), 'ms_per_query': ms,
                                     **v}
        print(f'{name:<12} R@1 {hits.mean():.3f}  gained {int((hits & ~hit0).sum()):3d} '
              f'lost {int((~hits & hit0).sum()):3d}  misses at 3-6 m '
              f'{int(((picked > 3) & (picked <= 6)).sum())}  {ms:.0f} ms/query  {v}')
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


def plot_exponents(jsons: list[str], labels: list[str], out: str) -> None:
    """R@1 against the retrieval prior's exponent (the a<e> variants) of each sweep JSON."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for path, label in zip(jsons, labels):
        res = json.loads(Path(path).read_text())
        pts = sorted((v['alpha'], v['recall_at_1']) for n, v in res['variants'].items()
                     if n.startswith('a') and 'alpha' in v and v['cap'] == 512
                     and v['sigma'] > 0)
        line, = ax.plot(*zip(*pts), 'o-', label=f"{label}: SGV ({res['queries']} queries)")
        ax.axhline(res['descriptor'], ls='--', color=line.get_color(), lw=1,
                   label=f'{label}: descriptor')
    ax.axvline(3.0, color='grey', lw=0.8)
    ax.set_xlabel('sgv.retrieval_exponent (score = fitness x cosine^e)')
    ax.set_ylabel('R@1 (3 m)')
    ax.legend(fontsize=7, loc='lower right')
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


if __name__ == '__main__':
    if len(sys.argv) > 1 and sys.argv[1] == 'plot':
        # plot OUT.png A.json:LABEL [B.json:LABEL ...]
        pairs = [a.rsplit(':', 1) for a in sys.argv[3:]]
        plot_exponents([p for p, _ in pairs], [lb for _, lb in pairs], sys.argv[2])
        sys.exit(0)
    sys.exit(main())
