"""Apply parameter changes to a running Localiser without reloading the network or the map."""

from __future__ import annotations

import logging

from hotfloc_core.localiser import RefineSettings

log = logging.getLogger(__name__)


def apply_live_config(localiser, cfg, changed: set[str]) -> None:
    """Copy the live-tunable parts of ``cfg`` (gates, top_k, re-ranker, preprocessing) onto
    ``localiser``. ``changed`` holds the dotted config paths that changed; sections that need a
    rebuilt object (preprocess, sgv, msgv) are rebuilt only when one of their keys changed."""
    a = cfg.accept
    localiser.top_k = cfg.retrieval.top_k
    localiser.max_registrations = a.max_registrations
    localiser.selection = a.selection
    localiser.confident_inliers = a.confident_inliers
    localiser.min_inliers = a.min_inliers
    localiser.min_inlier_ratio = a.min_inlier_ratio
    localiser.min_rerank_score = a.min_rerank_score
    localiser.refine = RefineSettings.from_config(cfg.refine)
    if any(d.startswith('preprocess.') for d in changed):
        from hotfloc_core.preprocess import Preprocessor
        localiser.preprocessor = Preprocessor.from_config(cfg.preprocess)
    rebuild = {n for n in ('sgv', 'msgv') if n in localiser.rerankers and
               any(d.startswith(f'{n}.') for d in changed)}
    aerial = cfg.aerial_reranker if cfg.aerial_reranker != 'same' else None
    missing = {n for n in (cfg.reranker, aerial) if n and n not in localiser.rerankers}
    if missing or rebuild:
        from hotfloc_core.rerank import make_reranker
        names = missing | rebuild
        for name in names:
            localiser.rerankers[name] = make_reranker(name, localiser.network, cfg)
    localiser.default_reranker = cfg.reranker
    localiser.aerial_reranker = aerial
    log.info('applied parameter changes: %s', ', '.join(sorted(changed)))
