"""The local context stage of `hotfloc train` (``train.local_context.steps`` > 0).

Runs after the polar stage (on its network) or on its own from ``train.local_context.init_from``;
writes ``OUT/local_context_final.safetensors`` (inference format: every other tensor and record
of the start network kept, the head's training record added as metadata)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
from pathlib import Path

log = logging.getLogger(__name__)

FINAL_NAME = 'local_context_final.safetensors'
# Metadata of the start file that describes tensors this stage keeps unchanged.
KEPT_METADATA = ('stage', 'global_step', 'train_seed', 'val_metrics', 'polar_train',
                 'polar_fusion', 'registration_finetune', 'inference_settings')


def start_network(cfg, net=None):
    """``net`` (the polar stage's) or ``train.local_context.init_from``'s network, with
    ``model.local_context`` from ``cfg`` and the head freshly drawn from ``train.seed``."""
    import torch

    from hotfloc_core.errors import ConfigError
    from hotfloc_core.model.local_context import LocalContext
    from hotfloc_core.model.network import load_network

    if not cfg.model.local_context.enabled:
        raise ConfigError('train.local_context.steps > 0 needs model.local_context.enabled')
    if net is None:
        if not cfg.train.local_context.init_from:
            raise ConfigError('train.local_context.init_from: a weights file is needed when no '
                              'polar stage runs before the local context stage')
        net = load_network(cfg.train.local_context.init_from)
    torch.manual_seed(cfg.train.seed)
    net.model_cfg = dataclasses.replace(net.model_cfg, local_context=cfg.model.local_context)
    net.local_context = LocalContext.from_config(cfg.model.local_context).to(net.device)
    return net


def validation_set(cfg, net, pre):
    """(KeypointSet, top-k lists (Q, k) of entry ids, query entry ids (Q,), hit (Q, k)) of the
    descriptor on ``train.val_data`` (session 0 pooled = database), or None without val_data."""
    import numpy as np

    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.local_context_trainer import KeypointSet
    from hotfloc_core.train.validation import ValidationSplit, encode_all

    if not cfg.train.val_data:
        return None
    lc = cfg.train.local_context
    data = SubmapSet.load(cfg.train.val_data, pre, cfg.train.cache_dir)
    split = ValidationSplit.make(data, cfg.train.val_radius_m, 10 ** 9)
    everything = np.arange(len(data))
    desc, levels = encode_all(net, data, everything, 'cpu', desc='val encode')
    desc = desc.numpy()
    sim = desc[split.queries] @ desc[split.database].T
    k = min(lc.val_top_k, len(split.database))
    lists = split.database[np.argsort(-sim, axis=1, kind='stable')[:, :k]]
    hit = data.distance(split.queries[:, None], lists) <= cfg.train.val_radius_m
    keys = KeypointSet.from_levels(levels, net.local_context, cfg.sgv.level, cfg.sgv.max_points,
                                   data.poses, data.world, data.session)
    return keys, lists, split.queries, hit


def run_local_context(cfg, out: Path, args: argparse.Namespace, net=None,
                      records_from: Path | None = None):
    """Train the head; returns (network, finished). ``net``: the previous stage's network,
    whose file ``records_from`` holds the training records the export keeps (without ``net``
    they come from ``train.local_context.init_from``)."""
    import torch

    from hotfloc_core.config_base import to_dict
    from hotfloc_core.model.network import read_metadata, save_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.local_context_trainer import KeypointSet, LocalContextTrainer

    lc = cfg.train.local_context
    records = records_from if net is not None else (lc.init_from or None)
    source_meta = read_metadata(records) if records else {}
    net = start_network(cfg, net)
    torch.set_num_threads(cfg.train.num_threads)
    pre = Preprocessor.from_config(cfg.preprocess)
    paths = lc.data or cfg.train.data
    data = SubmapSet.load(paths, pre, cfg.train.cache_dir)
    train = KeypointSet.cached(data, net.backbone, net.local_context, cfg.sgv.level,
                               cfg.sgv.max_points, cfg.train.cache_dir)
    del data
    val = validation_set(cfg, net, pre)
    trainer = LocalContextTrainer(lc, out, net, train, cfg.train.seed,
                                  cfg.train.checkpoint_every_s, val,
                                  cfg.sgv.local_context_d_thresh_m, cfg.sgv.offset_sigma_m)
    if args.max_minutes is None or args.max_minutes > 0:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: trainer.request_stop())
        trainer.run(args.resume, args.max_minutes)
    done = trainer.step >= lc.steps
    if done:
        meta = {k: v for k, v in source_meta.items() if k in KEPT_METADATA}
        meta['local_context_train'] = json.dumps({
            **to_dict(lc), 'data': list(paths), 'seed': cfg.train.seed,
            'elapsed_s': round(trainer.elapsed_s, 1), 'val': trainer.last_val})
        save_network(net, out / FINAL_NAME, meta)
        log.info('local context stage done: %s', trainer.last_val)
    return net, done
