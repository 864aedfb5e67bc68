"""SpectralGV: spectral geometric verification of correspondences on one keypoint level.

The verification is the paper's handcrafted SpectralGV (no learning in it). What it matches:
with weights that have the local context head (``model.local_context``, the shipped file) the
keypoints are the octant centroids of level ``sgv.level`` and their features the head's
yaw-invariant description of the level-0 centroids around them (model/local_context.py,
computed from what a map entry stores, memoised per entry); otherwise (``sgv.features:
octree``, or older weights) the backbone's own features of that level.

Every query octant is matched to its nearest candidate octant in (per-point L2-normalised)
feature space; the length-consistency matrix M of these n correspondences (threshold d) gives the
leading eigenvector v by power iteration, and the fitness is the spectral score v^T M v / n in
[0, 1] (Vidanapathirana et al. 2023). Differences from the reference port: features are normalised
per point (the reference normalises across points, digest section 9.8) and the point cap keeps a
coordinate-hashed, order-independent subset instead of the first n octants in Morton order.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.weak import WeakIdKeyDictionary

from hotfloc_core.config import SGVConfig
from hotfloc_core.errors import ConfigError
from hotfloc_core.rerank.scores import check_lengths, finite_scores, order_by_score
from hotfloc_core.rerank.spectral import (
    capped_concat,
    cluster_offset,
    consistency_matrix,
    coordinate_subset,
    leading_eigenvector,
    spectral_score,
)
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)


def nearest_feature_matches(fq: torch.Tensor, fp: torch.Tensor,
                            buf: torch.Tensor | None = None) -> torch.Tensor:
    """Index (n,) int64 of each query octant's nearest candidate octant by cosine similarity.

    fq (n, C), fp (N, C) with N >= 1, both L2-normalised per point; buf: optional flat float32
    scratch of >= n * N elements for the similarity matrix.
    """
    # max(...).indices: ~2.5x faster than argmax on CPU (torch 2.13); ties may differ.
    if buf is None:
        return (fq @ fp.t()).max(dim=1).indices
    out = buf[:len(fq) * len(fp)].view(len(fq), len(fp))
    return torch.mm(fq, fp.t(), out=out).max(dim=1).indices


def sgv_fitness(q_xyz: torch.Tensor, q_feat: torch.Tensor,
                candidates: list[tuple[torch.Tensor, torch.Tensor]], d_thresh_m: float,
                power_iterations: int, offset_sigma_m: float = 0.0) -> torch.Tensor:
    """Spectral fitness (B,) in [0, 1] of B candidates against one query.

    q_xyz (n, 3) metres query frame, q_feat (n, C); candidates: B pairs (xyz (N_b, 3) metres
    candidate frame, feats (N_b, C)). An empty query or candidate scores 0.
    ``offset_sigma_m`` > 0: the score is multiplied by exp(-o^2 / (2 sigma^2)), o the
    horizontal offset between the two places implied by the main cluster (``cluster_offset``):
    a consistent match to a neighbouring place a few metres away counts less than one to the
    same place. 0 = the paper's score.
    """
    n = int(q_xyz.shape[0])
    if n == 0 or not candidates:
        return q_xyz.new_zeros(len(candidates))
    fq = F.normalize(q_feat, dim=-1)
    buf = q_xyz.new_empty(n * max(len(c[0]) for c in candidates))
    corr_p = q_xyz.new_zeros((len(candidates), n, 3))                         # (B, n, 3)
    valid = torch.zeros((len(candidates), n), dtype=torch.bool, device=q_xyz.device)
    for b, (p_xyz, p_feat) in enumerate(candidates):
        if len(p_xyz):
            corr_p[b] = p_xyz[nearest_feature_matches(fq, F.normalize(p_feat, dim=-1), buf)]
            valid[b] = True
    # M^T (bit for bit); the power iteration's products run as row-vector GEMMs (faster on
    # CPU; equal to the plain layout up to float rounding, which is CPU-dependent)
    m = consistency_matrix(q_xyz[None], corr_p, d_thresh_m, valid, transposed=True)
    v = leading_eigenvector(m, valid, power_iterations, transposed=True)
    score = spectral_score(m, v, valid, transposed=True)
    if offset_sigma_m > 0:
        offset = cluster_offset(q_xyz[None], corr_p, v, valid)
        score = score * torch.exp(-offset.square() / (2.0 * offset_sigma_m ** 2))
    return score


def capped_keypoints(kp_xyz: torch.Tensor, max_points: int) -> torch.Tensor:
    """The keypoints SpectralGV keeps of one cloud: (min(K, max_points), 3) float32 metres,
    the order-independent ``coordinate_subset``."""
    kp = kp_xyz.float()
    return kp[coordinate_subset(kp, max_points)]


def keypoint_features(head: torch.nn.Module, kp_xyz: torch.Tensor, ctx_xyz: torch.Tensor,
                      max_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The capped keypoints (n, 3) of one cloud and the local context head's features (n, D)
    of them, given that cloud's level-0 centroids ctx_xyz (N, 3) float32 metres."""
    kp = capped_keypoints(kp_xyz, max_points)
    return kp, head(kp, ctx_xyz.float())


class SGVReranker:
    """SpectralGV re-ranker on level ``level`` (0 = finest): keypoint features from the local
    context head ``local_context`` when given, else the backbone's features of that level.

    ``rerank`` orders by fitness x max(retrieval cosine, 0) ^ ``retrieval_exponent`` (0 = the
    fitness alone): the descriptor's similarity as a prior against a consistent cluster found
    by chance at a far place (forests repeat)."""

    name = 'sgv'

    def __init__(self, level: int = 1, d_thresh_m: float = 1.6, max_points: int = 512,
                 power_iterations: int = 5, device: str | torch.device = 'cpu',
                 candidate_chunk: int = 4, local_context: torch.nn.Module | None = None,
                 offset_sigma_m: float = 3.0, retrieval_exponent: float = 3.0):
        self.level = int(level)
        self.retrieval_exponent = float(retrieval_exponent)
        self.offset_sigma_m = float(offset_sigma_m)
        self.d_thresh_m = float(d_thresh_m)
        self.max_points = int(max_points)
        self.power_iterations = int(power_iterations)
        self.device = torch.device(device)
        self.candidate_chunk = max(1, int(candidate_chunk))
        self.local_context = local_context
        self._memo = WeakIdKeyDictionary()     # candidate level-0 object -> (key, xyz, feats)
        self._memo_lock = threading.Lock()

    @classmethod
    def from_config(cls, cfg: SGVConfig, device: str | torch.device = 'cpu',
                    local_context: torch.nn.Module | None = None) -> SGVReranker:
        d = cfg.d_thresh_m if local_context is None else cfg.local_context_d_thresh_m
        return cls(cfg.level, d, cfg.max_points, cfg.power_iterations, device,
                   local_context=local_context, offset_sigma_m=cfg.offset_sigma_m,
                   retrieval_exponent=cfg.retrieval_exponent)

    def _local(self, levels: list[LevelFeatures], memoise: bool
               ) -> tuple[torch.Tensor, torch.Tensor]:
        head = self.local_context
        key = (self.level, self.max_points, tuple(p._version for p in head.parameters()))
        if memoise:
            with self._memo_lock:
                hit = self._memo.get(levels[0])
            if hit is not None and hit[0] == key:
                return hit[1], hit[2]
        kp, ctx = self._level(levels).xyz, levels[0].xyz.to(self.device)
        xyz, feats = keypoint_features(head, kp, ctx, self.max_points)
        if memoise:
            with self._memo_lock:
                self._memo[levels[0]] = (key, xyz, feats)
        return xyz, feats

    def _fitness(self, q_xyz: torch.Tensor, q_feat: torch.Tensor,
                 capped: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """sgv_fitness of every candidate, ``candidate_chunk`` at a time."""
        return torch.cat([sgv_fitness(q_xyz, q_feat, capped[i:i + self.candidate_chunk],
                                      self.d_thresh_m, self.power_iterations,
                                      self.offset_sigma_m)
                          for i in range(0, len(capped), self.candidate_chunk)])

    def _level(self, levels: list[LevelFeatures]) -> LevelFeatures:
        if self.level >= len(levels):
            raise ConfigError(f'sgv.level: {self.level} but the clouds have '
                              f'{len(levels)} levels')
        return levels[self.level].to(self.device)

    def scores(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]]) -> torch.Tensor:
        """Fitness (k,) float32 in [0, 1] of every candidate, in input order."""
        if not candidate_levels_list:
            return torch.zeros(0)
        with torch.no_grad():
            if self.local_context is not None:
                q_xyz, q_feat = self._local(query_levels, memoise=False)
                capped = [self._local(c, memoise=True) for c in candidate_levels_list]
            else:
                q_xyz, q_feat, _ = capped_concat([self._level(query_levels)], self.max_points)
                p_xyz, p_feat, counts = capped_concat(
                    [self._level(c) for c in candidate_levels_list], self.max_points)
                capped = list(zip(torch.split(p_xyz, counts), torch.split(p_feat, counts)))
            return self._fitness(q_xyz, q_feat, capped)

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        retrieval = check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        scores = finite_scores(
            self.scores(query_levels, candidate_levels_list).double().cpu().numpy(), self.name)
        if self.retrieval_exponent > 0:
            prior = np.clip(np.nan_to_num(retrieval, nan=0.0), 0.0, 1.0)
            scores = scores * prior ** self.retrieval_exponent
        return order_by_score(scores, retrieval), scores
