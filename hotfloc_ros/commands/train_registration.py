"""The registration head stage of `hotfloc train` (``train.registration.steps`` > 0).

Runs after the polar and local context stages (on their network) or on its own from
``train.registration.init_from``; head-only fine-tune on cached cross-session pairs
(hotfloc_core/model/registration_finetune.py); writes ``OUT/registration_final.safetensors``
(every other tensor and record of the start network kept, the stage's record added as
``registration_finetune`` metadata). The stage is minutes long and resumes per stage: with
``--resume`` a finished stage's file is loaded, an unfinished one starts again."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)

FINAL_NAME = 'registration_final.safetensors'
# Metadata of the start file that describes tensors this stage keeps unchanged.
KEPT_METADATA = ('stage', 'global_step', 'train_seed', 'val_metrics', 'polar_train',
                 'polar_fusion', 'local_context_train', 'inference_settings')


def with_new_head(net, reg_cfg, seed: int):
    """``net`` with a fresh registration head of ``reg_cfg``'s shape (torch seed ``seed``) and
    that shape in its model config, so the saved file describes the new head."""
    import dataclasses

    import torch

    from hotfloc_core.model.registration import RegistrationHead

    torch.manual_seed(seed)
    net.registration = RegistrationHead.from_config(reg_cfg, net.level_dims).to(net.device)
    net.model_cfg = dataclasses.replace(net.model_cfg, registration=reg_cfg)
    log.info('registration stage: a new head (hidden %d, blocks %s, %d correspondences)',
             reg_cfg.hidden_dim, '/'.join(reg_cfg.blocks), reg_cfg.num_correspondences)
    return net


def run_registration(cfg, out: Path, args: argparse.Namespace, net=None,
                     records_from: Path | None = None):
    """Fine-tune the head; returns (network, finished). ``net``: the previous stage's network,
    whose file ``records_from`` holds the records the export keeps (without ``net`` they and
    the network come from ``train.registration.init_from``)."""
    import torch

    from hotfloc_core.config_base import to_dict
    from hotfloc_core.errors import ConfigError
    from hotfloc_core.model.network import load_network, read_metadata, save_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.registration_stage import finetune_with_report

    rc = cfg.train.registration
    final = out / FINAL_NAME
    if args.resume and final.is_file():
        log.info('registration stage already finished: %s', final)
        return load_network(final), True
    if args.max_minutes is not None and args.max_minutes <= 0:
        return net, False
    torch.manual_seed(rc.seed)     # before a load, as bench/finetune_registration.py does
    torch.set_num_threads(cfg.train.num_threads)
    if net is None:
        if not rc.init_from:
            raise ConfigError('train.registration.init_from: a weights file is needed when no '
                              'earlier stage runs before the registration stage')
        records_from = Path(rc.init_from)
        net = load_network(rc.init_from)
    if rc.new_head:
        net = with_new_head(net, cfg.model.registration, rc.seed)
    source_meta = read_metadata(records_from) if records_from and records_from.is_file() else {}
    pre = Preprocessor.from_config(cfg.preprocess)
    paths = rc.data or cfg.train.data
    train = SubmapSet.load(paths, pre, cfg.train.cache_dir)
    val = SubmapSet.load(rc.val_data, pre, cfg.train.cache_dir) if rc.val_data else None
    record: dict = {'stage': 'hotfloc train (train.registration)', **to_dict(rc),
                    'data': list(paths)}
    record.update(finetune_with_report(net, train, val, pairs=rc.pairs, steps=rc.steps,
                                       lr=rc.lr, radius_m=rc.pair_radius_m,
                                       shift_m=rc.shift_m, seed=rc.seed,
                                       val_pairs=rc.val_pairs))
    meta = {k: v for k, v in source_meta.items() if k in KEPT_METADATA}
    meta['registration_finetune'] = json.dumps(record)
    save_network(net, final, meta)
    print(f"hotfloc train: registration stage {rc.steps} steps in {record['finetune_s']} s "
          f"({record['steps_per_s']} steps/s, {rc.pairs} pairs encoded in "
          f"{record['encode_s']} s); coarse / fine loss {record['loss_first_tenth']} -> "
          f"{record['loss_last_tenth']}")
    return net, True
