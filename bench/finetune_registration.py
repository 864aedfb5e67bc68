"""Head-only fine-tune of the registration head on the training worlds (frozen backbone).

Pairs = submaps of different sessions of one training world within --radius metres; each
pair's query is turned by a random yaw and shifted (the transform is folded into the ground
truth), encoded once by the frozen backbone and cached; the head then trains for --steps
Adam steps (``registration_finetune.finetune_registration_head``, ~0.2-0.5 CPU s per step).
Before and after, registration success (RTE < 2 m, RRE < 5 deg) is measured on validation
worlds against each query's ground-truth nearest database submap (the trainer's protocol).

    .venv/bin/python bench/finetune_registration.py weights/cpu-small.safetensors \\
        --train data/train/train --val data/train/val/mixed_2000 data/train/val/mixed_2001 \\
        --pairs 400 --steps 3000 --out runs/reg_finetune.safetensors
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def make_pairs(data, n: int, radius_m: float, seed: int, shift_m: float):
    """n (query points, cand points, T_cand_query) with a random yaw / shift on the query."""
    import numpy as np

    from hotfloc_core.geometry import invert, make_transform, rotation_z

    rng = np.random.default_rng(seed)
    near = data.neighbours(radius_m)
    anchors = [i for i in range(len(data))
               if any(data.session[j] != data.session[i] for j in near[i])]
    out = []
    for a in rng.choice(anchors, size=n, replace=len(anchors) < n):
        others = [j for j in near[a] if data.session[j] != data.session[a]]
        c = int(rng.choice(others))
        T_aug = make_transform(rotation_z(rng.uniform(-np.pi, np.pi)),
                               [*rng.uniform(-shift_m, shift_m, 2), 0.0])
        q = (data.points[a] @ T_aug[:3, :3].T + T_aug[:3, 3]).astype(np.float32)
        out.append((q, data.points[c], data.T_cand_query(c, int(a)) @ invert(T_aug)))
    return out


def gt_pair_success(net, data, max_pairs: int, radius_m: float) -> dict[str, float]:
    from hotfloc_core.train.validation import ValidationSplit, validate

    split = ValidationSplit.make(data, radius_m, max_pairs)
    m = validate(net, data, split, 'cpu', 10, radius_m, max_pairs)
    return {k: m[k] for k in ('reg_success_gt_pairs', 'rte_m_gt_pairs', 'rre_deg_gt_pairs',
                              'recall_at_1')}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('--train', nargs='+', required=True)
    ap.add_argument('--val', nargs='+', required=True)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--pairs', type=int, default=400)
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--lr', type=float, default=1e-3)
    ap.add_argument('--radius', type=float, default=4.0)
    ap.add_argument('--shift', type=float, default=3.0)
    ap.add_argument('--val-pairs', type=int, default=40)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--out', type=Path, default=None, help='write the fine-tuned weights here')
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import load_network, save_derived
    from hotfloc_core.model.registration_finetune import cache_pairs, finetune_registration_head
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    pre = Preprocessor.from_config(HotflocConfig().preprocess)
    net = load_network(args.weights).eval()
    train = SubmapSet.load(args.train, pre, args.cache)
    val = SubmapSet.load(args.val, pre, args.cache)
    report: dict = {'weights': args.weights, 'pairs': args.pairs, 'steps': args.steps,
                    'lr': args.lr, 'seed': args.seed}
    report['before'] = gt_pair_success(net, val, args.val_pairs, 3.0)
    print('before:', json.dumps(report['before']), flush=True)
    t0 = time.perf_counter()
    with torch.no_grad():       # not inference_mode: the cached levels feed autograd
        cached = cache_pairs(net, make_pairs(train, args.pairs, args.radius, args.seed,
                                             args.shift))
    report['encode_s'] = time.perf_counter() - t0
    t0 = time.perf_counter()
    hist = finetune_registration_head(net.registration, cached, args.steps, lr=args.lr,
                                      seed=args.seed)
    report['finetune_s'] = time.perf_counter() - t0
    h = np.asarray(hist)
    k = max(1, len(h) // 10)
    report['loss_first_tenth'] = h[:k].mean(0).tolist()
    report['loss_last_tenth'] = h[-k:].mean(0).tolist()
    net.eval()
    report['after'] = gt_pair_success(net, val, args.val_pairs, 3.0)
    print('after:', json.dumps(report['after']), flush=True)
    if args.out:
        save_derived(net, args.weights, args.out, 'registration_finetune', {
            'script': 'bench/finetune_registration.py', 'steps': args.steps,
            'pairs': args.pairs, 'lr': args.lr, 'seed': args.seed, 'after': report['after']})
        report['out'] = str(args.out)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
