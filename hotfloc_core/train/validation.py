"""Validation during training: Recall@1 by global descriptor, Recall@1 after MSGV re-ranking of
the top-k, and registration success (RTE < success_rte_m, RRE < success_rre_deg) on the pairs
whose re-ranked top-1 is a true match.

Database = the first session of every validation world; queries = the later sessions' submaps
that have a database submap within ``radius_m``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.errors import HotflocError
from hotfloc_core.geometry import rre_deg, rte_m
from hotfloc_core.train.datasets import SubmapSet

log = logging.getLogger(__name__)


@dataclass
class ValidationSplit:
    """Entry indices into a SubmapSet: database (M,) and queries (Q,) int64."""

    database: np.ndarray
    queries: np.ndarray

    @classmethod
    def make(cls, data: SubmapSet, radius_m: float, max_queries: int, seed: int = 0,
             ) -> ValidationSplit:
        first = {int(w): int(data.session[data.world == w].min()) for w in np.unique(data.world)}
        is_db = np.array([data.session[i] == first[int(data.world[i])] for i in range(len(data))])
        db = np.flatnonzero(is_db)
        cand = np.flatnonzero(~is_db)
        if len(cand) == 0:          # a single session: alternate submaps as queries
            db, cand = np.arange(0, len(data), 2), np.arange(1, len(data), 2)
        d = data.distance(cand[:, None], db[None, :]).min(1)
        cand = cand[d <= radius_m]
        rng = np.random.default_rng(seed)
        if len(cand) > max_queries:
            cand = np.sort(rng.choice(cand, max_queries, replace=False))
        return cls(db.astype(np.int64), cand.astype(np.int64))


@torch.no_grad()
def encode_all(net, data: SubmapSet, indices: np.ndarray, device: str,
               batch_size: int = 8, desc: str = 'encode'):
    """Global descriptors (n, D) float32 and per-cloud levels for ``indices`` (eval mode)."""
    descs, levels = [], []
    for s in tqdm(range(0, len(indices), batch_size), desc=desc, leave=False):
        clouds = [torch.from_numpy(data.points[i]).to(device)
                  for i in indices[s:s + batch_size]]
        enc = net.encode(clouds)
        descs.append(enc.global_desc.float().cpu())
        levels += [enc.cloud(b) for b in range(enc.batch_size)]
    return torch.cat(descs), levels


@torch.no_grad()
def validate(net, data: SubmapSet, split: ValidationSplit, device: str = 'cpu',
             top_k: int = 10, radius_m: float = 3.0, max_registrations: int = 16,
             success_rte_m: float = 2.0, success_rre_deg: float = 5.0) -> dict[str, float]:
    """Run the validation protocol; returns recall_at_1, recall_at_1_msgv, recall_at_5,
    reg_success, rte_m, rre_deg (means over successful registrations) on the re-ranked true
    matches, the same three with suffix ``_gt_pairs`` on (query, ground-truth nearest database
    submap) pairs, and num_queries."""
    was_training = net.training
    net.eval()
    try:
        db_desc, db_levels = encode_all(net, data, split.database, device, desc='val db')
        q_desc, q_levels = encode_all(net, data, split.queries, device, desc='val queries')
        k = min(top_k, len(split.database))
        top = torch.cdist(q_desc, db_desc).topk(k, largest=False).indices.numpy()   # (Q, k)
        true_d = data.distance(split.queries[:, None], split.database[top])          # (Q, k)
        hit = true_d <= radius_m
        out = {'num_queries': float(len(split.queries)),
               'recall_at_1': float(hit[:, 0].mean()),
               'recall_at_5': float(hit[:, :5].any(1).mean())}
        msgv_top1 = top[:, 0].copy()
        if getattr(net, 'msgv', None) is not None:
            for qi in range(len(split.queries)):
                fit = net.msgv(q_levels[qi], [db_levels[c] for c in top[qi]])
                msgv_top1[qi] = top[qi, int(torch.argmax(fit))]
        d1 = data.distance(split.queries, split.database[msgv_top1])
        out['recall_at_1_msgv'] = float((d1 <= radius_m).mean())
        out.update(_registration(net, data, split, q_levels, db_levels, msgv_top1,
                                 d1 <= radius_m, max_registrations, success_rte_m,
                                 success_rre_deg))
        # Registration alone: every query against its ground-truth nearest database submap.
        nearest = data.distance(split.queries[:, None], split.database[None, :]).argmin(1)
        gt = _registration(net, data, split, q_levels, db_levels, nearest,
                           np.ones(len(nearest), bool), max_registrations, success_rte_m,
                           success_rre_deg)
        out.update({f'{k}_gt_pairs': v for k, v in gt.items()})
        return out
    finally:
        net.train(was_training)


def gt_pair_registration(net, data: SubmapSet, max_pairs: int, radius_m: float = 3.0
                         ) -> dict[str, float]:
    """Registration success (2 m / 5 deg), mean RTE / RRE of up to ``max_pairs`` queries
    against their ground-truth nearest database submap, and the descriptor's R@1 (session 0
    pooled = database, ``radius_m``): the registration stage's before / after report."""
    split = ValidationSplit.make(data, radius_m, max_pairs)
    m = validate(net, data, split, 'cpu', 10, radius_m, max_pairs)
    return {k: m[k] for k in ('reg_success_gt_pairs', 'rte_m_gt_pairs', 'rre_deg_gt_pairs',
                              'recall_at_1')}


def _registration(net, data, split, q_levels, db_levels, top1, ok, max_pairs, rte_thr, rre_thr):
    chosen = np.flatnonzero(ok)[:max_pairs]
    if len(chosen) == 0 or getattr(net, 'registration', None) is None:
        return {'reg_success': float('nan'), 'rte_m': float('nan'), 'rre_deg': float('nan')}
    succ, rtes, rres = [], [], []
    for qi in chosen:
        cand, query = int(split.database[top1[qi]]), int(split.queries[qi])
        T_gt = data.T_cand_query(cand, query)
        try:
            res = net.registration.register(q_levels[qi], db_levels[top1[qi]])
            T_est = np.asarray(res.T_cand_query, dtype=np.float64)
        except HotflocError as exc:  # a failed registration counts as a failure
            log.debug('validation registration failed: %s', exc)
            succ.append(False)
            continue
        e_t, e_r = rte_m(T_est, T_gt), rre_deg(T_est, T_gt)
        good = e_t < rte_thr and e_r < rre_thr
        succ.append(good)
        if good:
            rtes.append(e_t)
            rres.append(e_r)
    return {'reg_success': float(np.mean(succ)),
            'rte_m': float(np.mean(rtes)) if rtes else float('nan'),
            'rre_deg': float(np.mean(rres)) if rres else float('nan')}
