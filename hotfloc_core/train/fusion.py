"""Fit MSGV's polar fusion (model/msgv.py ``PolarFusion``) on retrieval lists of held-out worlds.

Per world: database = its first session, queries = later-session submaps with a database submap
within ``radius_m``. Each query's descriptor top-k gives one list of (MSGV logit, yaw-aligned
polar similarity, retrieval score) triples with labels (within ``radius_m``). The fusion's three
weights and bias are fitted by a listwise loss (-log of the softmax mass on the true
candidates), i.e. for Recall@1 after re-ranking. The worlds must be ones the descriptor did not
train on: on training worlds the descriptor is over-confident.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.errors import InputError
from hotfloc_core.model.polar import aligned_similarity
from hotfloc_core.train.datasets import SubmapSet

log = logging.getLogger(__name__)


@dataclass
class FusionLists:
    """features (Q, k, 3) float32 in ``PolarFusion.INPUTS`` order; labels (Q, k) bool."""

    features: torch.Tensor
    labels: torch.Tensor


@torch.no_grad()
def fusion_lists(net, data: SubmapSet, top_k: int = 20, radius_m: float = 3.0,
                 progress: bool = True) -> FusionLists:
    """Encode every submap once and build each query's top-k list (per world)."""
    feats, labels = [], []
    encodings = [net.encode([torch.from_numpy(p)]) for p in
                 tqdm(data.points, desc='fusion encode', disable=not progress, leave=False)]
    desc = torch.cat([e.global_desc for e in encodings])
    maps = torch.cat([e.polar_maps for e in encodings])
    levels = [e.cloud(0) for e in encodings]     # each entry split once, used by many lists
    for w in np.unique(data.world):
        ids = np.flatnonzero(data.world == w)
        first = data.session[ids].min()
        db, qs = ids[data.session[ids] == first], ids[data.session[ids] != first]
        near = data.distance(qs[:, None], db[None, :]).min(1) <= radius_m
        for q in tqdm(qs[near], desc=f'fusion lists {w}', disable=not progress, leave=False):
            best = (desc[db] @ desc[q]).topk(min(top_k, len(db)))
            top = db[best.indices.numpy()]
            logit = net.msgv.logits(levels[q], [levels[c] for c in top])
            polar, _ = aligned_similarity(maps[q], maps[top], net.polar_weighted)
            feats.append(torch.stack([logit, polar, best.values], 1).float().cpu())
            labels.append(torch.from_numpy(data.distance(np.full(len(top), q), top) <= radius_m))
    if not feats:
        raise InputError('fusion: no query has a database submap within the radius')
    k = min(len(f) for f in feats)
    return FusionLists(torch.stack([f[:k] for f in feats]).float(),
                       torch.stack([lb[:k] for lb in labels]))


def listwise_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean over lists with a true candidate of -log(sum of softmax over the true ones)."""
    has = labels.any(1)
    lse_all = torch.logsumexp(logits[has], 1)
    lse_pos = torch.logsumexp(logits[has].masked_fill(~labels[has], float('-inf')), 1)
    return (lse_all - lse_pos).mean()


def recall_at_1(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Fraction of lists whose best-scored candidate is true."""
    return float(labels.gather(1, scores.argmax(1, keepdim=True)).float().mean())


def fit_fusion(fusion, lists: FusionLists, steps: int = 100) -> dict:
    """Fit ``fusion`` (a PolarFusion) in place by full-batch L-BFGS on the listwise loss plus
    a per-candidate BCE (which calibrates the bias, so the fused score reads as the chance that
    a candidate is a true place); returns Recall@1 on the lists per scorer."""
    opt = torch.optim.LBFGS(fusion.parameters(), lr=1.0, max_iter=steps,
                            line_search_fn='strong_wolfe')
    dev = fusion.linear.weight.device
    x, y = lists.features.to(dev), lists.labels.to(dev)

    def closure():
        opt.zero_grad()
        logits = fusion.linear(x)[..., 0]
        loss = listwise_loss(logits, y) + \
            torch.nn.functional.binary_cross_entropy_with_logits(logits, y.float())
        loss.backward()
        return loss

    opt.step(closure)
    loss = closure()
    with torch.no_grad():
        fused = fusion.linear(x)[..., 0]
    out = {'lists': int(len(y)), 'final_loss': float(loss.detach()),
           'recall_at_1_retrieval': recall_at_1(x[..., 2], y),
           'recall_at_1_msgv_alone': recall_at_1(x[..., 0], y),
           'recall_at_1_polar_alone': recall_at_1(x[..., 1], y),
           'recall_at_1_fused': recall_at_1(fused, y),
           'weights': fusion.linear.weight.detach()[0].tolist(),
           'bias': float(fusion.linear.bias.detach()[0])}
    log.info('polar fusion: %s', out)
    return out
