"""SpectralGV: handcrafted spectral geometric verification on one feature level (no learning).

Every query octant is matched to its nearest candidate octant in (per-point L2-normalised)
feature space; the length-consistency matrix M of these n correspondences (threshold d) gives the
leading eigenvector v by power iteration, and the fitness is the spectral score v^T M v / n in
[0, 1] (Vidanapathirana et al. 2023). Differences from the reference port: features are normalised
per point (the reference normalises across points, digest section 9.8) and the point cap keeps a
coordinate-hashed, order-independent subset instead of the first n octants in Morton order.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F

from hotfloc_core.config import SGVConfig
from hotfloc_core.errors import ConfigError
from hotfloc_core.rerank.base import _check_lengths, order_by_score
from hotfloc_core.rerank.spectral import (
    consistency_matrix,
    coordinate_subset,
    leading_eigenvector,
    spectral_score,
)
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)


def nearest_feature_matches(q_feat: torch.Tensor, p_feat: torch.Tensor) -> torch.Tensor:
    """Index (n,) int64 of each query octant's nearest candidate octant by cosine similarity.

    q_feat (n, C), p_feat (N, C) with N >= 1; features are L2-normalised per point.
    """
    sim = F.normalize(q_feat, dim=-1) @ F.normalize(p_feat, dim=-1).t()      # (n, N)
    return sim.argmax(dim=1)


def sgv_fitness(q_xyz: torch.Tensor, q_feat: torch.Tensor,
                candidates: list[tuple[torch.Tensor, torch.Tensor]], d_thresh_m: float,
                power_iterations: int) -> torch.Tensor:
    """Spectral fitness (B,) in [0, 1] of B candidates against one query.

    q_xyz (n, 3) metres query frame, q_feat (n, C); candidates: B pairs (xyz (N_b, 3) metres
    candidate frame, feats (N_b, C)). An empty query or candidate scores 0.
    """
    n = int(q_xyz.shape[0])
    if n == 0 or not candidates:
        return q_xyz.new_zeros(len(candidates))
    corr_p = q_xyz.new_zeros((len(candidates), n, 3))                         # (B, n, 3)
    valid = torch.zeros((len(candidates), n), dtype=torch.bool, device=q_xyz.device)
    for b, (p_xyz, p_feat) in enumerate(candidates):
        if len(p_xyz):
            corr_p[b] = p_xyz[nearest_feature_matches(q_feat, p_feat)]
            valid[b] = True
    corr_q = q_xyz[None].expand(len(candidates), -1, -1)
    m = consistency_matrix(corr_q, corr_p, d_thresh_m, valid)                # (B, n, n)
    v = leading_eigenvector(m, valid, power_iterations)
    return spectral_score(m, v, valid)


class SGVReranker:
    """SpectralGV re-ranker on level ``level`` (0 = finest) of the backbone's local features."""

    name = 'sgv'

    def __init__(self, level: int = 0, d_thresh_m: float = 1.6, max_points: int = 512,
                 power_iterations: int = 5, device: str | torch.device = 'cpu',
                 candidate_chunk: int = 4):
        self.level = int(level)
        self.d_thresh_m = float(d_thresh_m)
        self.max_points = int(max_points)
        self.power_iterations = int(power_iterations)
        self.device = torch.device(device)
        self.candidate_chunk = max(1, int(candidate_chunk))

    @classmethod
    def from_config(cls, cfg: SGVConfig, device: str | torch.device = 'cpu') -> SGVReranker:
        return cls(cfg.level, cfg.d_thresh_m, cfg.max_points, cfg.power_iterations, device)

    def _capped(self, levels: list[LevelFeatures]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.level >= len(levels):
            raise ConfigError(f'sgv.level: {self.level} but the clouds have '
                              f'{len(levels)} levels')
        lv = levels[self.level]
        keep = coordinate_subset(lv.xyz, self.max_points)
        return (lv.xyz[keep].float().to(self.device), lv.feats[keep].float().to(self.device))

    def scores(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]]) -> torch.Tensor:
        """Fitness (k,) float32 in [0, 1] of every candidate, in input order."""
        q_xyz, q_feat = self._capped(query_levels)
        capped = [self._capped(c) for c in candidate_levels_list]
        out = []
        with torch.no_grad():
            for i in range(0, len(capped), self.candidate_chunk):
                out.append(sgv_fitness(q_xyz, q_feat, capped[i:i + self.candidate_chunk],
                                       self.d_thresh_m, self.power_iterations))
        return torch.cat(out) if out else torch.zeros(0)

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        retrieval = _check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        scores = self.scores(query_levels, candidate_levels_list).double().cpu().numpy()
        return order_by_score(scores, retrieval), scores
