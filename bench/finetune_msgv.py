"""MSGV-only fine-tune on a frozen backbone: learn to re-rank the retrieved top-k (CPU-cheap).

Every training and validation submap is encoded once (descriptor + MSGV's capped levels); each
step re-ranks one training query's descriptor top-k among the other sessions of its world with
class-balanced BCE (``train.msgv_finetune``). Validation = Recall@1 by descriptor and after MSGV
on held-out worlds (database = session 0, queries within --radius), every --eval-every steps;
the best MSGV is kept.

    .venv/bin/python bench/finetune_msgv.py weights/cpu-small.safetensors \\
        --train data/train/train --val data/train/val/mixed_200{0,1,2,3} \\
        --steps 3000 --out runs/msgv-finetune/cpu-small-msgv.safetensors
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
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--top-k', type=int, default=10)
    ap.add_argument('--positive-radius', type=float, default=3.0)
    ap.add_argument('--negative-radius', type=float, default=10.0)
    ap.add_argument('--lr', type=float, default=5e-4)
    ap.add_argument('--eval-every', type=int, default=250)
    ap.add_argument('--val-queries', type=int, default=400)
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
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.msgv_finetune import (
        cache_rerank_inputs,
        finetune_msgv,
        rerank_recall_at_1,
        retrieval_lists,
    )
    from hotfloc_core.train.validation import ValidationSplit

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    pre = Preprocessor.from_config(HotflocConfig().preprocess)
    net = load_network(args.weights).eval()
    train = SubmapSet.load(args.train, pre, args.cache)
    val = SubmapSet.load(args.val, pre, args.cache)
    split = ValidationSplit.make(val, args.radius, args.val_queries)
    report: dict = {k: v for k, v in vars(args).items() if k not in ('log', 'out')}
    t0 = time.perf_counter()
    train_cache = cache_rerank_inputs(net, train)
    val_cache = cache_rerank_inputs(net, val)
    lists = retrieval_lists(train_cache, train, args.top_k, args.positive_radius)
    report.update(cache_s=time.perf_counter() - t0, train_queries=len(lists),
                  val_queries=len(split.queries))

    def evaluate(msgv):
        return rerank_recall_at_1(msgv, val_cache, val, split.database, split.queries,
                                  args.top_k, args.radius)

    report['before'] = evaluate(net.msgv)
    print('before:', report['before'], flush=True)
    best = {'r1': report['before']['recall_at_1_msgv'], 'step': 0,
            'state': copy.deepcopy(net.msgv.state_dict())}

    def tracked(msgv):
        m = evaluate(msgv)
        print(m, flush=True)
        if m['recall_at_1_msgv'] > best['r1']:
            best.update(r1=m['recall_at_1_msgv'], state=copy.deepcopy(msgv.state_dict()))
        return m['recall_at_1_msgv']

    t0 = time.perf_counter()
    hist = finetune_msgv(net.msgv, train_cache, train, lists, args.steps, args.positive_radius,
                         args.negative_radius, args.lr, args.seed, args.eval_every, tracked)
    report['finetune_s'] = time.perf_counter() - t0
    evals = [(h['step'], h['eval']) for h in hist if 'eval' in h]
    best['step'] = next((s for s, r in evals if r == best['r1']), 0)
    net.msgv.load_state_dict(best['state'])
    report.update(after_recall_at_1_msgv=best['r1'], best_step=best['step'], evals=evals,
                  loss_first=float(np.mean([h['loss'] for h in hist[:100]])),
                  loss_last=float(np.mean([h['loss'] for h in hist[-100:]])))
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        args.log.write_text(json.dumps(hist))
    if args.out:
        save_derived(net, args.weights, args.out, 'msgv_finetune', {
            'script': 'bench/finetune_msgv.py', 'steps': args.steps, 'top_k': args.top_k,
            'lr': args.lr, 'seed': args.seed, 'best_step': best['step'],
            'before': report['before'], 'after_recall_at_1_msgv': best['r1']})
        report['out'] = str(args.out)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
