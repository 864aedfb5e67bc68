"""Yaw-aligned re-ranking on the polar branch's feature maps (a learned, dense Scan Context).

Every map entry stores the polar CNN's feature map after ``model.polar.align_stages`` stages
((C, R, S): channels x rings x sectors around the sensor). The score of a candidate is the
best-shift column cosine similarity between its map and the query's (``aligned_similarity``): the
comparison the pooled descriptor gives up for yaw invariance (the azimuthal arrangement of the
rings) comes back once the two maps are aligned. Scores lie in [0, 1] (the maps are ReLU
outputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hotfloc_core.errors import ModelError
from hotfloc_core.model.polar import aligned_similarity
from hotfloc_core.rerank.scores import check_lengths, finite_scores, order_by_score
from hotfloc_core.types import LevelFeatures


@dataclass
class PolarMaps:
    """query (C, R, S) and candidates (k, C, R, S) float32 polar feature maps; ``weighted``:
    their columns carry coverage weights (``HOTFLoc.polar_weighted``)."""

    query: torch.Tensor
    candidates: torch.Tensor
    weighted: bool = False


def polar_scores(polar: PolarMaps | None, name: str) -> np.ndarray:
    """(k,) float64 yaw-aligned similarities of the candidates to the query."""
    if polar is None:
        raise ModelError(f"reranker '{name}' needs polar feature maps: a network with the "
                         'polar branch and a map built with it')
    if len(polar.candidates) == 0:
        return np.zeros(0)
    with torch.no_grad():
        sim, _ = aligned_similarity(polar.query.float(), polar.candidates.float(),
                                    polar.weighted)
    return finite_scores(sim.double().cpu().numpy(), name)


class PolarReranker:
    """Re-ranks by the yaw-aligned similarity of the polar feature maps."""

    name = 'polar'
    needs_polar = True

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray, polar: PolarMaps | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        retrieval = check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        scores = polar_scores(polar, self.name)
        return order_by_score(scores, retrieval), scores
