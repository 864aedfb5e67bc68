"""MSGV-only training on a frozen backbone: re-rank the retrieved top-k of training queries.

The joint trainer gives MSGV a few hard triplets per multi-second step and its BCE stayed at
~ln 2. Here every submap is encoded once: its global descriptor and, per MSGV level, the capped
octant subset MSGV would use anyway (``coordinate_subset``; identical fitness). A step takes one
query, its descriptor top-k among the other sessions of its world (what the localiser re-ranks),
labels candidates within ``positive_radius_m`` 1 and beyond ``negative_radius_m`` 0 (others
ignored) and applies class-balanced BCE to MSGV's logits; only MSGV's parameters learn.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from hotfloc_core.rerank.spectral import coordinate_subset
from hotfloc_core.train.datasets import SubmapSet
from hotfloc_core.train.head_loop import step_and_record
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)


@dataclass
class RerankCache:
    """desc (E, D) float32 unit descriptors; levels[e] = the MSGV levels of entry e, capped."""

    desc: torch.Tensor
    levels: list[list[LevelFeatures]]


def _capped(lv: LevelFeatures, cap: int) -> LevelFeatures:
    keep = coordinate_subset(lv.xyz, cap)
    n = int(keep.shape[0])
    no_parent = torch.full((n,), -1, dtype=torch.int64)
    return LevelFeatures(lv.xyz[keep].clone(), lv.feats[keep].to(torch.float16).clone(),
                         no_parent, torch.zeros(n, dtype=torch.int64))


@torch.no_grad()
def cache_rerank_inputs(net, data: SubmapSet, batch_size: int = 8,
                        progress: bool = True) -> RerankCache:
    """Encode every entry once: descriptors + capped MSGV levels (feats float16)."""
    msgv = net.msgv
    net.eval()
    descs, levels = [], []
    bar = tqdm(range(0, len(data), batch_size), desc='cache MSGV levels', disable=not progress,
               leave=False)
    for s in bar:
        enc = net.encode([torch.as_tensor(p, dtype=torch.float32)
                          for p in data.points[s:s + batch_size]])
        descs.append(enc.global_desc.float())
        for b in range(enc.batch_size):
            levels.append([_capped(lv, msgv.max_points_per_level)
                           for lv in enc.cloud(b)[:msgv.num_levels]])
    return RerankCache(torch.cat(descs), levels)


def float_levels(levels: list[LevelFeatures]) -> list[LevelFeatures]:
    return [LevelFeatures(lv.xyz, lv.feats.float(), lv.parent, lv.batch) for lv in levels]


def retrieval_lists(cache: RerankCache, data: SubmapSet, top_k: int,
                    positive_radius_m: float) -> list[tuple[int, np.ndarray]]:
    """(query, top-k candidate entries) for every entry that has a positive in another session
    of its world; candidates = descriptor nearest among that world's other sessions."""
    out = []
    for w in np.unique(data.world):
        idx = np.flatnonzero(data.world == w)
        d = torch.cdist(cache.desc[idx], cache.desc[idx]).numpy()
        same = data.session[idx][:, None] == data.session[idx][None, :]
        d[same] = np.inf
        true_d = data.distance(idx[:, None], idx[None, :])
        for a in range(len(idx)):
            if not ((true_d[a] <= positive_radius_m) & ~same[a]).any():
                continue
            k = min(top_k, int(np.isfinite(d[a]).sum()))
            out.append((int(idx[a]), idx[np.argsort(d[a], kind='stable')[:k]]))
    return out


def finetune_msgv(msgv, cache: RerankCache, data: SubmapSet, lists, steps: int,
                  positive_radius_m: float = 3.0, negative_radius_m: float = 10.0,
                  lr: float = 5e-4, seed: int = 0, eval_every: int = 0, eval_fn=None,
                  progress: bool = True) -> list[dict]:
    """Adam on MSGV's parameters; one query's labelled top-k per step (class-balanced BCE).

    Queries whose list has no labelled positive and negative are skipped (no step). Returns one
    record per taken step (step, loss, eval where measured). MSGV is left in eval mode.
    """
    rng = np.random.default_rng(seed)
    usable = []
    for q, cands in lists:
        d = data.distance(np.full(len(cands), q), cands)
        pos, neg = d <= positive_radius_m, d > negative_radius_m
        if pos.any() and neg.any():
            usable.append((q, cands[pos | neg], pos[pos | neg]))
    if not usable:
        raise ValueError('finetune_msgv: no query has both a positive and a negative in its '
                         'top-k')
    opt = torch.optim.Adam(msgv.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    history: list[dict] = []
    bar = tqdm(range(steps), desc='MSGV fine-tune', disable=not progress, leave=False)
    for step in bar:
        msgv.train()
        q, cands, label = usable[int(rng.integers(len(usable)))]
        logits = msgv.logits(float_levels(cache.levels[q]),
                             [float_levels(cache.levels[c]) for c in cands])
        target = torch.as_tensor(label, dtype=torch.float32)
        n_pos = float(target.sum())
        weight = torch.where(target > 0, 0.5 / n_pos, 0.5 / (len(target) - n_pos))
        loss = F.binary_cross_entropy_with_logits(logits, target, weight=weight,
                                                  reduction='sum')
        rec = step_and_record(opt, sched, loss, step, msgv, eval_fn, eval_every)
        history.append(rec)
        if progress and step % 25 == 0:
            bar.set_postfix(loss=f'{rec["loss"]:.3f}')
    msgv.eval()
    return history


@torch.no_grad()
def rerank_recall_at_1(msgv, cache: RerankCache, data: SubmapSet, database: np.ndarray,
                       queries: np.ndarray, top_k: int, radius_m: float) -> dict[str, float]:
    """Recall@1 by descriptor and after MSGV re-ranking of the top-k (cached inputs)."""
    d = torch.cdist(cache.desc[queries], cache.desc[database])
    top = d.topk(min(top_k, len(database)), largest=False).indices.numpy()
    best = top[:, 0].copy()
    for i, q in enumerate(queries):
        fit = msgv(float_levels(cache.levels[q]),
                   [float_levels(cache.levels[database[c]]) for c in top[i]])
        best[i] = top[i, int(torch.argmax(fit))]
    r1 = data.distance(queries, database[top[:, 0]]) <= radius_m
    r1_msgv = data.distance(queries, database[best]) <= radius_m
    return {'recall_at_1': float(r1.mean()), 'recall_at_1_msgv': float(r1_msgv.mean())}
