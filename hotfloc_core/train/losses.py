"""Place-recognition and re-ranking losses (HOTFLoc++ joint training protocol).

Descriptors are (B, D) float32, L2-normalised. Masks are (B, B) bool over the batch:
``pos_mask[i, j]`` true when j is a true positive of i (never the diagonal), ``neg_mask[i, j]``
true when j is a true negative of i. Pairs that are neither are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


def pairwise_distance(desc: torch.Tensor) -> torch.Tensor:
    """(B, D) descriptors -> (B, B) Euclidean distances (differentiable, safe at zero)."""
    diff = desc[:, None, :] - desc[None, :, :]                        # (B, B, D)
    return torch.sqrt((diff * diff).sum(-1) + 1e-12)


def truncated_smooth_ap(desc: torch.Tensor, pos_mask: torch.Tensor, neg_mask: torch.Tensor,
                        tau: float = 0.01, positives_per_query: int = 4) -> torch.Tensor:
    """Truncated Smooth-AP (stage 1); scalar loss = 1 - mean AP over queries with a positive.

    Similarity is minus the Euclidean distance. For each query its ``positives_per_query``
    closest positives are ranked softly (sigmoid((s_z - s_p) / tau)) against the other kept
    positives and all negatives; non-negative non-positives are ignored.
    """
    sim = -pairwise_distance(desc)
    B = desc.shape[0]
    k = max(1, min(positives_per_query, B - 1))
    pos_sim = torch.where(pos_mask, sim, torch.full_like(sim, -1e9))
    top_sim, top_idx = pos_sim.topk(k, dim=1)                        # (B, k)
    valid = torch.gather(pos_mask, 1, top_idx)                        # (B, k) bool
    # diff[q, p, z] = s_qz - s_qp for each kept positive p and every z.
    diff = sim[:, None, :] - top_sim[:, :, None]                      # (B, k, B)
    soft = torch.sigmoid((diff / tau).clamp(-50.0, 50.0))
    kept = torch.zeros_like(pos_mask)
    kept.scatter_(1, top_idx, valid)
    not_self = ~F.one_hot(top_idx, B).bool()                          # exclude z == p
    pos_rank = 1.0 + (soft * (kept[:, None, :] & not_self)).sum(2)
    all_rank = pos_rank + (soft * neg_mask[:, None, :]).sum(2)
    ap_terms = torch.where(valid, pos_rank / all_rank, torch.zeros_like(pos_rank))
    n_valid = valid.sum(1)
    has_pos = n_valid > 0
    if not bool(has_pos.any()):
        return desc.sum() * 0.0
    ap = ap_terms.sum(1)[has_pos] / n_valid[has_pos]
    return 1.0 - ap.mean()


@dataclass
class HardTriplets:
    """Batch-hard triplets: (T,) int64 indices of anchor, hardest positive, hardest negative."""

    anchor: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor
    d_ap: torch.Tensor
    d_an: torch.Tensor


def mine_hard_triplets(dist: torch.Tensor, pos_mask: torch.Tensor,
                       neg_mask: torch.Tensor) -> HardTriplets:
    """Hardest positive (max distance) and hardest negative (min distance) per anchor.

    dist: (B, B) descriptor distances. Anchors lacking a positive or a negative are dropped.
    """
    big = torch.finfo(dist.dtype).max
    d_pos = torch.where(pos_mask, dist, torch.full_like(dist, -1.0))
    d_neg = torch.where(neg_mask, dist, torch.full_like(dist, big))
    d_ap, pos = d_pos.max(1)
    d_an, neg = d_neg.min(1)
    ok = pos_mask.any(1) & neg_mask.any(1)
    anchor = torch.nonzero(ok).flatten()
    return HardTriplets(anchor, pos[ok], neg[ok], d_ap[ok], d_an[ok])


def batch_hard_triplet(desc: torch.Tensor, pos_mask: torch.Tensor, neg_mask: torch.Tensor,
                       margin: float = 0.2) -> tuple[torch.Tensor, HardTriplets]:
    """Batch-hard triplet margin loss with swap (stage 2), mean over non-zero triplets.

    loss_a = max(0, d(a, p) - min(d(a, n), d(p, n)) + margin). Returns (scalar, triplets).
    """
    dist = pairwise_distance(desc)
    with torch.no_grad():
        trip = mine_hard_triplets(dist, pos_mask, neg_mask)
    if len(trip.anchor) == 0:
        return desc.sum() * 0.0, trip
    d_ap = dist[trip.anchor, trip.positive]
    d_an = dist[trip.anchor, trip.negative]
    d_pn = dist[trip.positive, trip.negative]
    per = F.relu(d_ap - torch.minimum(d_an, d_pn) + margin)
    nonzero = per > 0
    if not bool(nonzero.any()):
        return per.sum() * 0.0, trip
    return per[nonzero].mean(), trip


def select_rerank_triplets(trip: HardTriplets, n: int) -> HardTriplets:
    """The ``n`` hardest triplets: anchors with the smallest hardest-negative distance."""
    order = torch.argsort(trip.d_an)[:n]
    return HardTriplets(trip.anchor[order], trip.positive[order], trip.negative[order],
                        trip.d_ap[order], trip.d_an[order])


def rerank_bce(fitness_pos: torch.Tensor, fitness_neg: torch.Tensor) -> torch.Tensor:
    """BCE on MSGV fitness in [0, 1]: targets 1 for (anchor, positive), 0 for (anchor, negative).

    fitness_pos, fitness_neg: (T,) float32. Returns the mean over the 2T terms.
    """
    fit = torch.cat([fitness_pos, fitness_neg]).clamp(1e-6, 1.0 - 1e-6)
    target = torch.cat([torch.ones_like(fitness_pos), torch.zeros_like(fitness_neg)])
    return F.binary_cross_entropy(fit, target)


def rerank_bce_logits(logit_pos: torch.Tensor, logit_neg: torch.Tensor) -> torch.Tensor:
    """Same as ``rerank_bce`` on pre-sigmoid MSGV logits (T,) (numerically stable)."""
    logits = torch.cat([logit_pos, logit_neg])
    target = torch.cat([torch.ones_like(logit_pos), torch.zeros_like(logit_neg)])
    return F.binary_cross_entropy_with_logits(logits, target)
