"""`hotfloc train CONFIG [--resume] [--out DIR]`: two-stage training from a YAML config."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('config', help='YAML config (e.g. config/train_cpu_small.yaml)')
    parser.add_argument('--out', default=None, help='run folder (default: train.out_dir)')
    parser.add_argument('--resume', action='store_true',
                        help='continue from OUT/checkpoint.safetensors if it exists')
    parser.add_argument('--max-minutes', type=float, default=None,
                        help='stop (with a checkpoint) after this much wall time; 0 = no steps')
    parser.add_argument('--export', default=None, metavar='WEIGHTS',
                        help='copy the best network to this path at the end '
                             '(e.g. weights/cpu-small.safetensors)')
    parser.add_argument('--device', default=None, help='override train.device (cpu, cuda:0)')
    parser.add_argument('--init-from', default=None, metavar='CHECKPOINT',
                        help='start from the weights of a training checkpoint (fresh optimiser)')
    parser.add_argument('--start-stage', type=int, choices=(1, 2), default=2,
                        help='stage to begin at with --init-from (default 2)')


def run(args: argparse.Namespace) -> int:
    # Spinning OpenMP workers make each step ~10x slower when another process holds a core
    # (measured here: 48 s -> 5 s per step); must be set before torch starts its thread pool.
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    from hotfloc_core.config import load_config
    from hotfloc_core.train.trainer import Trainer

    overrides = {'train': {'device': args.device}} if args.device else None
    cfg = load_config(args.config, overrides)
    out = Path(args.out or cfg.train.out_dir)
    trainer = Trainer(cfg, out)
    if args.resume and trainer.checkpoint_path.is_file():
        trainer.resume()
    elif args.init_from:
        trainer.start_from(args.init_from, args.start_stage)
    if args.max_minutes is None or args.max_minutes > 0:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: trainer.request_stop())
        trainer.fit(args.max_minutes)
    if args.export:
        best = trainer.best_export()
        dest = Path(args.export)
        dest.parent.mkdir(parents=True, exist_ok=True)
        if best is None:
            trainer.export(dest)
        else:
            shutil.copyfile(best, dest)
        log.info('exported %s -> %s', best or 'current network', dest)
    print(f'hotfloc train: run folder {out} (stage {trainer.progress.stage}, '
          f'global step {trainer.progress.global_step})')
    return 0
