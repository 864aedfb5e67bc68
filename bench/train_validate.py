"""Score a weights file with the trainer's validation protocol on held-out worlds.

Database = session 0 of each world, queries = later sessions within --radius of a database
submap; prints Recall@1/@5 by descriptor, Recall@1 after MSGV re-ranking of the top-k,
registration success on re-ranked true matches and on ground-truth nearest pairs (JSON).

    .venv/bin/python bench/train_validate.py weights/cpu-small.safetensors \
        data/train/val/mixed_2000 data/train/val/mixed_2001 --queries 60
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('data', nargs='+', help='simulator runs / folder datasets')
    ap.add_argument('--queries', type=int, default=60)
    ap.add_argument('--registrations', type=int, default=30)
    ap.add_argument('--top-k', type=int, default=10)
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--cache', default='cache/train')
    args = ap.parse_args(argv)

    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.validation import ValidationSplit, validate

    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    net = load_network(args.weights)
    data = SubmapSet.load(args.data, Preprocessor.from_config(cfg.preprocess), args.cache)
    split = ValidationSplit.make(data, args.radius, args.queries)
    t0 = time.perf_counter()
    m = validate(net, data, split, 'cpu', args.top_k, args.radius, args.registrations,
                 cfg.eval.success_rte_m, cfg.eval.success_rre_deg)
    m.update(seconds=time.perf_counter() - t0, database=len(split.database),
             weights=args.weights, data=args.data)
    print(json.dumps(m, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
