"""Training losses of the registration head (GeoTransformer / HOTFLoc++ local losses).

- coarse: overlap-aware circle loss on the unit coarse features, rows (query -> candidate) and
  columns (candidate -> query) averaged; GT superpoint pairs and their overlaps come from the GT
  transform and the patches.
- fine: negative log-likelihood of the Sinkhorn assignment over sampled GT patch pairs (overlap >
  ``positive_overlap``), with unmatched points labelled to the dustbin.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from hotfloc_core.model.lgr import transform_points
from hotfloc_core.model.registration_patches import Patches, gather_padded
from hotfloc_core.types import LevelFeatures

# Circle loss constants (GeoTransformer defaults): margins, optima and log scale.
POS_MARGIN, NEG_MARGIN, POS_OPTIMAL, NEG_OPTIMAL, LOG_SCALE = 0.1, 1.4, 0.1, 1.4, 40.0
_EXACT = 'donot_use_mm_for_euclid_dist'  # cdist without the cancellation-prone matmul trick


def node_overlaps(xyz_q: torch.Tensor, patches_q: Patches, coarse_q: torch.Tensor,
                  xyz_p: torch.Tensor, patches_p: Patches, coarse_p: torch.Tensor,
                  radius_m: float, chunk: int = 1024) -> torch.Tensor:
    """Overlap (Nq, Np) float32 in [0, 1] of every superpoint pair, both clouds in one frame.

    xyz_q (nq, 3) / xyz_p (np, 3) fine points, coarse_q (Nq, 3) / coarse_p (Np, 3) superpoints,
    metres, query already moved into the candidate frame. overlap = 1/2 (fraction of query patch
    points with a candidate patch point within ``radius_m`` + the converse); only pairs whose
    enclosing spheres come within ``radius_m`` are evaluated, the rest are 0.
    """
    Nq, Np = len(coarse_q), len(coarse_p)
    out = torch.zeros(Nq, Np, dtype=torch.float32, device=xyz_q.device)
    reach = patches_q.radius[:, None] + patches_p.radius[None, :] + radius_m
    near = (torch.cdist(coarse_q.float(), coarse_p.float(), compute_mode=_EXACT) < reach)
    near &= patches_q.valid[:, None] & patches_p.valid[None, :]
    iq, ip = torch.nonzero(near, as_tuple=True)
    r2 = radius_m ** 2
    for s in range(0, len(iq), chunk):
        a, b = iq[s:s + chunk], ip[s:s + chunk]
        pq = gather_padded(xyz_q.float(), patches_q.index[a])  # (P, K, 3)
        pp = gather_padded(xyz_p.float(), patches_p.index[b])
        mq, mp = patches_q.mask[a], patches_p.mask[b]
        close = torch.cdist(pq, pp, compute_mode=_EXACT) ** 2 < r2
        close &= mq[:, :, None] & mp[:, None, :]
        frac_q = close.any(2).sum(1) / mq.sum(1).clamp(min=1)
        frac_p = close.any(1).sum(1) / mp.sum(1).clamp(min=1)
        out[a, b] = 0.5 * (frac_q + frac_p).float()
    return out


def overlap_circle_loss(feats_q: torch.Tensor, feats_p: torch.Tensor, overlap: torch.Tensor,
                        positive_overlap: float = 0.1) -> torch.Tensor:
    """Overlap-aware circle loss, both directions; feats (N, C) unit, overlap (Nq, Np).

    Positives: overlap > positive_overlap, weighted by sqrt(overlap); negatives: overlap == 0.
    Rows / columns without a positive or a negative are skipped; 0 (attached to the graph) when
    none qualifies.
    """
    dist = torch.sqrt((2.0 - 2.0 * feats_q @ feats_p.T).clamp(min=0.0) + 1e-12)
    pos = overlap > positive_overlap
    neg = overlap == 0
    pos_scale = torch.sqrt(overlap * pos)
    with torch.no_grad():
        pos_w = (dist - POS_OPTIMAL).clamp(min=0.0) * pos_scale * pos
        neg_w = (NEG_OPTIMAL - dist).clamp(min=0.0) * neg
    pos_logit = LOG_SCALE * (dist - POS_MARGIN) * pos_w
    neg_logit = LOG_SCALE * (NEG_MARGIN - dist) * neg_w
    row = F.softplus(torch.logsumexp(pos_logit, 1) + torch.logsumexp(neg_logit, 1)) / LOG_SCALE
    col = F.softplus(torch.logsumexp(pos_logit, 0) + torch.logsumexp(neg_logit, 0)) / LOG_SCALE
    row_ok = pos.any(1) & neg.any(1)
    col_ok = pos.any(0) & neg.any(0)
    terms = []
    if bool(row_ok.any()):
        terms.append(row[row_ok].mean())
    if bool(col_ok.any()):
        terms.append(col[col_ok].mean())
    if not terms:
        return dist.sum() * 0.0
    return sum(terms) / len(terms)


def fine_matching_nll(log_assign: torch.Tensor, xyz_q: torch.Tensor, xyz_p: torch.Tensor,
                      mask_q: torch.Tensor, mask_p: torch.Tensor,
                      radius_m: float) -> torch.Tensor:
    """NLL of the (B, K + 1, L + 1) log assignment against GT patch matches.

    xyz_q (B, K, 3) (query moved into the candidate frame), xyz_p (B, L, 3); masks (B, K),
    (B, L). Ground truth: pairs closer than ``radius_m``; valid rows (columns) without any match
    are labelled to the dustbin column (row). Mean over all labels.
    """
    B, K, L = xyz_q.shape[0], xyz_q.shape[1], xyz_p.shape[1]
    gt = (torch.cdist(xyz_q.float(), xyz_p.float(), compute_mode=_EXACT) < radius_m)
    gt &= mask_q[:, :, None] & mask_p[:, None, :]
    labels = torch.zeros(B, K + 1, L + 1, dtype=torch.bool, device=log_assign.device)
    labels[:, :K, :L] = gt
    labels[:, :K, L] = mask_q & ~gt.any(2)
    labels[:, K, :L] = mask_p & ~gt.any(1)
    if not bool(labels.any()):
        return log_assign.sum() * 0.0
    return -log_assign[labels].mean()


def registration_losses(head, query_levels: list[LevelFeatures],
                        cand_levels: list[LevelFeatures],
                        T_cand_query_gt: torch.Tensor) -> dict[str, torch.Tensor]:
    """{'coarse', 'fine'} scalar losses for one pair; differentiable w.r.t. the head and the
    input features. ``head``: the RegistrationHead (not imported: registration.py imports this
    module). T_cand_query_gt: (4, 4) maps query body points into the candidate frame."""
    head._check_levels(query_levels, 'query')
    head._check_levels(cand_levels, 'candidate')
    coarse_q, coarse_p, fine_q, fine_p = head.decode(query_levels, cand_levels)
    pq, pp = head.patches(query_levels), head.patches(cand_levels)
    T = torch.as_tensor(T_cand_query_gt, dtype=torch.float64, device=fine_q.device)
    fine_xyz_q = transform_points(T, query_levels[head.fine_level].xyz).float()
    node_xyz_q = transform_points(T, query_levels[-1].xyz).float()
    fine_xyz_p = cand_levels[head.fine_level].xyz
    with torch.no_grad():
        overlap = node_overlaps(fine_xyz_q, pq, node_xyz_q, fine_xyz_p, pp, cand_levels[-1].xyz,
                                head.matching_radius_m)
    coarse = overlap_circle_loss(coarse_q, coarse_p, overlap, head.positive_overlap)

    iq, ip = torch.nonzero(overlap > head.positive_overlap, as_tuple=True)
    if iq.numel() == 0:
        fine = fine_q.sum() * 0.0 + fine_p.sum() * 0.0 + head.optimal_transport.alpha * 0.0
        return {'coarse': coarse, 'fine': fine}
    if iq.numel() > head.num_gt_patches:
        pick = torch.randperm(iq.numel(), device=iq.device)[:head.num_gt_patches]
        iq, ip = iq[pick], ip[pick]
    log_assign = head.patch_assignment(fine_q, fine_p, pq.index[iq], pq.mask[iq],
                                       pp.index[ip], pp.mask[ip])
    fine = fine_matching_nll(log_assign, gather_padded(fine_xyz_q, pq.index[iq]),
                             gather_padded(fine_xyz_p, pp.index[ip]), pq.mask[iq], pp.mask[ip],
                             head.matching_radius_m)
    return {'coarse': coarse, 'fine': fine}
