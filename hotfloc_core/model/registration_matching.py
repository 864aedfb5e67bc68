"""Coarse superpoint matching and fine correspondence selection for the registration head."""

from __future__ import annotations

import math

import torch


def coarse_matches(feats_q: torch.Tensor, feats_p: torch.Tensor, valid_q: torch.Tensor,
                   valid_p: torch.Tensor, num_correspondences: int,
                   pair_mask: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top-N_c superpoint pairs by dual-normalised Gaussian correlation.

    feats_q: (Nq, C), feats_p: (Np, C) unit-norm coarse features; valid_q (Nq,), valid_p (Np,)
    bool (nodes with fine members); pair_mask: (Nq, Np) bool, only these pairs may match
    (pose-guided matching; None = all). G_ij = exp(-(2 - 2 f_i.f_j)), then
    G~_ij = (G_ij / sum_k G_ik)(G_ij / sum_k G_kj); the global top entries (not mutual).
    Returns (idx_q (n,), idx_p (n,), score (n,)) with n = min(N_c, allowed valid pairs).
    """
    sim = feats_q @ feats_p.T
    g = torch.exp(-(2.0 - 2.0 * sim))
    allowed = valid_q[:, None] & valid_p[None, :]
    if pair_mask is not None:
        allowed = allowed & pair_mask
    g = g * allowed
    row = g.sum(1, keepdim=True).clamp(min=1e-12)
    col = g.sum(0, keepdim=True).clamp(min=1e-12)
    g = (g / row) * (g / col)
    pairs = int(valid_q.sum()) * int(valid_p.sum()) if pair_mask is None else int(allowed.sum())
    n = min(int(num_correspondences), pairs)
    if n == 0:
        empty = torch.zeros(0, dtype=torch.long, device=feats_q.device)
        return empty, empty, torch.zeros(0, dtype=g.dtype, device=g.device)
    score, flat = g.flatten().topk(n)
    return flat // g.shape[1], flat % g.shape[1], score


def _kth_largest(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """k-th largest value along ``dim`` (keepdim) by k max passes: for the small k used here
    ~4x faster than ``topk`` on CPU (2 ms vs 9 ms for (256, 64, 64), k = 2). amax, not max:
    the same values without the (3x slower) index tracking."""
    kth = x.amax(dim=dim, keepdim=True)
    for _ in range(k - 1):
        x = x.masked_fill(x >= kth, float('-inf'))
        kth = x.amax(dim=dim, keepdim=True)
    return kth


def fine_correspondence_weights(log_assign: torch.Tensor, row_mask: torch.Tensor,
                                col_mask: torch.Tensor, topk: int,
                                threshold: float) -> torch.Tensor:
    """Confidence of selected fine correspondences per patch pair (0 where not selected).

    log_assign: (B, K + 1, L + 1) Sinkhorn output; the dustbin is dropped and Z = exp(.).
    An entry is kept when it is among the top-k of its row AND of its column (mutual), exceeds
    ``threshold`` (gamma_z) and both points are real. Returns (B, K, L) float.
    """
    # Selection in the log domain (exp is monotonic), exp only of the few selected entries:
    # exp over the whole (B, K, L) view was half of this function's time.
    la = log_assign[:, :-1, :-1]
    B, K, L = la.shape
    kr, kc = min(topk, L), min(topk, K)
    # "among the top-k" = at least the k-th largest value (exact ties, which Sinkhorn outputs
    # above the threshold do not produce, would all be kept).
    sel = (la >= _kth_largest(la, kr, 2)) & (la >= _kth_largest(la, kc, 1)) \
        & (la > (math.log(threshold) if threshold > 0 else -math.inf)) \
        & row_mask[:, :, None] & col_mask[:, None, :]
    out = torch.zeros(la.shape, dtype=la.dtype, device=la.device)
    # one flat nonzero for both the read and the write (boolean indexing does one each)
    idx = torch.unravel_index(torch.nonzero(sel.view(-1))[:, 0], sel.shape)
    out[idx] = torch.exp(la[idx])
    return out
