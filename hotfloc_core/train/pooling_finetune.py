"""Pooling-only place-recognition training on a frozen backbone, with large batches.

End-to-end steps cost ~2-4 CPU s for 16 clouds, so the joint trainer sees small batches and few
steps; Smooth-AP needs many negatives per query. Here the backbone runs once per (cloud,
augmentation copy), the pooled levels' features are cached (float16), and the pyramid pooling
head then trains with Truncated Smooth-AP over batches of hundreds of clouds in ~0.1-0.3 s a step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.train.augmentation import Augmenter
from hotfloc_core.train.datasets import PairBatchSampler, SubmapSet
from hotfloc_core.train.head_loop import step_and_record
from hotfloc_core.train.losses import truncated_smooth_ap

log = logging.getLogger(__name__)


@dataclass
class PooledCache:
    """feats[c][e][j]: (K_j, C_j) float16 features of pooled level j (coarse end) of entry e's
    augmentation copy c (copy 0 = the cloud as stored)."""

    feats: list[list[list[torch.Tensor]]]

    @property
    def copies(self) -> int:
        return len(self.feats)


@torch.no_grad()
def cache_pooled_levels(net, data: SubmapSet, indices: np.ndarray, copies: int = 1,
                        augmenter: Augmenter | None = None, seed: int = 0,
                        batch_size: int = 8, progress: bool = True) -> PooledCache:
    """Encode ``indices`` (copy 0 as stored, copies 1.. augmented by ``augmenter``) and keep the
    features of the levels the pooling head reads. Entries not in ``indices`` stay empty."""
    rng = np.random.default_rng(seed)
    n_pool = net.pooling.num_pooled_levels
    feats: list[list[list[torch.Tensor]]] = [[[] for _ in range(len(data))]
                                             for _ in range(copies)]
    net.eval()
    total = copies * len(indices)
    bar = tqdm(total=total, desc='cache pooled levels', disable=not progress, leave=False)
    for c in range(copies):
        for s in range(0, len(indices), batch_size):
            chunk = indices[s:s + batch_size]
            clouds = []
            for e in chunk:
                pts = data.points[e]
                if c > 0 and augmenter is not None:
                    pts, _ = augmenter(pts, rng)
                clouds.append(torch.as_tensor(pts, dtype=torch.float32))
            enc = net.encode(clouds)
            for b, e in enumerate(chunk):
                feats[c][int(e)] = [lv.feats[lv.batch == b].to(torch.float16).clone()
                                    for lv in enc.levels[-n_pool:]]
            bar.update(len(chunk))
    bar.close()
    return PooledCache(feats)


def pooled_descriptors(pooling, cache: PooledCache, entries: np.ndarray,
                       copy_ids: np.ndarray) -> torch.Tensor:
    """(B, D) descriptors of cached entries (entry e, copy c) through ``pooling``."""
    n_pool = pooling.num_pooled_levels
    feats, batches = [], []
    for j in range(n_pool):
        parts = [cache.feats[int(c)][int(e)][j].float() for e, c in zip(entries, copy_ids)]
        feats.append(torch.cat(parts))
        batches.append(torch.cat([torch.full((len(p),), b, dtype=torch.int64)
                                  for b, p in enumerate(parts)]))
    return pooling(feats, batches, len(entries))


def recall_at_1(pooling, cache: PooledCache, data: SubmapSet, database: np.ndarray,
                queries: np.ndarray, radius_m: float, chunk: int = 256) -> float:
    """Recall@1 of cached copy-0 descriptors (queries against database, true within radius)."""
    with torch.no_grad():
        def desc(idx):
            return torch.cat([pooled_descriptors(pooling, cache, idx[s:s + chunk],
                                                 np.zeros(len(idx[s:s + chunk]), np.int64))
                              for s in range(0, len(idx), chunk)])
        top1 = torch.cdist(desc(queries), desc(database)).argmin(1).numpy()
    return float((data.distance(queries, database[top1]) <= radius_m).mean())


def finetune_pooling(pooling, cache: PooledCache, data: SubmapSet, steps: int,
                     batch_pairs: int = 64, positive_radius_m: float = 5.0,
                     negative_radius_m: float = 10.0, lr: float = 5e-4, tau: float = 0.01,
                     hard_negatives: bool = False, seed: int = 0, eval_every: int = 0,
                     eval_fn=None, progress: bool = True) -> list[dict]:
    """Adam on the pooling head only; each step = one ``PairBatchSampler`` batch of
    2 * batch_pairs cached clouds (random augmentation copy each), Truncated Smooth-AP.

    Returns one record per step (step, loss) plus ``eval`` every ``eval_every`` steps when an
    ``eval_fn(pooling) -> float`` is given. The head is left in eval mode.
    """
    rng = np.random.default_rng(seed)
    sampler = PairBatchSampler(data, batch_pairs, positive_radius_m, negative_radius_m,
                               hard_negatives=hard_negatives)
    opt = torch.optim.Adam(pooling.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    history: list[dict] = []
    bar = tqdm(range(steps), desc='pooling fine-tune', disable=not progress, leave=False)
    for step in bar:
        pooling.train()
        batch = sampler.sample(rng)
        copy_ids = rng.integers(0, cache.copies, len(batch.indices))
        desc = pooled_descriptors(pooling, cache, batch.indices, copy_ids)
        loss = truncated_smooth_ap(desc, torch.from_numpy(batch.pos_mask),
                                   torch.from_numpy(batch.neg_mask), tau)
        rec = step_and_record(opt, sched, loss, step, pooling, eval_fn, eval_every)
        if 'eval' in rec:
            log.info('pooling fine-tune step %d: loss %.3f eval %.3f', step + 1, rec['loss'],
                     rec['eval'])
        history.append(rec)
        if progress and step % 10 == 0:
            bar.set_postfix(loss=f'{rec["loss"]:.3f}')
    pooling.eval()
    return history
