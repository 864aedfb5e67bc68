"""Re-ranking of retrieval candidates: MSGV (learned), SpectralGV (handcrafted) or none."""

from hotfloc_core.rerank.base import (
    RERANKER_NAMES,
    MSGVReranker,
    NoReranker,
    Reranker,
    make_reranker,
    order_by_score,
)
from hotfloc_core.rerank.sgv import SGVReranker, sgv_fitness

__all__ = ['RERANKER_NAMES', 'MSGVReranker', 'NoReranker', 'Reranker', 'SGVReranker',
           'make_reranker', 'order_by_score', 'sgv_fitness']
