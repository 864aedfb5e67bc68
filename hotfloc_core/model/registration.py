"""Coarse-to-fine registration head (HOTFLoc++ section "Coarse-to-Fine Registration").

Pipeline for one (query, candidate) pair, levels ordered fine -> coarse:
1. decoders: coarse = levels[-1] (superpoints) -> coarse_dim,
   fine = levels[fine_level] -> fine_dim;
2. Geometric Transformer on the superpoints, per-node L2 normalisation;
3. Gaussian correlation + dual normalisation, global top N_c superpoint pairs;
4. patches: fine octants per superpoint (octree parents or nearest centroid), fixed size + mask;
5. per patch pair, cost F_q F_p^T / sqrt(d_fine) -> Sinkhorn with learnable dustbin;
6. mutual top-k with confidence > gamma_z -> fine correspondences;
7. LGR: weighted Kabsch per patch, the hypothesis with most global inliers, refined N_r times
   (6-DoF), then N_r times more with the tilt fixed by both clouds' ground planes
   (``ground_levelling``; hotfloc_core.model.ground);
8. covariance from the inlier geometry.

``register(..., ideal=True)`` bypasses the learned layers (steps 1-2): the input features are used
as they are (coarse L2-normalised), which tests the geometric back end with oracle features.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from hotfloc_core.config import LGR_HYPOTHESES, REGISTRATION_INFERENCE_KEYS, RegistrationConfig
from hotfloc_core.errors import InputError, RegistrationError
from hotfloc_core.model.covariance import registration_covariance
from hotfloc_core.model.geotransformer import GeometricTransformer
from hotfloc_core.model.ground import ground_normal, levelling_rotation
from hotfloc_core.model.icp import FAILED_COVARIANCE
from hotfloc_core.model.layers import eval_mode
from hotfloc_core.model.lgr import (
    LGRResult,
    local_to_global,
    transform_points,
    weighted_kabsch,
)
from hotfloc_core.model.registration_matching import coarse_matches, fine_correspondence_weights
from hotfloc_core.model.registration_patches import Patches, build_patches, gather_padded
from hotfloc_core.model.sinkhorn import LearnableSinkhorn, log_sinkhorn
from hotfloc_core.types import LevelFeatures, RegistrationResult

# Keyword defaults of RegistrationHead: the config tree's (one source of defaults).
_CFG = RegistrationConfig()

# Patch-pair groups of ``fine_weights`` by the larger patch's member count (the rest: above).
PATCH_BUCKETS = (12, 24)

log = logging.getLogger(__name__)

__all__ = ['RegistrationHead', 'weighted_kabsch', 'local_to_global', 'log_sinkhorn']


@dataclass
class Matching:
    """Intermediate result of ``RegistrationHead.match``: the N_c superpoint pairs
    (idx_q, idx_p (n,) int64), both clouds' patches and the LGR output (fine correspondences,
    inliers, T_cand_query as ``lgr.T_dst_src``)."""

    idx_q: torch.Tensor
    idx_p: torch.Tensor
    patches_q: Patches
    patches_p: Patches
    lgr: LGRResult


def guided_pairs(xyz_q: torch.Tensor, xyz_p: torch.Tensor, T_cand_query: np.ndarray,
                 radius_m: float) -> torch.Tensor:
    """(Nq, Np) bool: coarse nodes xyz_q (Nq, 3) of the query and xyz_p (Np, 3) of the
    candidate (body frames, metres) within ``radius_m`` of each other under T_cand_query
    ((4, 4) float64)."""
    T = torch.as_tensor(np.asarray(T_cand_query, dtype=np.float64), device=xyz_q.device)
    moved = xyz_q.double() @ T[:3, :3].T + T[:3, 3]
    return torch.cdist(moved, xyz_p.double()) < radius_m


def fine_tree(xyz: torch.Tensor) -> cKDTree:
    """cKDTree of (n, 3) fine octant centroids (float64): the registration fitness, ICP and the
    yaw-flatness check search it (kept as ``'fine_tree'`` in a ``prepare`` dict)."""
    return cKDTree(xyz.detach().cpu().numpy().astype(np.float64))


def _decoder(in_dim: int, out_dim: int) -> nn.Module:
    """MLP(in -> 2 in -> out) with GELU (the reference's coarse / fine decoders)."""
    return nn.Sequential(nn.Linear(in_dim, 2 * in_dim), nn.GELU(), nn.Linear(2 * in_dim, out_dim))


class RegistrationHead(nn.Module):
    """Coarse-to-fine registration of a query against a candidate from their level features."""

    def __init__(self, level_dims: list[int], hidden_dim: int = _CFG.hidden_dim,
                 num_heads: int = _CFG.num_heads, blocks: list[str] | None = None,
                 sigma_d_m: float = _CFG.sigma_d_m, sigma_a_deg: float = _CFG.sigma_a_deg,
                 angle_k: int = _CFG.angle_k, coarse_dim: int = _CFG.coarse_dim,
                 fine_dim: int = _CFG.fine_dim,
                 num_correspondences: int = _CFG.num_correspondences,
                 patch_mode: str = _CFG.patch_mode, patch_size: int = _CFG.patch_size,
                 sinkhorn_iterations: int = _CFG.sinkhorn_iterations,
                 confidence_threshold: float = _CFG.confidence_threshold,
                 mutual_topk: int = _CFG.mutual_topk,
                 acceptance_radius_m: float = _CFG.acceptance_radius_m,
                 correspondence_threshold: int = _CFG.correspondence_threshold,
                 refinement_steps: int = _CFG.refinement_steps, fine_level: int = _CFG.fine_level,
                 matching_radius_m: float = _CFG.matching_radius_m,
                 positive_overlap: float = _CFG.positive_overlap,
                 num_gt_patches: int = _CFG.num_gt_patches, hypotheses: str = _CFG.hypotheses,
                 spectral_top: int = _CFG.spectral_top,
                 ground_levelling: bool = _CFG.ground_levelling) -> None:
        """Keyword defaults are ``RegistrationConfig()``'s (one source of defaults); ``blocks``
        None = the config's block list."""
        super().__init__()
        if hypotheses not in LGR_HYPOTHESES:
            raise RegistrationError(f"registration.hypotheses '{hypotheses}' is not one of "
                                    f'{list(LGR_HYPOTHESES)}')
        self.hypotheses = hypotheses
        self.spectral_top = int(spectral_top)
        self.ground_levelling = bool(ground_levelling)
        if len(level_dims) < 2:
            raise RegistrationError(f'registration needs >= 2 levels, got {len(level_dims)}')
        if not 0 <= fine_level < len(level_dims) - 1:
            raise RegistrationError(f'registration.fine_level {fine_level} must be below the '
                                    f'coarsest level {len(level_dims) - 1}')
        self.level_dims = list(level_dims)
        self.fine_level = int(fine_level)
        self.fine_dim = int(fine_dim)
        self.num_correspondences = int(num_correspondences)
        self.patch_mode = patch_mode
        self.patch_size = int(patch_size)
        self.confidence_threshold = float(confidence_threshold)
        self.mutual_topk = int(mutual_topk)
        self.acceptance_radius_m = float(acceptance_radius_m)
        self.correspondence_threshold = int(correspondence_threshold)
        self.refinement_steps = int(refinement_steps)
        self.matching_radius_m = float(matching_radius_m)
        self.positive_overlap = float(positive_overlap)
        self.num_gt_patches = int(num_gt_patches)
        self.coarse_decoder = _decoder(level_dims[-1], coarse_dim)
        self.fine_decoder = _decoder(level_dims[fine_level], fine_dim)
        self.transformer = GeometricTransformer(
            coarse_dim, hidden_dim, coarse_dim, num_heads,
            list(blocks or _CFG.blocks), sigma_d_m, sigma_a_deg, angle_k)
        self.optimal_transport = LearnableSinkhorn(sinkhorn_iterations)

    @classmethod
    def from_config(cls, cfg: RegistrationConfig, level_dims: list[int]) -> RegistrationHead:
        return cls(level_dims, hidden_dim=cfg.hidden_dim, num_heads=cfg.num_heads,
                   blocks=list(cfg.blocks), sigma_d_m=cfg.sigma_d_m, sigma_a_deg=cfg.sigma_a_deg,
                   angle_k=cfg.angle_k, coarse_dim=cfg.coarse_dim, fine_dim=cfg.fine_dim,
                   num_correspondences=cfg.num_correspondences, patch_mode=cfg.patch_mode,
                   patch_size=cfg.patch_size, sinkhorn_iterations=cfg.sinkhorn_iterations,
                   confidence_threshold=cfg.confidence_threshold, mutual_topk=cfg.mutual_topk,
                   acceptance_radius_m=cfg.acceptance_radius_m,
                   correspondence_threshold=cfg.correspondence_threshold,
                   refinement_steps=cfg.refinement_steps, fine_level=cfg.fine_level,
                   matching_radius_m=cfg.matching_radius_m, positive_overlap=cfg.positive_overlap,
                   num_gt_patches=cfg.num_gt_patches, hypotheses=cfg.hypotheses,
                   spectral_top=cfg.spectral_top, ground_levelling=cfg.ground_levelling)

    # ------------------------------------------------------------------ features
    def apply_inference_settings(self, cfg: RegistrationConfig,
                                 keys: tuple[str, ...] = REGISTRATION_INFERENCE_KEYS
                                 ) -> list[str]:
        """Take ``cfg``'s inference settings (of ``keys``, default all of
        ``REGISTRATION_INFERENCE_KEYS``: no tensor and no map entry depends on them) where they
        differ from this head's (a loaded weights file brings the values it was saved with);
        -> ``'key: old -> new'`` per change."""
        changed = []
        for key in keys:
            target, attr = (self.optimal_transport, 'iterations') \
                if key == 'sinkhorn_iterations' else (self, key)
            old, new = getattr(target, attr), getattr(cfg, key)
            if old != new:
                if key == 'hypotheses' and new not in LGR_HYPOTHESES:
                    raise RegistrationError(f"registration.hypotheses '{new}' is not one of "
                                            f'{list(LGR_HYPOTHESES)}')
                setattr(target, attr, type(old)(new))
                changed.append(f'{key}: {old} -> {new}')
        return changed

    def _check_levels(self, levels: list[LevelFeatures], name: str) -> None:
        if len(levels) != len(self.level_dims):
            raise InputError(f'{name}: expected {len(self.level_dims)} levels, got {len(levels)}')
        for s, lv in enumerate(levels):
            if len(lv) > 0 and int(lv.batch.max()) > 0:
                raise InputError(f'{name}: level {s} holds several clouds; pass one cloud '
                                 '(Encoding.cloud(b))')
        fine, coarse = levels[self.fine_level], levels[-1]
        if len(fine) < 3 or len(coarse) < 1:
            raise RegistrationError(f'{name}: too few octants (fine {len(fine)}, coarse '
                                    f'{len(coarse)})')

    def decode(self, query_levels: list[LevelFeatures], cand_levels: list[LevelFeatures],
               ideal: bool = False, cand_prepared: dict | None = None
               ) -> tuple[torch.Tensor, ...]:
        """Coarse (unit, (N, coarse_dim)) and fine ((n, fine_dim)) features of both clouds.

        Returns (coarse_q, coarse_p, fine_q, fine_p). ``ideal`` skips the learned layers;
        ``cand_prepared`` = ``prepare(cand_levels)`` (inference only).
        """
        cq, cp = query_levels[-1], cand_levels[-1]
        fq, fp = query_levels[self.fine_level], cand_levels[self.fine_level]
        if ideal:
            return (nn.functional.normalize(cq.feats.float(), dim=1),
                    nn.functional.normalize(cp.feats.float(), dim=1), fq.feats.float(),
                    fp.feats.float())
        if torch.is_grad_enabled() or self.training:
            coarse_q, coarse_p = self.transformer(cq.xyz, self.coarse_decoder(cq.feats), cp.xyz,
                                                  self.coarse_decoder(cp.feats))
            return coarse_q, coarse_p, self.fine_decoder(fq.feats), self.fine_decoder(fp.feats)
        ctx_q = self._query_context(query_levels)
        ctx_p = cand_prepared if cand_prepared is not None else self.prepare(cand_levels)
        coarse_q, coarse_p = self.transformer(cq.xyz, None, cp.xyz, None, prefix_q=ctx_q['prefix'],
                                              prefix_p=ctx_p['prefix'])
        return coarse_q, coarse_p, ctx_q['fine'], ctx_p['fine']

    @torch.no_grad()
    def prepare(self, levels: list[LevelFeatures]) -> dict:
        """The inference work that depends on one cloud only: {'prefix': transformer prefix
        (geometric embedding + leading self blocks), 'fine': fine features, 'patches'}; the
        first registration against it adds 'fine_tree' (cKDTree of the fine octants, for the
        fitness). Pass it as ``cand_prepared`` to reuse a map entry's preparation across
        queries."""
        self._check_levels(levels, 'cloud')
        with eval_mode(self):
            c, f = levels[-1], levels[self.fine_level]
            return {'prefix': self.transformer.prefix(c.xyz, self.coarse_decoder(c.feats)),
                    'fine': self.fine_decoder(f.feats), 'patches': self.patches(levels)}

    def _query_context(self, query_levels: list[LevelFeatures]) -> dict:
        """``prepare(query_levels)``, kept for the last query: registering one query against k
        candidates computes it once. The memo holds the level objects themselves, so a hit means
        the very same query."""
        # Parameter versions change with every in-place optimiser step: a memo made before
        # fine-tuning never survives it.
        version = tuple(p._version for p in self.parameters())
        memo = getattr(self, '_query_memo', None)
        if memo is not None and memo[2] == version and len(memo[0]) == len(query_levels) and all(
                a is b for a, b in zip(memo[0], query_levels)):
            return memo[1]
        ctx = self.prepare(query_levels)
        self._query_memo = (list(query_levels), ctx, version)
        return ctx

    def patches(self, levels: list[LevelFeatures]) -> Patches:
        """Fine-octant patches of every superpoint of one cloud (``patch_mode``)."""
        return build_patches(levels, self.fine_level, self.patch_size, self.patch_mode)

    def patch_assignment(self, fine_q: torch.Tensor, fine_p: torch.Tensor, index_q: torch.Tensor,
                         mask_q: torch.Tensor, index_p: torch.Tensor,
                         mask_p: torch.Tensor) -> torch.Tensor:
        """Sinkhorn log assignment (B, K + 1, K + 1) of B patch pairs given fine features
        (n, d) and patch index / mask rows (B, K)."""
        return self._assign(gather_padded(fine_q, index_q), gather_padded(fine_p, index_p),
                            mask_q, mask_p)

    def _assign(self, f_q: torch.Tensor, f_p: torch.Tensor, mask_q: torch.Tensor,
                mask_p: torch.Tensor) -> torch.Tensor:
        """``patch_assignment`` from the gathered patch features f_q (B, K, d), f_p (B, L, d)."""
        scores = f_q @ f_p.transpose(1, 2) / math.sqrt(f_q.shape[-1])
        return self.optimal_transport(scores, mask_q, mask_p)

    def fine_weights(self, fine_q: torch.Tensor, fine_p: torch.Tensor, index_q: torch.Tensor,
                     mask_q: torch.Tensor, index_p: torch.Tensor, mask_p: torch.Tensor,
                     buckets: tuple[int, ...] | None = None) -> torch.Tensor:
        """Selected fine correspondence weights (B, K, L) of B patch pairs (inference).

        Sinkhorn and the mutual top-k selection of each pair see only its real members (a
        prefix of each row of ``index`` / ``mask``), so the pairs are grouped by their larger
        patch (at most ``buckets[0]`` members, ``buckets[1]``, ..., the rest; default
        PATCH_BUCKETS) and each group runs on tensors cut to its own widest patches: the same
        weights (to float32 rounding and the per-group convergence stop of the Sinkhorn
        scaling) for a fraction of the padded (K + 1) x (L + 1) work, patches being mostly far
        below the widest one. The weights have the fine features' dtype.
        """
        buckets = PATCH_BUCKETS if buckets is None else buckets
        count_q, count_p = mask_q.sum(1), mask_p.sum(1)
        size = torch.maximum(count_q, count_p)
        out = torch.zeros(mask_q.shape + mask_p.shape[1:], dtype=fine_q.dtype,
                          device=fine_q.device)
        # padded once for all groups (``gather_padded`` per group would copy them each time)
        pad_q = torch.cat([fine_q, fine_q.new_zeros((1, fine_q.shape[1]))])
        pad_p = torch.cat([fine_p, fine_p.new_zeros((1, fine_p.shape[1]))])
        lo = 0
        for hi in (*buckets, max(mask_q.shape[1], mask_p.shape[1])):
            sel = torch.nonzero((size > lo) & (size <= hi), as_tuple=True)[0]
            lo = max(lo, hi)
            if sel.numel() == 0:
                continue
            kw, lw = int(count_q[sel].max()), int(count_p[sel].max())
            mq, mp = mask_q[sel, :kw], mask_p[sel, :lw]
            log_assign = self._assign(pad_q[index_q[sel, :kw]], pad_p[index_p[sel, :lw]], mq,
                                      mp)
            out[sel, :kw, :lw] = fine_correspondence_weights(
                log_assign, mq, mp, self.mutual_topk, self.confidence_threshold)
        return out

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def match(self, query_levels: list[LevelFeatures], cand_levels: list[LevelFeatures],
              ideal: bool = False, cand_prepared: dict | None = None,
              guide: np.ndarray | None = None, guide_radius_m: float = 6.0) -> Matching:
        """Coarse matches, patches and LGR for one pair (steps 1-7; see ``Matching``).

        ``guide``: (4, 4) float64 T_cand_query; only coarse node pairs within
        ``guide_radius_m`` of each other under it may match (pose-guided matching)."""
        self._check_levels(query_levels, 'query')
        self._check_levels(cand_levels, 'candidate')
        if not ideal and cand_prepared is None:     # once: decode and the patches share it
            cand_prepared = self.prepare(cand_levels)
        with eval_mode(self):
            coarse_q, coarse_p, fine_q, fine_p = self.decode(query_levels, cand_levels, ideal,
                                                             cand_prepared)
        ctx_q = None if ideal else self._query_context(query_levels)
        if ideal:
            pq, pp = self.patches(query_levels), self.patches(cand_levels)
        else:
            pq, pp = ctx_q['patches'], cand_prepared['patches']
        pair_mask = None if guide is None else guided_pairs(
            query_levels[-1].xyz, cand_levels[-1].xyz, guide, guide_radius_m)
        idx_q, idx_p, _ = coarse_matches(coarse_q, coarse_p, pq.valid, pp.valid,
                                         self.num_correspondences, pair_mask)
        fine_xyz_q = query_levels[self.fine_level].xyz
        fine_xyz_p = cand_levels[self.fine_level].xyz
        if idx_q.numel() == 0:
            empty = torch.zeros(0, pq.index.shape[1], pp.index.shape[1], device=fine_q.device)
            lgr = local_to_global(torch.zeros(0, pq.index.shape[1], 3, device=fine_q.device),
                                  torch.zeros(0, pp.index.shape[1], 3, device=fine_q.device),
                                  empty, self.acceptance_radius_m)
            return Matching(idx_q, idx_p, pq, pp, lgr)
        weights = self.fine_weights(fine_q, fine_p, pq.index[idx_q], pq.mask[idx_q],
                                    pp.index[idx_p], pp.mask[idx_p])
        levelling = None
        if self.ground_levelling:
            a_q = self._levelling(query_levels, ctx_q)
            a_p = self._levelling(cand_levels, cand_prepared)
            levelling = None if a_q is None or a_p is None else (a_q, a_p)
        lgr = local_to_global(gather_padded(fine_xyz_q, pq.index[idx_q]),
                              gather_padded(fine_xyz_p, pp.index[idx_p]), weights,
                              self.acceptance_radius_m, self.correspondence_threshold,
                              self.refinement_steps, hypotheses=self.hypotheses,
                              spectral_top=self.spectral_top, levelling=levelling)
        return Matching(idx_q, idx_p, pq, pp, lgr)

    def _levelling(self, levels: list[LevelFeatures], ctx: dict | None) -> torch.Tensor | None:
        """(3, 3) float64 rotation levelling the cloud's ground plane (``ground``), None if no
        reliable plane; kept in ``ctx`` (a ``prepare`` dict) when given."""
        if ctx is not None and 'ground' in ctx:
            return ctx['ground']
        xyz = levels[self.fine_level].xyz
        n = ground_normal(xyz)
        rot = None if n is None else torch.as_tensor(levelling_rotation(n), device=xyz.device)
        if ctx is not None:
            ctx['ground'] = rot
        return rot

    @torch.no_grad()
    def register(self, query_levels: list[LevelFeatures], cand_levels: list[LevelFeatures],
                 ideal: bool = False, cand_prepared: dict | None = None,
                 guide: np.ndarray | None = None,
                 guide_radius_m: float = 6.0) -> RegistrationResult:
        """Estimate T_cand_query for one pair (single clouds, batch index 0, any device).

        ``guide`` (4, 4) float64 T_cand_query: pose-guided matching (``match``); the result is
        marked ``guided``. Raises RegistrationError on degenerate input (too few octants),
        InputError on a wrong level count or batched levels. If fewer than 3 inliers survive,
        returns inlier_count 0, the identity and a 1e6 x I covariance.
        """
        lgr = self.match(query_levels, cand_levels, ideal, cand_prepared, guide,
                         guide_radius_m).lgr
        n_corr, n_in = int(lgr.weights.numel()), int(lgr.inliers.sum())
        if n_in < 3:
            return dataclasses.replace(self._failed(n_corr), guided=guide is not None)
        T = lgr.T_dst_src.cpu().numpy()
        tree = None
        if cand_prepared is not None:     # built once per prepared candidate, then reused
            tree = cand_prepared.get('fine_tree')
            if tree is None:
                tree = cand_prepared['fine_tree'] = fine_tree(cand_levels[self.fine_level].xyz)
        inl = lgr.inliers.cpu().numpy()
        src, dst = lgr.src.cpu().numpy(), lgr.dst.cpu().numpy()
        cov = registration_covariance(src[inl], dst[inl], T)
        return RegistrationResult(T_cand_query=T, inlier_count=n_in, inlier_ratio=n_in / n_corr,
                                  correspondences=n_corr,
                                  fitness=self._fitness(query_levels[self.fine_level].xyz,
                                                        cand_levels[self.fine_level].xyz,
                                                        lgr.T_dst_src, tree),
                                  covariance=cov, corr_query=src, corr_cand=dst,
                                  alternatives=None if lgr.alternatives is None
                                  else lgr.alternatives.cpu().numpy(),
                                  guided=guide is not None)

    @torch.no_grad()
    def diagnose(self, query_levels: list[LevelFeatures], cand_levels: list[LevelFeatures],
                 T_cand_query_gt: np.ndarray, ideal: bool = False) -> dict[str, float]:
        """Match quality against ground truth (the reference's PIR / IR metrics).

        Returns {'patch_inlier_ratio': share of the N_c superpoint pairs whose patches overlap
        (GT overlap > 0 at ``matching_radius_m``), 'inlier_ratio': share of fine correspondences
        within ``acceptance_radius_m`` under the GT transform, 'correspondences': count,
        'rte_m', 'rre_deg': errors of the estimate}.
        """
        from hotfloc_core.geometry import rre_deg, rte_m
        from hotfloc_core.model.registration_losses import node_overlaps

        m = self.match(query_levels, cand_levels, ideal)
        T = torch.as_tensor(np.asarray(T_cand_query_gt), dtype=torch.float64,
                            device=m.lgr.src.device)
        fine_q = transform_points(T, query_levels[self.fine_level].xyz).float()
        overlap = node_overlaps(fine_q, m.patches_q,
                                transform_points(T, query_levels[-1].xyz).float(),
                                cand_levels[self.fine_level].xyz, m.patches_p,
                                cand_levels[-1].xyz, self.matching_radius_m)
        pir = float((overlap[m.idx_q, m.idx_p] > 0).float().mean()) if m.idx_q.numel() else 0.0
        res = ((transform_points(T, m.lgr.src) - m.lgr.dst) ** 2).sum(-1)
        ir = float((res < self.acceptance_radius_m ** 2).double().mean()) if res.numel() else 0.0
        T_est = m.lgr.T_dst_src.cpu().numpy()
        T_gt = np.asarray(T_cand_query_gt, dtype=np.float64)
        return {'patch_inlier_ratio': pir, 'inlier_ratio': ir,
                'correspondences': float(res.numel()), 'rte_m': rte_m(T_est, T_gt),
                'rre_deg': rre_deg(T_est, T_gt)}

    def _fitness(self, xyz_q: torch.Tensor, xyz_p: torch.Tensor, T: torch.Tensor,
                 tree: cKDTree | None = None) -> float:
        """Fraction of query fine octants with a candidate octant within tau_a after T.

        ``tree``: ``prepare(cand_levels)['fine_tree']`` (built from xyz_p when None). The
        search stops at tau_a (farther neighbours count as misses either way)."""
        moved = transform_points(T, xyz_q).cpu().numpy()
        tree = fine_tree(xyz_p) if tree is None else tree
        dist, _ = tree.query(moved, k=1, distance_upper_bound=self.acceptance_radius_m)
        return float(np.mean(dist < self.acceptance_radius_m))

    @staticmethod
    def _failed(correspondences: int) -> RegistrationResult:
        log.debug('registration found < 3 inliers (%d correspondences)', correspondences)
        return RegistrationResult(T_cand_query=np.eye(4), inlier_count=0, inlier_ratio=0.0,
                                  correspondences=correspondences, fitness=0.0,
                                  covariance=np.eye(6) * FAILED_COVARIANCE)

    # ------------------------------------------------------------------ training
    def training_losses(self, query_levels: list[LevelFeatures], cand_levels: list[LevelFeatures],
                        T_cand_query_gt: torch.Tensor) -> dict[str, torch.Tensor]:
        """{'coarse': overlap-aware circle loss, 'fine': Sinkhorn NLL} for one pair (see
        ``registration_losses.registration_losses``)."""
        from hotfloc_core.model.registration_losses import registration_losses

        return registration_losses(self, query_levels, cand_levels, T_cand_query_gt)
