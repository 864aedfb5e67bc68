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
    PAD_SIMILARITY,
    consistency_matrix,
    coordinate_subset,
    leading_eigenvector,
    pad_stack,
    spectral_score,
)
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)


def sgv_fitness(q_xyz: torch.Tensor, q_feat: torch.Tensor, p_xyz: torch.Tensor,
                p_feat: torch.Tensor, p_mask: torch.Tensor, d_thresh_m: float,
                power_iterations: int) -> torch.Tensor:
    """Spectral fitness (B,) of B candidates against one query.

    q_xyz (n, 3) metres query frame, q_feat (n, C); p_xyz (B, N, 3) metres candidate frame,
    p_feat (B, N, C), p_mask (B, N) bool (False = padding).
    """
    b = p_xyz.shape[0]
    if q_xyz.shape[0] == 0:
        return q_xyz.new_zeros(b)
    fq = F.normalize(q_feat, dim=-1)
    fp = F.normalize(p_feat, dim=-1)
    sim = torch.matmul(fq, fp.transpose(1, 2))                                # (B, n, N)
    if not bool(p_mask.all()):
        sim = sim.masked_fill(~p_mask[:, None, :], PAD_SIMILARITY)
    j = sim.argmax(dim=2)                                                     # (B, n)
    corr_p = torch.gather(p_xyz, 1, j[:, :, None].expand(-1, -1, 3))         # (B, n, 3)
    corr_q = q_xyz[None].expand(b, -1, -1)
    valid = p_mask.any(1, keepdim=True).expand(-1, q_xyz.shape[0])
    m = consistency_matrix(corr_q, corr_p, d_thresh_m, valid)
    v = leading_eigenvector(m, valid, power_iterations)
    return spectral_score(m, v, valid)


class SGVReranker:
    """SpectralGV re-ranker on level ``level`` (0 = finest) of the backbone's local features."""

    name = 'sgv'

    def __init__(self, level: int = 0, d_thresh_m: float = 1.6, max_points: int = 1024,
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
                part = capped[i:i + self.candidate_chunk]
                p_xyz, p_mask = pad_stack([c[0] for c in part])
                p_feat, _ = pad_stack([c[1] for c in part])
                out.append(sgv_fitness(q_xyz, q_feat, p_xyz, p_feat, p_mask, self.d_thresh_m,
                                       self.power_iterations))
        return torch.cat(out) if out else torch.zeros(0)

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        retrieval = _check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        scores = self.scores(query_levels, candidate_levels_list).double().cpu().numpy()
        return order_by_score(scores, retrieval), scores
