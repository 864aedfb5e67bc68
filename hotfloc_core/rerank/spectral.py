"""Spectral geometric-consistency ops shared by SGV and MSGV (pure torch, batched over candidates).

Shapes: B candidates, n correspondences, N points. Coordinates are metres in each cloud's body
frame; all tensors float32 unless stated otherwise.
"""

from __future__ import annotations

import torch


def point_hash(xyz: torch.Tensor) -> torch.Tensor:
    """(N,) int32 pseudo-random hash of each point's float32 coordinate bits (order-free)."""
    bits = xyz.detach().float().contiguous().view(torch.int32)
    h = (bits[:, 0] * -1640531535) ^ (bits[:, 1] * 805459861) ^ (bits[:, 2] * 1234567891)
    h = (h ^ (h >> 15)) * 739986093
    return h ^ (h >> 13)


def subset_by_hash(h: torch.Tensor, cap: int) -> torch.Tensor:
    """Indices (min(N, cap),) int64 of the ``cap`` smallest hashes h (N,) (all if N <= cap)."""
    if int(h.shape[0]) <= cap:
        return torch.arange(int(h.shape[0]), device=h.device)
    return torch.topk(h, cap, largest=False, sorted=False).indices


def coordinate_subset(xyz: torch.Tensor, cap: int) -> torch.Tensor:
    """Indices (min(N, cap),) int64 of a deterministic, order-independent subset of points.

    Keeps the ``cap`` points with the smallest hash of their float32 coordinate bits: a spatially
    uniform pseudo-random choice that does not depend on the order of the points (permuting a
    cloud keeps the same subset) and is the same on every run. xyz: (N, 3) metres.
    """
    if int(xyz.shape[0]) <= cap:
        return torch.arange(int(xyz.shape[0]), device=xyz.device)
    return subset_by_hash(point_hash(xyz), cap)


def capped_concat(levels: list, cap: int) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Concatenate the capped subsets (``coordinate_subset``) of several clouds' LevelFeatures.

    Without autograd, rows are gathered straight into one preallocated buffer: many
    medium-sized temporaries (gather results, then a cat) cost more in page faults than the
    copies themselves on CPU.
    Returns xyz (M, 3) float32 metres, feats (M, C) float32 and the per-cloud kept counts.
    """
    keep = [coordinate_subset(lv.xyz, cap) for lv in levels]
    counts = [int(idx.shape[0]) for idx in keep]
    first = levels[0]
    xyz = first.xyz.new_empty((sum(counts), 3), dtype=torch.float32)
    feats = first.feats.new_empty((sum(counts), first.feats.shape[1]), dtype=torch.float32)
    start = 0
    track = torch.is_grad_enabled() and any(lv.feats.requires_grad for lv in levels)
    for lv, idx, n in zip(levels, keep, counts):
        if not track and lv.xyz.dtype == torch.float32 and lv.feats.dtype == torch.float32:
            torch.index_select(lv.xyz, 0, idx, out=xyz[start:start + n])
            torch.index_select(lv.feats, 0, idx, out=feats[start:start + n])
        else:
            xyz[start:start + n] = lv.xyz[idx]
            feats[start:start + n] = lv.feats[idx]
        start += n
    return xyz, feats, counts


def pairwise_distance(x: torch.Tensor, inplace: bool = False,
                      transposed: bool = False) -> torch.Tensor:
    """Euclidean distances (B, n, n) between the points of x (B, n, 3); finite gradients at 0.

    ``inplace`` (no autograd) reuses the one (B, n, n) buffer for every step. ``transposed``
    returns the transpose of the plain result, bit for bit (entry (i, j) is computed as the
    plain entry (j, i): |x_j|^2 - 2 x_i.x_j, then + |x_i|^2), as contiguous rows.
    """
    sq = (x * x).sum(-1)
    first, second = (sq[:, None, :], sq[:, :, None]) if transposed else \
        (sq[:, :, None], sq[:, None, :])
    d2 = torch.baddbmm(first, x, x.transpose(1, 2), alpha=-2.0)
    if inplace:
        return d2.add_(second).clamp_(min=1e-12).sqrt_()
    return torch.sqrt((d2 + second).clamp(min=1e-12))


def consistency_matrix(q_xyz: torch.Tensor, p_xyz: torch.Tensor, sigma_d_m: float,
                       valid: torch.Tensor, confidence: torch.Tensor | None = None,
                       transposed: bool = False) -> torch.Tensor:
    """Pairwise length-consistency M (B, n, n) in [0, 1] of correspondences (q_i, p_i).

    m_ij = max(0, 1 - c_ij^2 / sigma_d^2) * w_i * w_j, c_ij = | |q_i - q_j| - |p_i - p_j| |.
    q_xyz (B or 1, n, 3), p_xyz (B, n, 3): metres in the query / candidate frame; valid: (B, n);
    confidence w: optional (B, n) in [0, 1] (ones when None). Rows and columns of invalid
    correspondences are zero (diagonal included). Without autograd it runs in place.

    ``transposed``: return M^T instead, bit for bit the transpose of the plain result (M is
    symmetric up to float32 rounding); pass it with ``transposed=True`` to
    ``leading_eigenvector`` and ``spectral_score``, whose products M v then run as row-vector
    GEMMs (v^T M^T): several times faster on CPU than the batched matrix-vector product, with
    the same summation order (identical results).
    """
    inplace = not (torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (q_xyz, p_xyz, confidence)))
    # q_xyz may have batch 1 (the same query points for every candidate, as in SGV): its
    # distance matrix is then computed once and broadcast.
    c = pairwise_distance(p_xyz, inplace, transposed)
    if inplace:
        m = c.sub_(pairwise_distance(q_xyz, inplace, transposed)).square_()
        m = m.mul_(-1.0 / (sigma_d_m * sigma_d_m)).add_(1.0).clamp_(min=0.0)
    else:
        c = c - pairwise_distance(q_xyz, transposed=transposed)
        m = (1.0 - c * c / (sigma_d_m * sigma_d_m)).clamp(min=0.0)
    w = None if bool(valid.all()) else valid.to(m.dtype)
    if confidence is not None:
        w = confidence if w is None else confidence * w
    if w is not None:
        # m_ij = (m_ij * w_i) * w_j; the transpose multiplies in the same order per entry.
        first, second = (w[:, None, :], w[:, :, None]) if transposed else \
            (w[:, :, None], w[:, None, :])
        m = m.mul_(first).mul_(second) if inplace else m * first * second
    return m


def _times_vector(m: torch.Tensor, v: torch.Tensor, transposed: bool) -> torch.Tensor:
    """M v (B, n) for M (B, n, n), or for m = M^T when ``transposed`` (as v^T M^T)."""
    if transposed:
        return torch.bmm(v[:, None, :], m)[:, 0]
    return torch.bmm(m, v[:, :, None])[:, :, 0]


def leading_eigenvector(m: torch.Tensor, valid: torch.Tensor, iterations: int,
                        transposed: bool = False) -> torch.Tensor:
    """Leading eigenvector (B, n) of non-negative symmetric M (B, n, n) by power iteration.

    Starts from ones on valid entries; a fixed number of steps (no early exit, so results do not
    depend on the other candidates in the batch). Unit norm, non-negative, zero where invalid.
    ``transposed``: m holds M^T (``consistency_matrix(..., transposed=True)``).
    """
    v = valid.to(m.dtype)
    for _ in range(iterations):
        v = _times_vector(m, v, transposed)
        v = v / (v.norm(dim=1, keepdim=True) + 1e-6)
    return v


def spectral_score(m: torch.Tensor, v: torch.Tensor, valid: torch.Tensor,
                   transposed: bool = False) -> torch.Tensor:
    """Spatial-consistency score (B,) = v^T M v / n_valid, in [0, 1] for M in [0, 1]
    (``transposed``: m holds M^T)."""
    vmv = (v * _times_vector(m, v, transposed)).sum(1)
    return vmv / valid.sum(1).clamp(min=1).to(m.dtype)


def cluster_offset(q_xyz: torch.Tensor, p_xyz: torch.Tensor, v: torch.Tensor,
                   valid: torch.Tensor, top: int = 64) -> torch.Tensor:
    """Horizontal offset (B,) metres between the two clouds' origins implied by the main
    spectral cluster: the weighted Kabsch fit p = R q + t of the ``top`` correspondences with the
    largest eigenvector entries (weights = those entries), |t_xy|. For sensor-centred submaps
    this is the distance between the two places.

    q_xyz (B or 1, n, 3), p_xyz (B, n, 3) metres; v (B, n) leading eigenvectors; valid (B, n).
    A candidate without valid correspondences gets 0 (its score is 0 anyway).
    """
    b, n = int(p_xyz.shape[0]), int(p_xyz.shape[1])
    if n == 0:
        return p_xyz.new_zeros(b)
    w, idx = torch.where(valid, v, torch.zeros_like(v)).topk(min(top, n), dim=1)
    gather = idx[..., None].expand(-1, -1, 3)
    a = q_xyz.expand(b, n, 3).gather(1, gather).double()
    c = p_xyz.gather(1, gather).double()
    _, t = weighted_kabsch(a, c, w.double())
    return torch.nan_to_num(t[:, :2].norm(dim=1), nan=0.0).to(p_xyz.dtype)


def weighted_kabsch(a: torch.Tensor, c: torch.Tensor, w: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted rigid fit c = R a + t of B point sets: a, c (B, n, 3), w (B, n) >= 0 (any
    scale) -> R (B, 3, 3), t (B, 3); a proper rotation (det +1)."""
    w = w / w.sum(1, keepdim=True).clamp(min=1e-12)
    ca, cc = (w[..., None] * a).sum(1), (w[..., None] * c).sum(1)
    h = ((a - ca[:, None]) * w[..., None]).transpose(1, 2) @ (c - cc[:, None])      # (B, 3, 3)
    u, _, vh = torch.linalg.svd(h)
    d = torch.sign(torch.linalg.det(vh.transpose(1, 2) @ u.transpose(1, 2)))
    fix = torch.ones((a.shape[0], 3), dtype=h.dtype, device=h.device)
    fix[:, 2] = torch.where(d == 0, torch.ones_like(d), d)
    rot = vh.transpose(1, 2) @ (fix[..., None] * u.transpose(1, 2))
    return rot, cc - (rot @ ca[..., None])[..., 0]


def sorted_minmax(v: torch.Tensor, valid: torch.Tensor, min_spread: float = 0.05) -> torch.Tensor:
    """v (B, n) sorted descending over valid entries and min-max normalised to [0, 1].

    v_hat = 1 - (v_max - v) / max(v_max - v_min, min_spread * v_max): exactly min-max when the
    entries spread by more than ``min_spread`` of the maximum; a (nearly) flat eigenvector, i.e.
    every correspondence in the main cluster, maps to ~1 instead of amplified rounding noise.
    Invalid entries are moved to the end and set to 0. Differentiable (sort is a gather).
    """
    keyed = torch.where(valid, v, torch.full_like(v, -1.0))
    v_sorted, order = torch.sort(keyed, dim=1, descending=True)
    valid_sorted = torch.gather(valid, 1, order)
    vmax = v_sorted[:, :1]
    vmin = torch.where(valid_sorted, v_sorted, vmax).amin(1, keepdim=True)
    spread = torch.maximum(vmax - vmin, min_spread * vmax).clamp(min=1e-12)
    out = 1.0 - (vmax - v_sorted) / spread
    return out * valid_sorted.to(v.dtype)
