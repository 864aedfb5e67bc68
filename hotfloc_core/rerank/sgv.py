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
from hotfloc_core.rerank.scores import check_lengths, finite_scores, order_by_score
from hotfloc_core.rerank.spectral import (
    capped_concat,
    consistency_matrix,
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
                power_iterations: int) -> torch.Tensor:
    """Spectral fitness (B,) in [0, 1] of B candidates against one query.

    q_xyz (n, 3) metres query frame, q_feat (n, C); candidates: B pairs (xyz (N_b, 3) metres
    candidate frame, feats (N_b, C)). An empty query or candidate scores 0.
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
    return spectral_score(m, v, valid, transposed=True)


class SGVReranker:
    """SpectralGV re-ranker on level ``level`` (0 = finest) of the backbone's local features."""

    name = 'sgv'

    def __init__(self, level: int = 1, d_thresh_m: float = 1.6, max_points: int = 512,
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
            q_xyz, q_feat, _ = capped_concat([self._level(query_levels)], self.max_points)
            p_xyz, p_feat, counts = capped_concat(
                [self._level(c) for c in candidate_levels_list], self.max_points)
            capped = list(zip(torch.split(p_xyz, counts), torch.split(p_feat, counts)))
            out = [sgv_fitness(q_xyz, q_feat, capped[i:i + self.candidate_chunk],
                               self.d_thresh_m, self.power_iterations)
                   for i in range(0, len(capped), self.candidate_chunk)]
        return torch.cat(out)

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        retrieval = check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        scores = finite_scores(
            self.scores(query_levels, candidate_levels_list).double().cpu().numpy(), self.name)
        return order_by_score(scores, retrieval), scores
