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

`hotfloc train` runs the same fine-tune as its registration stage (``train.registration``,
config/train_registration.yaml: the shipped head's recipe).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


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

    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import load_network, save_derived
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.registration_stage import finetune_with_report

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    pre = Preprocessor.from_config(HotflocConfig().preprocess)
    net = load_network(args.weights).eval()
    train = SubmapSet.load(args.train, pre, args.cache)
    val = SubmapSet.load(args.val, pre, args.cache)
    report: dict = {'weights': args.weights, 'pairs': args.pairs, 'steps': args.steps,
                    'lr': args.lr, 'seed': args.seed}
    report.update(finetune_with_report(net, train, val, pairs=args.pairs, steps=args.steps,
                                       lr=args.lr, radius_m=args.radius, shift_m=args.shift,
                                       seed=args.seed, val_pairs=args.val_pairs))
    print('before:', json.dumps(report['before']), 'after:', json.dumps(report['after']),
          flush=True)
    if args.out:
        save_derived(net, args.weights, args.out, 'registration_finetune', {
            'script': 'bench/finetune_registration.py', 'steps': args.steps,
            'pairs': args.pairs, 'lr': args.lr, 'seed': args.seed, 'after': report['after']})
        report['out'] = str(args.out)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
