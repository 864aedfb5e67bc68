"""Score helpers shared by the re-rankers: ordering with ties, non-finite guard, length check."""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def order_by_score(scores: np.ndarray, retrieval_scores: np.ndarray) -> np.ndarray:
    """Indices (k,) int64 sorting scores descending; ties by retrieval score, then index."""
    scores = np.asarray(scores, dtype=np.float64)
    retrieval = np.asarray(retrieval_scores, dtype=np.float64)
    return np.lexsort((np.arange(len(scores)), -retrieval, -scores)).astype(np.int64)


def finite_scores(scores: np.ndarray, name: str) -> np.ndarray:
    """scores (k,) float64 with non-finite entries (e.g. from NaN points) set to 0, logged."""
    scores = np.asarray(scores, dtype=np.float64)
    bad = ~np.isfinite(scores)
    if bad.any():
        log.warning('%s: %d of %d re-rank scores not finite (NaN/inf input?); set to 0',
                    name, int(bad.sum()), len(scores))
        scores = np.where(bad, 0.0, scores)
    return scores


def check_lengths(candidate_levels_list: list, retrieval_scores: np.ndarray) -> np.ndarray:
    retrieval = np.asarray(retrieval_scores, dtype=np.float64).reshape(-1)
    if len(retrieval) != len(candidate_levels_list):
        raise ValueError(f'{len(candidate_levels_list)} candidates but '
                         f'{len(retrieval)} retrieval scores')
    return retrieval
