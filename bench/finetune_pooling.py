"""Pooling-only place-recognition fine-tune on a frozen backbone, large batches (CPU-cheap).

Caches the pooled levels of every training submap (copy 0 as stored plus --copies - 1
augmented copies: yaw +-180 deg, shift, occlusion, removal, jitter), then trains the pyramid
pooling head with Truncated Smooth-AP over --batch-pairs positive pairs per step
(``train.pooling_finetune``). Recall@1 (3 m, cross-session) of the validation worlds is measured
on cached features every --eval-every steps; the best head is kept.

    .venv/bin/python bench/finetune_pooling.py weights/cpu-small.safetensors \\
        --train data/train/train --val data/train/val/mixed_200{0,1,2,3} \\
        --copies 2 --steps 2000 --out runs/pool-finetune/cpu-small-pool.safetensors
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('--train', nargs='+', required=True)
    ap.add_argument('--val', nargs='+', required=True)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--copies', type=int, default=2)
    ap.add_argument('--steps', type=int, default=2000)
    ap.add_argument('--batch-pairs', type=int, default=64)
    ap.add_argument('--positive-radius', type=float, default=5.0)
    ap.add_argument('--negative-radius', type=float, default=10.0)
    ap.add_argument('--hard-negatives', action='store_true')
    ap.add_argument('--lr', type=float, default=5e-4)
    ap.add_argument('--tau', type=float, default=0.01)
    ap.add_argument('--fresh-head', action='store_true',
                    help='re-initialise the pooling head instead of fine-tuning it')
    ap.add_argument('--eval-every', type=int, default=100)
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--log', type=Path, default=None, help='write the per-step history (JSON)')
    ap.add_argument('--out', type=Path, default=None, help='write the fine-tuned weights here')
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import load_network, save_derived
    from hotfloc_core.model.pooling import PyramidAttnPool
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.augmentation import Augmenter
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.pooling_finetune import (
        cache_pooled_levels,
        finetune_pooling,
        recall_at_1,
    )
    from hotfloc_core.train.validation import ValidationSplit

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    pre = Preprocessor.from_config(cfg.preprocess)
    net = load_network(args.weights).eval()
    train = SubmapSet.load(args.train, pre, args.cache)
    val = SubmapSet.load(args.val, pre, args.cache)
    split = ValidationSplit.make(val, args.radius, 10 ** 9)
    report: dict = {k: v for k, v in vars(args).items() if k not in ('log', 'out')}
    report.update(train_entries=len(train), val_queries=len(split.queries),
                  val_database=len(split.database))
    t0 = time.perf_counter()
    aug = Augmenter.from_config(cfg.train.augment)
    train_cache = cache_pooled_levels(net, train, np.arange(len(train)), args.copies, aug,
                                      args.seed)
    val_cache = cache_pooled_levels(net, val, np.concatenate([split.database, split.queries]))
    report['cache_s'] = time.perf_counter() - t0

    def evaluate(pooling):
        return recall_at_1(pooling, val_cache, val, split.database, split.queries, args.radius)

    report['recall_at_1_before'] = evaluate(net.pooling)
    print('before: R@1', report['recall_at_1_before'], flush=True)
    if args.fresh_head:
        net.pooling = PyramidAttnPool.from_config(net.model_cfg.pooling, net.level_dims)
    best = {'eval': evaluate(net.pooling), 'step': 0, 'state': copy.deepcopy(
        net.pooling.state_dict())}

    def tracked(pooling):
        r = evaluate(pooling)
        print(f'R@1 {r:.3f}', flush=True)
        if r > best['eval']:
            best.update(eval=r, state=copy.deepcopy(pooling.state_dict()))
        return r

    t0 = time.perf_counter()
    hist = finetune_pooling(net.pooling, train_cache, train, args.steps, args.batch_pairs,
                            args.positive_radius, args.negative_radius, args.lr, args.tau,
                            args.hard_negatives, args.seed, args.eval_every, tracked)
    report['finetune_s'] = time.perf_counter() - t0
    evals = [(h['step'], h['eval']) for h in hist if 'eval' in h]
    for s, r in evals:
        if r == best['eval']:
            best['step'] = s
            break
    net.pooling.load_state_dict(best['state'])
    report.update(recall_at_1_after=best['eval'], best_step=best['step'], evals=evals,
                  loss_first=float(np.mean([h['loss'] for h in hist[:20]])),
                  loss_last=float(np.mean([h['loss'] for h in hist[-20:]])))
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        args.log.write_text(json.dumps(hist))
    if args.out:
        save_derived(net, args.weights, args.out, 'pooling_finetune', {
            'script': 'bench/finetune_pooling.py', **{k: report[k] for k in (
                'steps', 'batch_pairs', 'copies', 'lr', 'seed', 'best_step',
                'recall_at_1_before', 'recall_at_1_after')}})
        report['out'] = str(args.out)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
