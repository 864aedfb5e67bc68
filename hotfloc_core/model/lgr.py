"""Weighted Kabsch (Procrustes) and local-to-global registration (LGR, GeoTransformer style).

Convention: ``src`` points are query body-frame points, ``dst`` candidate body-frame points; the
returned transforms are ``T_dst_src`` (4x4 float64) with ``dst ~= R @ src + t``. All math runs in
float64 on the device of the inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hotfloc_core.config import LGR_HYPOTHESES
from hotfloc_core.rerank.spectral import consistency_matrix, leading_eigenvector

# Power-iteration steps of the spectral hypothesis (as SGV's default; the cluster is stable).
SPECTRAL_ITERATIONS = 10
# Correspondences in the spectral hypothesis' (M, M) matrix at most, the strongest by weight:
# validation had 1100-1500 per registration, dense held-out forests ~2000; 800 and 2000 gave
# the same results within one query (docs/evaluation.md "Spectral hypothesis"); the dense
# forests' spectral step went from 11 to 4 ms per registration.
SPECTRAL_MAX_CORRESPONDENCES = 800
# The levelled refinement applies when the 6-DoF pose and the two ground normals disagree by
# this much (deg): below 2 deg the normals (~0.7 deg median error, p90 1.8) are no better than
# the correspondences (oracle features: median RRE 0.12 deg 6-DoF, 0.69 levelled); above 10
# deg a normal or the pose is wrong. 60 `bench/register.py` pairs: head alone 0.83 -> 0.92.
LEVELLING_WINDOW_DEG = (2.0, 10.0)


def _kabsch_from_moments(src_centroid: torch.Tensor, dst_centroid: torch.Tensor,
                         cross_cov: torch.Tensor) -> torch.Tensor:
    """(…, 3) centroids and (…, 3, 3) H = sum w (s - cs)(d - cd)^T -> (…, 4, 4) T_dst_src."""
    U, _, Vh = torch.linalg.svd(cross_cov)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = V @ D @ U.transpose(-1, -2)
    t = dst_centroid - (R @ src_centroid[..., None])[..., 0]
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def weighted_kabsch(src: torch.Tensor, dst: torch.Tensor,
                    w: torch.Tensor | None = None) -> torch.Tensor:
    """Closed-form argmin_{R,t} sum_i w_i ||R src_i + t - dst_i||^2.

    src, dst: (…, N, 3) paired points (metres); w: (…, N) non-negative weights (default uniform).
    Returns (…, 4, 4) float64 T_dst_src (proper rotation, det +1). All-zero weights give uniform.
    """
    src = src.to(torch.float64)
    dst = dst.to(torch.float64)
    if w is None:
        w = torch.ones(src.shape[:-1], dtype=torch.float64, device=src.device)
    w = w.to(torch.float64)
    w_sum = w.sum(-1, keepdim=True)
    w = torch.where(w_sum > 0, w / w_sum.clamp(min=1e-300), torch.full_like(w, 1.0 / w.shape[-1]))
    cs = (w[..., None] * src).sum(-2)
    cd = (w[..., None] * dst).sum(-2)
    H = ((src - cs[..., None, :]) * w[..., None]).transpose(-1, -2) @ (dst - cd[..., None, :])
    return _kabsch_from_moments(cs, cd, H)


def weighted_kabsch_dense(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted Kabsch over every (k, l) pair of two point sets, weighted by a matrix.

    src: (B, K, 3); dst: (B, L, 3); w: (B, K, L) weight of pair (src k, dst l), zero = unused.
    Returns (B, 4, 4) float64 T_dst_src. Equivalent to ``weighted_kabsch`` on the K*L flattened
    pairs but costs O(K L) instead of materialising them.
    """
    return _dense_full(*_dense_centroids(src, dst, w))


def _dense_full(src, dst, w, cs, cd) -> torch.Tensor:
    """``weighted_kabsch_dense`` from the output of ``_dense_centroids``."""
    H = (src - cs[:, None]).transpose(1, 2) @ w @ (dst - cd[:, None])
    return _kabsch_from_moments(cs, cd, H)


def _dense_centroids(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor):
    """float64 src (B, K, 3), dst (B, L, 3), w (B, K, L) normalised per batch, and the weighted
    centroids cs, cd (B, 3) of the dense Kabsch variants."""
    src = src.to(torch.float64)
    dst = dst.to(torch.float64)
    w = w.to(torch.float64)
    w = w / w.sum((1, 2), keepdim=True).clamp(min=1e-300)
    cs = (w.sum(2)[..., None] * src).sum(1)
    cd = (w.sum(1)[..., None] * dst).sum(1)
    return src, dst, w, cs, cd


def weighted_yaw_kabsch_dense(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor
                              ) -> torch.Tensor:
    """As ``weighted_kabsch_dense`` but the rotation is about z only (x, y, z, yaw: 4 DoF).

    The closed-form 2-D Procrustes yaw of the weighted xy cross-covariance; the translation
    maps the weighted source centroid onto the target one. For gravity-aligned-ish frames:
    a small patch constrains yaw far better than a full 3-D rotation.
    """
    return _dense_yaw(*_dense_centroids(src, dst, w))


def _dense_yaw(src, dst, w, cs, cd) -> torch.Tensor:
    """``weighted_yaw_kabsch_dense`` from the output of ``_dense_centroids``."""
    H = (src - cs[:, None])[..., :2].transpose(1, 2) @ w @ (dst - cd[:, None])[..., :2]
    return _yaw_from_moments(cs, cd, H)


def _yaw_from_moments(src_centroid: torch.Tensor, dst_centroid: torch.Tensor,
                      cross_cov_xy: torch.Tensor) -> torch.Tensor:
    """(B, 3) centroids and (B, 2, 2) xy H = sum w (s - cs)(d - cd)^T -> (B, 4, 4) float64
    T_dst_src rotating about z only (the closed-form 2-D Procrustes yaw)."""
    H = cross_cov_xy
    yaw = torch.atan2(H[:, 0, 1] - H[:, 1, 0], H[:, 0, 0] + H[:, 1, 1])
    c, s_ = torch.cos(yaw), torch.sin(yaw)
    T = torch.zeros(H.shape[0], 4, 4, dtype=torch.float64, device=H.device)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s_, s_, c
    T[:, 2, 2] = 1.0
    T[:, 3, 3] = 1.0
    T[:, :3, 3] = dst_centroid - (T[:, :3, :3] @ src_centroid[..., None])[..., 0]
    return T


def weighted_yaw_kabsch(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """As ``weighted_kabsch`` with the rotation about z only (4 DoF: yaw + translation).

    src, dst: (N, 3) paired points (metres); w: (N,) non-negative weights (not all zero).
    Returns (4, 4) float64 T_dst_src.
    """
    src, dst, w = src.to(torch.float64), dst.to(torch.float64), w.to(torch.float64)
    w = w / w.sum().clamp(min=1e-300)
    cs, cd = (w[:, None] * src).sum(0), (w[:, None] * dst).sum(0)
    H = ((src - cs)[:, :2] * w[:, None]).T @ (dst - cd)[:, :2]
    return _yaw_from_moments(cs[None], cd[None], H[None])[0]


def levelled_yaw_kabsch(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor,
                        levelling: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Weighted Kabsch with the tilt fixed by two ground normals: (4, 4) float64 T_dst_src.

    levelling: (A_src, A_dst) (3, 3) float64 rotations taking each frame's ground normal to +z
    (``ground.levelling_rotation``); yaw and translation are fitted between the levelled point
    sets, so T maps the source ground normal exactly onto the destination one.
    """
    a_src, a_dst = levelling
    L_src = torch.eye(4, dtype=torch.float64, device=src.device)
    L_dst = L_src.clone()
    L_src[:3, :3], L_dst[:3, :3] = a_src, a_dst
    T_lev = weighted_yaw_kabsch(src.to(torch.float64) @ a_src.T, dst.to(torch.float64) @ a_dst.T,
                                w)
    return L_dst.T @ T_lev @ L_src


def tilt_disagreement_deg(T: torch.Tensor, levelling: tuple[torch.Tensor, torch.Tensor]
                          ) -> float:
    """Angle (deg) between T's image of the source ground normal and the destination one."""
    a_src, a_dst = levelling
    n_src, n_dst = a_src[2], a_dst[2]       # A^T z: row 2 of A is the normal it levels
    cos = float((T[:3, :3].to(torch.float64) @ n_src) @ n_dst)
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def transform_points(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Apply (…, 4, 4) T to (…, N, 3) points (float64 result)."""
    T = T.to(torch.float64)
    return pts.to(torch.float64) @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def squared_residuals(T: torch.Tensor, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """||R src + t - dst||^2 for (4, 4) or (H, 4, 4) T and (M, 3) pairs -> (M,) or (H, M) float64.

    Expanded as |s|^2 + |d|^2 + |t|^2 + 2 (R^T t).s - 2 t.d - 2 vec(R).vec(d s^T): one
    (H, 15) x (15, M) GEMM instead of H batched point transforms (many hypotheses are cheap)."""
    return residuals_from_terms(T, residual_terms(src, dst))


def residual_terms(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The per-pair part of ``squared_residuals``: basis (15, M) and |s|^2 + |d|^2 (1, M),
    float64; compute once for many transforms of the same pairs."""
    src = src.to(torch.float64)
    dst = dst.to(torch.float64)
    basis = torch.cat([src, dst, (dst[:, :, None] * src[:, None, :]).reshape(-1, 9)], 1)
    return basis.T, ((src ** 2).sum(1) + (dst ** 2).sum(1))[None]


def residuals_from_terms(T: torch.Tensor, terms: tuple[torch.Tensor, torch.Tensor]
                         ) -> torch.Tensor:
    """``squared_residuals`` from ``residual_terms(src, dst)`` (the same values)."""
    basis_t, sq = terms
    single = T.dim() == 2
    T = T.to(torch.float64).reshape(-1, 4, 4)
    R, t = T[:, :3, :3], T[:, :3, 3]
    coef = torch.cat([2.0 * (R.transpose(1, 2) @ t[..., None])[..., 0], -2.0 * t,
                      -2.0 * R.reshape(-1, 9)], 1)  # (H, 15)
    res = coef @ basis_t + sq + (t ** 2).sum(1)[:, None]
    res = res.clamp(min=0.0)
    return res[0] if single else res


def dense_hypotheses(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor,
                     hypotheses: str) -> torch.Tensor:
    """The ``hypotheses`` kind's dense Kabsch transforms of B weighted point-set pairs.

    src (B, K, 3), dst (B, L, 3), w (B, K, L) as ``weighted_kabsch_dense``. Returns (B, 4, 4)
    float64 for 'full' (6-DoF) or 'yaw' (4-DoF), (2B, 4, 4) for 'both' (full ones first).
    """
    solvers = {'full': (_dense_full,), 'yaw': (_dense_yaw,),
               'both': (_dense_full, _dense_yaw)}[hypotheses]
    moments = _dense_centroids(src, dst, w)     # shared by both kinds
    return torch.cat([solve(*moments) for solve in solvers])


def spectral_hypotheses(src: torch.Tensor, dst: torch.Tensor, sigma_m: float, top: int,
                        hypotheses: str = 'full',
                        weights: torch.Tensor | None = None) -> torch.Tensor:
    """Hypotheses from the most length-consistent cluster of the whole correspondence set.

    src, dst: (M, 3) paired points (metres). The leading eigenvector of the pairwise
    length-consistency matrix (``rerank.spectral.consistency_matrix``, sigma ``sigma_m``) ranks
    the correspondences; Kabsch on its ``top`` strongest gives one transform per
    ``hypotheses`` kind ('full', 'yaw' or both). Patch hypotheses see one patch's
    correspondences; this one sees the global geometry, which the correct ones share and the
    wrong ones do not. More than SPECTRAL_MAX_CORRESPONDENCES pairs: only that many with the
    largest ``weights`` (M,) (the first ones without weights) enter the (M, M) matrix.
    Returns (H, 4, 4) float64 (H = 0 when M < 3 or top < 3).
    """
    if int(src.shape[0]) > SPECTRAL_MAX_CORRESPONDENCES:
        keep = (torch.topk(weights, SPECTRAL_MAX_CORRESPONDENCES).indices if weights is not None
                else torch.arange(SPECTRAL_MAX_CORRESPONDENCES, device=src.device))
        src, dst = src[keep], dst[keep]
    n = int(src.shape[0])
    if n < 3 or top < 3:
        return torch.zeros(0, 4, 4, dtype=torch.float64, device=src.device)
    q, p = src.to(torch.float32)[None], dst.to(torch.float32)[None]
    valid = torch.ones(1, n, dtype=torch.bool, device=src.device)
    v = leading_eigenvector(consistency_matrix(q, p, sigma_m, valid), valid,
                            SPECTRAL_ITERATIONS)[0]
    sel = torch.topk(v, min(top, n)).indices
    pairing = torch.eye(len(sel), dtype=torch.float64, device=src.device)[None]  # i <-> i
    return dense_hypotheses(src[sel][None], dst[sel][None], pairing, hypotheses)


@dataclass
class LGRResult:
    """Output of ``local_to_global``.

    T_dst_src: (4, 4) float64. src, dst: (M, 3) float64 global correspondence set; weights (M,)
    float64 confidences; inliers (M,) bool under the final transform (residual < tau_a);
    num_hypotheses: patches that proposed a transform; alternatives: (A, 4, 4) float64 the
    runner-up hypotheses by global inlier count, best first, unrefined (A <= ``alternatives``
    of ``local_to_global``; starting points for a refinement that may recover a wrong winner);
    levelled: the final refinement fixed the tilt by the ground normals (``levelling``).
    """

    T_dst_src: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    weights: torch.Tensor
    inliers: torch.Tensor
    num_hypotheses: int
    alternatives: torch.Tensor | None = None
    levelled: bool = False


def local_to_global(src_patches: torch.Tensor, dst_patches: torch.Tensor,
                    corr_weights: torch.Tensor, acceptance_radius_m: float,
                    correspondence_threshold: int = 3, refinement_steps: int = 5,
                    hypothesis_chunk: int = 128, hypotheses: str = 'full',
                    alternatives: int = 8, spectral_top: int = 0,
                    levelling: tuple[torch.Tensor, torch.Tensor] | None = None
                    ) -> LGRResult:
    """Local-to-global registration over B patch pairs.

    src_patches: (B, K, 3) query patch points; dst_patches: (B, L, 3) candidate patch points
    (metres, padded entries arbitrary); corr_weights: (B, K, L) confidence of each selected fine
    correspondence, 0 where not selected. Every patch with >= ``correspondence_threshold``
    correspondences proposes a weighted-Kabsch transform (``hypotheses``: 'full' 6-DoF,
    'yaw' rotation about z only, 'both' one of each per patch); the one with most global inliers
    (residual < ``acceptance_radius_m`` over all correspondences) wins and is refined
    ``refinement_steps`` times on its inliers (weights = confidence x inlier).
    ``spectral_top`` > 0 adds the ``spectral_hypotheses`` of the whole set (its ``top``
    most consistent correspondences, sigma = ``acceptance_radius_m``) to the competition.
    ``levelling`` = (A_src, A_dst), the ground levelling rotations of both clouds
    (``ground.levelling_rotation``): when the 6-DoF pose tilts the source ground away from the
    destination's by an angle inside ``LEVELLING_WINDOW_DEG``, ``refinement_steps`` more steps
    follow with the tilt fixed by the two normals (``levelled_yaw_kabsch``). The head's
    rotation error is mostly tilt; this removes most of it (docs/performance.md).
    Without correspondences the result is the identity with an empty set.
    """
    dev = src_patches.device
    cw = corr_weights.detach()
    selected = cw > 0                    # (B, K, L); float64 only for the selected entries
    # flat nonzero + unravel: the same (row-major) order as a 3-D nonzero, half its cost
    b_idx, k_idx, l_idx = torch.unravel_index(torch.nonzero(selected.view(-1))[:, 0],
                                              selected.shape)
    src = src_patches.detach().to(torch.float64)[b_idx, k_idx]
    dst = dst_patches.detach().to(torch.float64)[b_idx, l_idx]
    weights = cw[b_idx, k_idx, l_idx].to(torch.float64)
    eye = torch.eye(4, dtype=torch.float64, device=dev)
    if weights.numel() == 0:
        return LGRResult(eye, src, dst, weights, torch.zeros(0, dtype=torch.bool, device=dev), 0)

    tau2 = float(acceptance_radius_m) ** 2
    terms = residual_terms(src, dst)      # shared by every hypothesis and refinement step
    counts = torch.bincount(b_idx, minlength=int(cw.shape[0]))   # = selected.sum((1, 2))
    proposing = torch.nonzero(counts >= correspondence_threshold, as_tuple=True)[0]
    if hypotheses not in LGR_HYPOTHESES:
        raise ValueError(f"hypotheses '{hypotheses}' is not one of {list(LGR_HYPOTHESES)}")
    if proposing.numel() > 0:
        hyps = dense_hypotheses(src_patches[proposing], dst_patches[proposing],
                                cw[proposing].to(torch.float64), hypotheses)
        if spectral_top > 0:
            hyps = torch.cat([hyps, spectral_hypotheses(src, dst, acceptance_radius_m,
                                                        spectral_top, hypotheses, weights)])
        counts = torch.cat([(residuals_from_terms(hyps[s:s + hypothesis_chunk], terms)
                             < tau2).sum(1) for s in range(0, hyps.shape[0], hypothesis_chunk)])
        # Best first; ties keep the earlier hypothesis (torch.argmax's choice).
        order = torch.sort(-counts, stable=True).indices
        T = hyps[order[0]]
        runners_up = hyps[order[1:1 + alternatives]]
    else:
        T = weighted_kabsch(src, dst, weights)
        runners_up = torch.zeros(0, 4, 4, dtype=torch.float64, device=dev)

    def refine(T: torch.Tensor, solve) -> torch.Tensor:
        """``refinement_steps`` re-solves on the inliers of the current T (>= 3 needed)."""
        for _ in range(refinement_steps):
            inl = residuals_from_terms(T, terms) < tau2
            if int(inl.sum()) < 3:
                break
            T = solve(src, dst, weights * inl)
        return T

    T = refine(T, weighted_kabsch)
    low, high = LEVELLING_WINDOW_DEG
    levelled = levelling is not None and low <= tilt_disagreement_deg(T, levelling) <= high
    if levelled:
        T = refine(T, lambda s, d, w: levelled_yaw_kabsch(s, d, w, levelling))
    inliers = residuals_from_terms(T, terms) < tau2
    return LGRResult(T, src, dst, weights, inliers, int(proposing.numel()), runners_up,
                     levelled)
