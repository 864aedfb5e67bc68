"""`hotfloc reproduce wild-places|cs-wild-places ROOT`: the paper's benchmark tables.

Rebuilds the published evaluation splits from the poses, builds a map per database sequence,
evaluates every database/query pair with the same code as `hotfloc evaluate` and prints the
results in the paper's table layout beside the paper's HOTFLoc++ numbers
(docs/wild_places.md)."""

from __future__ import annotations

import argparse
import json
import logging

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('dataset', choices=('wild-places', 'cs-wild-places'), help='benchmark')
    p.add_argument('root', help='dataset root as distributed (Wild-Places: the folder holding '
                                'Venman/ and Karawatha/; CS-Wild-Places: the folder holding '
                                'Karawatha/ Venman/ QCAT/ Samford/), or one environment')
    p.add_argument('-o', '--out', default='reproduce_out', metavar='DIR',
                   help='maps, per-pair evaluate JSON and summary.json (default reproduce_out)')
    p.add_argument('--weights', default=None, help='weights file (default: shipped weights)')
    p.add_argument('--config', default=None, help='YAML config (default: config/default.yaml)')
    p.add_argument('--device', default=None, help='torch device (default: runtime.device)')
    p.add_argument('--reranker', action='append', default=None,
                   choices=('none', 'sgv', 'msgv', 'polar'),
                   help='re-rankers to run (repeatable; default none, sgv, msgv)')
    p.add_argument('--env', action='append', default=None,
                   help='only this environment / split (repeatable), e.g. Venman')
    p.add_argument('--every', type=int, default=1, metavar='N',
                   help='every N-th query only (a quick look, not the protocol)')
    p.add_argument('--limit', type=int, default=None, help='at most this many queries a pair')
    p.add_argument('--rebuild', action='store_true', help='rebuild maps that already exist')
    p.add_argument('--no-progress', action='store_true', help='no progress bars')


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    from pathlib import Path

    import torch

    from hotfloc_core.config import load_config
    from hotfloc_core.eval.report import write_json
    from hotfloc_core.eval.reproduce import run_protocol, tables

    cfg = load_config(args.config)
    device = args.device or cfg.runtime.device
    if str(device) == 'cpu':
        torch.set_num_threads(cfg.runtime.num_threads)
    summary = run_protocol(args.root, args.dataset, args.out, cfg, weights=args.weights,
                           device=device,
                           rerankers=tuple(args.reranker or ('none', 'sgv', 'msgv')),
                           every=args.every, limit=args.limit, envs=args.env,
                           rebuild=args.rebuild, progress=not args.no_progress)
    path = write_json(summary, Path(args.out) / 'summary.json')
    title = {'wild-places': 'Wild-Places inter-sequence protocol (tab:wp_results)',
             'cs-wild-places': 'CS-Wild-Places baseline / unseen sets '
                               '(tab:cswp_baseline_results, tab:cswp_unseen_results)'}
    print(f'## {title[args.dataset]}')
    if args.every != 1 or args.limit:
        print(f'(subsampled: every {args.every}, limit {args.limit}: not the full protocol)')
    print()
    print(tables(summary))
    print('evaluate JSON of each pair:')
    print(json.dumps({f"{p['env']}/{p['database']}__{p['query']}": p['json']
                      for p in summary['pairs']}, indent=2))
    print(f'summary: {path}')
    return 0
