"""`hotfloc train CONFIG [--resume] [--out DIR]`: training from a YAML config.

Missing simulator worlds named by ``train.generate`` are written first (train/worlds.py), so one
command makes the data and trains. With ``train.polar.steps`` > 0 the polar descriptor stage
runs first (train/polar_trainer.py), then with ``train.local_context.steps`` > 0 the local
context stage (SpectralGV's keypoint features; commands/train_local_context.py), then with
``train.registration.steps`` > 0 the registration head stage (commands/train_registration.py);
then the two joint stages (stage 1 PR, stage 2 joint) run when they have epochs."""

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
    cfg = wild_places_data(load_config(args.config, overrides))
    _generate_worlds(cfg)
    out = Path(args.out or cfg.train.out_dir)
    net = None
    joint = cfg.train.stage1.epochs + cfg.train.stage2.epochs
    local = cfg.train.local_context.steps > 0
    reg = cfg.train.registration.steps > 0
    records = None      # the file of the last finished stage (its records are kept)
    if cfg.train.polar.steps > 0:
        net, done = _run_polar(cfg, out, args)
        if not done or (joint == 0 and not local and not reg):
            return _stage_end(args, out, 'polar', 'polar_final.safetensors', done)
        records = out / 'polar_final.safetensors'
    if local:
        from hotfloc_ros.commands.train_local_context import FINAL_NAME, run_local_context

        net, done = run_local_context(cfg, out, args, net, records_from=records)
        if not done or (joint == 0 and not reg):
            return _stage_end(args, out, 'local context', FINAL_NAME, done)
        records = out / FINAL_NAME
    if reg:
        from hotfloc_ros.commands import train_registration

        net, done = train_registration.run_registration(cfg, out, args, net,
                                                        records_from=records)
        if not done or joint == 0:
            return _stage_end(args, out, 'registration', train_registration.FINAL_NAME, done)
    trainer = Trainer(cfg, out, net=net)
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


def _stage_end(args: argparse.Namespace, out: Path, stage: str, final: str, done: bool) -> int:
    """Export ``OUT/final`` when the stage finished (and --export asks); report the run."""
    if args.export and done:
        dest = Path(args.export)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / final, dest)
        log.info('exported %s -> %s', out / final, dest)
    print(f'hotfloc train: run folder {out} ({stage} stage '
          f'{"finished" if done else "stopped, resume with --resume"})')
    return 0


def _generate_worlds(cfg) -> None:
    """Write the simulator worlds ``train.generate`` asks for that are missing (progress bar)."""
    from hotfloc_core.train.worlds import planned_worlds, write_worlds

    planned = planned_worlds(cfg.train)
    if not planned:
        return
    gen = cfg.train.generate
    made = write_worlds(planned, gen.sessions, gen.submaps)
    print(f'hotfloc train: {len(planned)} simulator worlds planned by train.generate, '
          f'{len(made)} written now, {len(planned) - len(made)} already there')


def wild_places_data(cfg):
    """cfg with each (CS-)Wild-Places path of train.data replaced by folder datasets of its
    published training split and each of train.val_data by its test-region submaps
    (hotfloc_core/io/wild_places.py, written under train.cache_dir)."""
    import dataclasses

    from hotfloc_core.io import wild_places

    done: dict[tuple[str, str], list[str]] = {}

    def convert(paths: list[str], split: str) -> list[str]:
        out = []
        for p in paths:
            if (p, split) not in done:
                if not wild_places.is_wild_places(p):
                    done[p, split] = [p]
                else:
                    done[p, split] = wild_places.write_training_folders(
                        p, cfg.train.cache_dir, split)
                    print(f'hotfloc train: {p}: {wild_places.open_layout(p).describe()}, '
                          f'{split} split -> {", ".join(done[p, split])}')
            out += done[p, split]
        return out

    t = cfg.train
    data, val = convert(t.data, 'train'), convert(t.val_data, 'test')
    fusion = convert(t.polar.fusion_data, 'test')
    if (data, val, fusion) == (list(t.data), list(t.val_data), list(t.polar.fusion_data)):
        return cfg
    polar = dataclasses.replace(t.polar, fusion_data=fusion)
    return dataclasses.replace(cfg, train=dataclasses.replace(t, data=data, val_data=val,
                                                              polar=polar))


def _run_polar(cfg, out: Path, args: argparse.Namespace):
    """The polar descriptor stage; returns (network, finished)."""
    import torch

    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.polar_data import BevSet
    from hotfloc_core.train.polar_trainer import PolarTrainer

    if not cfg.train.data:
        from hotfloc_core.errors import ConfigError
        raise ConfigError('train.data: no training data paths given')
    net = polar_start_network(cfg)
    pre = Preprocessor.from_config(cfg.preprocess)
    torch.set_num_threads(cfg.train.num_threads)
    pc = cfg.train.polar
    train = BevSet.load(cfg.train.data, pre, cfg.model.polar, cfg.train.cache_dir,
                        aerial=pc.cross_source_prob > 0)
    val = BevSet.load(cfg.train.val_data, pre, cfg.model.polar, cfg.train.cache_dir) \
        if cfg.train.val_data else None
    cross_val = BevSet.load(pc.cross_val_data, pre, cfg.model.polar, cfg.train.cache_dir,
                            aerial=True) if pc.cross_val_data else None
    fusion = None
    if cfg.train.polar.fusion_data:
        from hotfloc_core.train.datasets import SubmapSet
        fusion = SubmapSet.load(cfg.train.polar.fusion_data, pre, cfg.train.cache_dir)
    trainer = PolarTrainer(cfg, out, net, train, val, fusion, cross_val)
    if args.resume:
        trainer.resume()
    # finished = every step taken and polar_final exported; at the last step without it
    # (interrupted before the fusion fit and export, or the file removed to refit the fusion)
    # fit runs no step, only those two
    final = out / 'polar_final.safetensors'
    if trainer.step >= cfg.train.polar.steps and final.is_file():
        return trainer.net, True
    if args.max_minutes is None or args.max_minutes > 0:
        stop = {'now': False}
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.update(now=True))
        trainer.fit(args.max_minutes, stop=lambda: stop['now'])
    return trainer.net, trainer.step >= cfg.train.polar.steps and final.is_file()


def polar_start_network(cfg):
    """The network the polar stage starts from: ``train.polar.init_from``'s model (config and
    tensors) with ``model.polar`` from ``cfg`` and the polar branch freshly initialised from
    ``train.seed`` (or init_from's with ``train.polar.init_polar``), or a fresh ``cfg.model``
    network when init_from is empty."""
    import dataclasses

    import torch

    from hotfloc_core.model.network import HOTFLoc, load_network
    from hotfloc_core.train.checkpoint import load_matching_state

    torch.manual_seed(cfg.train.seed)
    init = cfg.train.polar.init_from
    if not init:
        return HOTFLoc.from_config(cfg.model)
    source = load_network(init)
    model_cfg = dataclasses.replace(source.model_cfg, polar=cfg.model.polar)
    torch.manual_seed(cfg.train.seed)   # the same draw whatever the init file's own model
    net = HOTFLoc.from_config(model_cfg)
    keep_polar = cfg.train.polar.init_polar
    if keep_polar and source.polar is None:
        from hotfloc_core.errors import ConfigError
        raise ConfigError(f'train.polar.init_polar: {init} has no polar branch to start from')
    state = {k: v for k, v in source.state_dict().items()
             if keep_polar or not k.startswith('polar.')}
    load_matching_state(net, state, init)
    return net
