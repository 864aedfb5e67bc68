"""The re-ranker interface and its factory (`make_reranker`), plus `none` and `msgv` re-rankers.

A re-ranker takes the query's levels, the k retrieved candidates' levels and their retrieval
scores (and, when its ``needs_polar`` attribute is true, ``polar=PolarMaps``: the query's and
candidates' polar feature maps), and returns ``(order, scores)``: ``order`` (k,) int64 indices
into the candidate list, best first; ``scores`` (k,) float64 where ``scores[i]`` belongs to
candidate ``i`` (input order), so ``scores[order]`` is non-increasing. Ties keep the higher
retrieval score first, then the input order.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

import numpy as np
import torch

from hotfloc_core.config import RERANKER_NAMES, HotflocConfig
from hotfloc_core.errors import ConfigError, ModelError
from hotfloc_core.rerank.scores import check_lengths, finite_scores, order_by_score
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)


class Reranker(Protocol):
    """Re-orders retrieval candidates by a verification score."""

    name: str

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (order (k,) int64 best first, scores (k,) float64 in candidate input order)."""
        ...


class NoReranker:
    """Keeps the retrieval order; scores are the retrieval scores."""

    name = 'none'

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        retrieval = check_lengths(candidate_levels_list, retrieval_scores)
        return np.arange(len(retrieval), dtype=np.int64), retrieval.copy()


class MSGVReranker:
    """Re-ranks by the MSGV fitness beta in [0, 1] (no gradients, on the module's device).

    With the polar fusion (``model.msgv.polar_fusion``, networks with the polar branch) beta is
    the sigmoid of the learned fusion of MSGV's logit, the yaw-aligned polar similarity and the
    retrieval score (``model.msgv.PolarFusion``). ``geometry=False`` (``msgv.geometry``) feeds
    the fusion 0 for MSGV's logit instead of computing it; without the fusion it is always
    computed."""

    name = 'msgv'

    def __init__(self, msgv: torch.nn.Module, geometry: bool = True):
        self.msgv = msgv
        fusion = getattr(msgv, 'fusion', None)
        self.needs_polar = fusion is not None
        self.geometry = bool(geometry) or fusion is None
        if not self.geometry:
            weight = float(fusion.linear.weight.detach()[0, 0])
            if abs(weight) > 1.0:
                log.warning("msgv.geometry is off but the fusion weighs MSGV's logit %.2f: "
                            'set msgv.geometry: true for these weights', weight)

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray, polar=None) -> tuple[np.ndarray, np.ndarray]:
        retrieval = check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        device = _module_device(self.msgv, query_levels)
        # Levels already on the device stay the same objects (MSGV memoises per object).
        query = [_on(lv, device) for lv in query_levels]
        cands = [[_on(lv, device) for lv in c] for c in candidate_levels_list]
        with torch.no_grad():
            logits = self.msgv.logits(query, cands) if self.geometry else \
                torch.zeros(len(cands), device=device)
            if self.needs_polar:
                from hotfloc_core.rerank.polar import polar_scores

                sim = torch.from_numpy(polar_scores(polar, self.name)).to(logits.device)
                logits = self.msgv.fusion(logits, sim, torch.from_numpy(retrieval).to(sim))
            logits = finite_scores(logits.double().cpu().numpy(), self.name)
        # Order by the logits: a saturated sigmoid would tie confident candidates.
        return order_by_score(logits, retrieval), 0.5 * (1.0 + np.tanh(0.5 * logits))


def _on(lv: LevelFeatures, device: torch.device) -> LevelFeatures:
    return lv if lv.xyz.device == device and lv.feats.device == device else lv.to(device)


def _module_device(module: torch.nn.Module, levels: list[LevelFeatures]) -> torch.device:
    param = next(module.parameters(), None)
    return param.device if param is not None else levels[0].xyz.device


def make_reranker(name: str, network: Any, cfg: HotflocConfig) -> Reranker:
    """Build the re-ranker ``name`` ('msgv' | 'sgv' | 'polar' | 'none'); network needs ``.msgv``
    for msgv and the polar branch for polar."""
    from hotfloc_core.rerank.sgv import SGVReranker

    if name == 'none':
        return NoReranker()
    if name == 'polar':
        from hotfloc_core.rerank.polar import PolarReranker

        if getattr(network, 'polar', None) is None:
            raise ModelError("reranker 'polar' needs a network with the polar branch "
                             '(model.polar.enabled)')
        return PolarReranker()
    if name == 'terrain':
        from hotfloc_core.rerank.terrain import TerrainReranker

        return TerrainReranker()
    if name == 'sgv':
        head = getattr(network, 'local_context', None)
        if cfg.sgv.features == 'local_context' and head is None:
            raise ModelError("sgv.features: 'local_context' but the weights have no local "
                             'context head (model.local_context)')
        if cfg.sgv.features == 'octree':
            head = None
        return SGVReranker.from_config(cfg.sgv, device=cfg.runtime.device, local_context=head)
    if name == 'msgv':
        msgv = getattr(network, 'msgv', None)
        if msgv is None:
            raise ModelError("reranker 'msgv' needs a network with an MSGV head (.msgv)")
        return MSGVReranker(msgv, geometry=cfg.msgv.geometry)
    raise ConfigError(f"reranker: '{name}' is not one of {list(RERANKER_NAMES)}")
