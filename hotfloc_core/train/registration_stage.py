"""The registration head fine-tune as one step (``hotfloc train``'s registration stage and
bench/finetune_registration.py): ground-truth pair registration before, cached random
cross-session pairs encoded once by the frozen backbone, head-only Adam steps, and after."""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from hotfloc_core.model.registration_finetune import (
    cache_pairs,
    finetune_registration_head,
    random_pairs,
)
from hotfloc_core.train.datasets import SubmapSet
from hotfloc_core.train.validation import gt_pair_registration

log = logging.getLogger(__name__)


def finetune_with_report(net, train: SubmapSet, val: SubmapSet | None, *, pairs: int,
                         steps: int, lr: float, radius_m: float, shift_m: float, seed: int,
                         val_pairs: int) -> dict:
    """Fine-tune ``net.registration`` in place (left in eval mode); returns the record:
    ``before`` / ``after`` (``gt_pair_registration`` on ``val``, absent without it),
    ``encode_s``, ``finetune_s``, ``steps_per_s`` and the mean (coarse, fine) loss of the
    first and last tenth of the steps. The caller seeds torch first (pair losses draw from
    it)."""
    record: dict = {}
    net.eval()
    if val is not None:
        record['before'] = gt_pair_registration(net, val, val_pairs)
        log.info('registration fine-tune, before: %s', record['before'])
    t0 = time.perf_counter()
    with torch.no_grad():       # not inference_mode: the cached levels feed autograd
        cached = cache_pairs(net, random_pairs(train, pairs, radius_m, seed, shift_m))
    record['encode_s'] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    hist = finetune_registration_head(net.registration, cached, steps, lr=lr, seed=seed)
    record['finetune_s'] = round(time.perf_counter() - t0, 1)
    record['steps_per_s'] = round(steps / max(record['finetune_s'], 1e-9), 2)
    h = np.asarray(hist)
    k = max(1, len(h) // 10)
    record['loss_first_tenth'] = h[:k].mean(0).tolist()
    record['loss_last_tenth'] = h[-k:].mean(0).tolist()
    net.eval()
    if val is not None:
        record['after'] = gt_pair_registration(net, val, val_pairs)
        log.info('registration fine-tune, after: %s', record['after'])
    return record
