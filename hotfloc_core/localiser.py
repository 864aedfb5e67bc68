"""The global localisation pipeline (DESIGN.md section 1), shared by the node and `evaluate`.

preprocess -> encode -> retrieve top-k -> re-rank -> register candidates in re-ranked order until
one passes the gates -> pose T_map_query = T_map_cand @ T_cand_query, covariance in the map frame.

When no registration passes the gates the result has ``accepted=False``, ``T_map_query`` and
``covariance`` None, and ``registration`` / ``matched_index`` hold the attempt the localiser
settled on (``accept.selection`` adaptive / most_inliers: the most inliers; first_passing: the
first) so evaluation can still measure it.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hotfloc_core import precision
from hotfloc_core.candidate_cache import CandidateCache
from hotfloc_core.config import (
    POSE_SELECTIONS,
    REGISTRATION_INFERENCE_KEYS,
    HotflocConfig,
    RegistrationConfig,
)
from hotfloc_core.database import is_aerial_map
from hotfloc_core.errors import InputError, RegistrationError
from hotfloc_core.geometry import rre_deg, rte_m
from hotfloc_core.model.fitness_search import FitnessSearch, search_grid
from hotfloc_core.model.icp import FAILED_COVARIANCE, refine_registration
from hotfloc_core.model.polar import polar_yaw_start
from hotfloc_core.model.registration import fine_tree
from hotfloc_core.model.yaw_flatness import yaw_flatness
from hotfloc_core.types import (
    Candidate,
    LevelFeatures,
    LocalisationResult,
    RegistrationResult,
    Submap,
)

log = logging.getLogger(__name__)


@dataclass
class EncodedQuery:
    """A preprocessed and encoded query, reusable across re-rankers.

    levels: the query's S LevelFeatures, fine -> coarse, body frame, on the localiser's device.
    global_desc: (D,) float32 unit-norm global descriptor (numpy, CPU).
    timings_ms: {'preprocess': ms, 'encode': ms}.
    points: (M, 3) float32 preprocessed body-frame points when asked for (``keep_points``).
    polar_map: (C, R, S) float32 polar feature map (networks with the polar branch), else None.
    up: (3,) float64 unit up direction in the body frame from the cloud's trunks, when the map is
        aerial and its re-ranker needs it (``rerank.terrain.up_from_trunks``), else None.
    """

    stamp_ns: int
    levels: list[LevelFeatures]
    global_desc: np.ndarray
    num_points: int
    timings_ms: dict[str, float]
    points: np.ndarray | None = None
    polar_map: torch.Tensor | None = None
    up: np.ndarray | None = None


@dataclass
class RankedQuery:
    """A query after retrieval and re-ranking (``Localiser.rank``), ready for ``verify``.

    candidates: the retrieved map entries in re-ranked order (best first); cand_levels: their
    LevelFeatures lists, same order; database: the map they came from (a map swapped in the
    meantime does not change it); timings_ms: preprocess, encode, retrieve, rerank (ms).
    """

    query: EncodedQuery
    candidates: list
    cand_levels: list
    database: object
    timings_ms: dict[str, float]


def covariance_to_map(cov_cand: np.ndarray, T_map_cand: np.ndarray) -> np.ndarray:
    """Rotate a 6x6 (x, y, z, rot x, rot y, rot z) covariance from the candidate to the map frame.

    Position and rotation errors expressed in the candidate frame map to the map frame by
    R_map_cand on both blocks: cov_map = A cov A^T with A = blockdiag(R, R).
    """
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = T_map_cand[:3, :3]
    cov = A @ np.asarray(cov_cand, dtype=np.float64) @ A.T
    return 0.5 * (cov + cov.T)


_REFINE_DEFAULTS = HotflocConfig().refine


@dataclass(frozen=True)
class RefineSettings:
    """ICP refinement of registrations (config ``refine``, whose defaults these are);
    candidates 0 = off."""

    candidates: int = _REFINE_DEFAULTS.candidates
    radii_m: tuple[float, ...] = tuple(_REFINE_DEFAULTS.radii_m)
    iterations: int = _REFINE_DEFAULTS.iterations
    tolerance_m: float = _REFINE_DEFAULTS.tolerance_m
    hypotheses: int = _REFINE_DEFAULTS.hypotheses
    screen_points: int = _REFINE_DEFAULTS.screen_points
    fine_points: int = _REFINE_DEFAULTS.fine_points
    search_yaw_deg: float = _REFINE_DEFAULTS.search_yaw_deg
    search_yaw_step_deg: float = _REFINE_DEFAULTS.search_yaw_step_deg
    search_xy_m: float = _REFINE_DEFAULTS.search_xy_m
    search_xy_step_m: float = _REFINE_DEFAULTS.search_xy_step_m
    polar_yaw: bool = _REFINE_DEFAULTS.polar_yaw
    guided_coverage: float = _REFINE_DEFAULTS.guided_coverage
    guided_radius_m: float = _REFINE_DEFAULTS.guided_radius_m

    @classmethod
    def from_config(cls, cfg) -> RefineSettings:
        return cls(int(cfg.candidates), tuple(float(r) for r in cfg.radii_m),
                   int(cfg.iterations), float(cfg.tolerance_m), int(cfg.hypotheses),
                   int(cfg.screen_points), int(cfg.fine_points), float(cfg.search_yaw_deg),
                   float(cfg.search_yaw_step_deg), float(cfg.search_xy_m),
                   float(cfg.search_xy_step_m), bool(cfg.polar_yaw),
                   float(cfg.guided_coverage), float(cfg.guided_radius_m))

    @property
    def search(self) -> FitnessSearch | None:
        """The fine-fitness pose search, or None when both ranges are 0."""
        if self.search_yaw_deg <= 0 and self.search_xy_m <= 0:
            return None
        return FitnessSearch(self.search_yaw_deg, self.search_yaw_step_deg, self.search_xy_m,
                             self.search_xy_step_m, self.screen_points or 512)


# One source of defaults: a hand-built Localiser behaves like the node with the default config.
_DEFAULTS = HotflocConfig()
# The polar yaw start is skipped when the refined pose's rotation is already this close to it.
POLAR_YAW_SAME_DEG = 10.0
# A polar map's sector column counts as seen above this norm (``Localiser._partial_view``).
SEEN_COLUMN = 1e-3


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class Localiser:
    """Localise submaps against a map database.

    network: HOTFLoc (``encode``, ``registration.register``), in eval mode on ``device``.
    database: MapDatabase (``search``, ``levels``, ``pose``, ``stamp``, ``len``).
    rerankers: {name: Reranker} with ``rerank(q_levels, cand_levels_list, scores) -> (order,
        scores)``; the names accepted by ``localise(..., reranker=name)``.
    preprocessor: callable (N, 3) float32 -> (M, 3) float32 (hotfloc_core.preprocess).
    encode_dtype: autocast dtype of the query encoder (``runtime.precision``, resolved by
        ``precision.encode_dtype``), None = float32.
    """

    def __init__(self, network, database, rerankers: dict, preprocessor, *,
                 top_k: int = _DEFAULTS.retrieval.top_k,
                 default_reranker: str = _DEFAULTS.reranker,
                 max_registrations: int = _DEFAULTS.accept.max_registrations,
                 min_inliers: int = _DEFAULTS.accept.min_inliers,
                 min_inlier_ratio: float = _DEFAULTS.accept.min_inlier_ratio,
                 min_rerank_score: float = _DEFAULTS.accept.min_rerank_score,
                 selection: str = _DEFAULTS.accept.selection,
                 candidate_cache: int = _DEFAULTS.runtime.candidate_cache,
                 confident_inliers: int = _DEFAULTS.accept.confident_inliers,
                 free_registrations: int = _DEFAULTS.accept.free_registrations,
                 promising_inliers: int = _DEFAULTS.accept.promising_inliers,
                 continue_inliers: int = _DEFAULTS.accept.continue_inliers,
                 agree_inliers: int = _DEFAULTS.accept.agree_inliers,
                 agree_m: float = _DEFAULTS.accept.agree_m,
                 agree_deg: float = _DEFAULTS.accept.agree_deg,
                 confirm_neighbour: bool = _DEFAULTS.accept.confirm_neighbour,
                 max_yaw_flatness: float = _DEFAULTS.accept.max_yaw_flatness,
                 flatness_yaw_deg: float = _DEFAULTS.accept.flatness_yaw_deg,
                 flatness_radius_m: float = _DEFAULTS.accept.flatness_radius_m,
                 refine: RefineSettings | None = None,
                 aerial_reranker: str | None = None,
                 device: str | torch.device = 'cpu',
                 encode_dtype: torch.dtype | None = None) -> None:
        if default_reranker not in rerankers:
            raise InputError(f"reranker '{default_reranker}' is not one of {sorted(rerankers)}")
        if selection not in POSE_SELECTIONS:
            raise InputError(f"selection '{selection}' is not one of {list(POSE_SELECTIONS)}")
        self.selection = selection
        self.confident_inliers = int(confident_inliers)
        self.free_registrations = int(free_registrations)
        self.promising_inliers = int(promising_inliers)
        self.continue_inliers = int(continue_inliers)
        self.agree_inliers = int(agree_inliers)
        self.agree_m, self.agree_deg = float(agree_m), float(agree_deg)
        self.confirm_neighbour = bool(confirm_neighbour)
        self.max_yaw_flatness = float(max_yaw_flatness)
        self.flatness_yaw_deg = float(flatness_yaw_deg)
        self.flatness_radius_m = float(flatness_radius_m)
        self.refine = refine if refine is not None else RefineSettings.from_config(
            _DEFAULTS.refine)
        self.candidate_cache = CandidateCache(candidate_cache)
        self.network = network
        self.rerankers = dict(rerankers)
        self.preprocessor = preprocessor
        self.top_k = int(top_k)
        self.default_reranker = default_reranker
        if aerial_reranker is not None and aerial_reranker not in self.rerankers:
            raise InputError(f"aerial reranker '{aerial_reranker}' is not one of "
                             f'{sorted(self.rerankers)}')
        self.aerial_reranker = aerial_reranker
        self.max_registrations = int(max_registrations)
        self.min_inliers = int(min_inliers)
        self.min_inlier_ratio = float(min_inlier_ratio)
        self.min_rerank_score = float(min_rerank_score)
        self.device = torch.device(device)
        self.encode_dtype = encode_dtype
        self._db_lock = threading.Lock()
        self._database = database

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, cfg, map_path: str | Path, weights: str | Path | None = None,
                    device: str | None = None, rerankers: tuple[str, ...] | None = None,
                    verify_map: bool = True, skip_damaged: bool = False) -> Localiser:
        """Load the network (``weights`` or the shipped default), open ``map_path`` checking the
        model fingerprint (and, with ``verify_map``, every array checksum: a corrupt map is a
        MapDatabaseError naming the file and entries; ``skip_damaged`` opens it without the
        damaged entries instead, see ``MapDatabase.open``), and build every re-ranker in
        ``rerankers`` (default: all the network supports)."""
        from hotfloc_core.database import MapDatabase
        from hotfloc_core.model.network import load_network
        from hotfloc_core.preprocess import Preprocessor
        from hotfloc_core.rerank import RERANKER_NAMES, make_reranker

        dev = device or cfg.runtime.device
        if str(dev) == 'cpu':
            torch.set_num_threads(cfg.runtime.num_threads)
        network = load_network(weights, dev)
        network.eval()
        if network.registration is not None:
            for change in network.registration.apply_inference_settings(
                    cfg.model.registration, changed_inference_keys(cfg.model.registration)):
                log.info('model.registration.%s (config; the weights were saved with the '
                         'other value)', change)
        database = MapDatabase.from_config(map_path, cfg.retrieval,
                                           expected_fingerprint=network.fingerprint(),
                                           verify=verify_map, skip_damaged=skip_damaged)
        names = rerankers or RERANKER_NAMES
        if network.polar is None:   # 'polar' only where asked for alone (then a clear error)
            names = tuple(n for n in names if n != 'polar') or names
        # The aerial re-ranker is built for every map: a ground map swapped for an aerial one
        # at run time needs it ('terrain' is cheap to build; evaluate reports it only on maps
        # of aerial tiles).
        swap = cfg.aerial_reranker if cfg.aerial_reranker != 'same' else None
        wanted = (*names, cfg.reranker) + ((swap,) if swap else ())
        built = {n: make_reranker(n, network, cfg) for n in dict.fromkeys(wanted)}
        if swap and is_aerial_map(database):
            log.info('%s: a map of aerial tiles; the default re-ranker %s runs as %s',
                     map_path, cfg.reranker, swap)
        dtype = precision.encode_dtype(cfg.runtime.precision, dev)
        log.info('encoder precision: %s (runtime.precision: %s)', precision.describe(dtype),
                 cfg.runtime.precision)
        a = cfg.accept
        return cls(network, database, built, Preprocessor.from_config(cfg.preprocess),
                   top_k=cfg.retrieval.top_k, default_reranker=cfg.reranker,
                   max_registrations=a.max_registrations, min_inliers=a.min_inliers,
                   min_inlier_ratio=a.min_inlier_ratio, min_rerank_score=a.min_rerank_score,
                   selection=a.selection, candidate_cache=cfg.runtime.candidate_cache,
                   confident_inliers=a.confident_inliers,
                   free_registrations=a.free_registrations,
                   promising_inliers=a.promising_inliers,
                   continue_inliers=a.continue_inliers, agree_inliers=a.agree_inliers,
                   aerial_reranker=swap,
                   agree_m=a.agree_m, agree_deg=a.agree_deg,
                   confirm_neighbour=a.confirm_neighbour,
                   max_yaw_flatness=a.max_yaw_flatness, flatness_yaw_deg=a.flatness_yaw_deg,
                   flatness_radius_m=a.flatness_radius_m,
                   refine=RefineSettings.from_config(cfg.refine), device=dev,
                   encode_dtype=dtype)

    # ------------------------------------------------------------------ database
    @property
    def database(self):
        with self._db_lock:
            return self._database

    def swap_database(self, database):
        """Atomically replace the map (thread-safe); calls in flight finish on the old one.
        Returns the previous database."""
        with self._db_lock:
            old, self._database = self._database, database
        self.candidate_cache.clear()
        log.info('map database swapped (%d entries)', len(database))
        return old

    # ------------------------------------------------------------------ stages
    def encode(self, submap: Submap, keep_points: bool = False) -> EncodedQuery:
        """Preprocess and encode one submap (stages 1-2). Raises InputError on unusable input."""
        t0 = time.perf_counter()
        points = self.preprocessor(np.asarray(submap.points))
        t_pre = _ms(t0)
        t1 = time.perf_counter()
        with torch.inference_mode():
            cloud = torch.as_tensor(points, dtype=torch.float32, device=self.device)
            enc = self.network.encode([cloud], self.encode_dtype) if self.encode_dtype \
                else self.network.encode([cloud])
            levels = enc.cloud(0)
            desc = enc.global_desc[0].detach().float().cpu().numpy()
            polar_map = None if enc.polar_maps is None else enc.polar_maps[0].float().cpu()
        up = self._up(points)
        t_enc = _ms(t1)
        return EncodedQuery(int(submap.stamp_ns), levels, desc, int(len(points)),
                            {'preprocess': t_pre, 'encode': t_enc},
                            points if keep_points else None, polar_map, up)

    def _up(self, points: np.ndarray) -> np.ndarray | None:
        """The query's up direction from its trunks, only where an aerial map's re-ranker
        levels the query with it (part of the encode time)."""
        rr = self.rerankers.get(self.aerial_reranker) if self.aerial_reranker else None
        if rr is None or not getattr(rr, 'needs_up', False) or \
                not is_aerial_map(self.database):
            return None
        from hotfloc_core.rerank.terrain import up_from_trunks

        return up_from_trunks(points)

    def localise(self, submap: Submap, reranker: str | None = None,
                 prior=None) -> LocalisationResult:
        """Run the whole pipeline on one submap (body frame). Never publishes an ungated pose.
        ``prior``: see ``verify``."""
        t0 = time.perf_counter()
        query = self.encode(submap)
        result = self.localise_encoded(query, reranker, prior=prior)
        result.timings_ms['total'] = _ms(t0)
        return result

    def localise_encoded(self, query: EncodedQuery, reranker: str | None = None,
                         database=None, prior=None) -> LocalisationResult:
        """Stages 3-7 for an already encoded query (``reranker`` None = the default).

        timings_ms holds preprocess and encode (copied from the query), retrieve, rerank,
        register and total (sum of all stages for this query and re-ranker). The same as
        ``verify(rank(query, reranker, database), prior)``.
        """
        return self.verify(self.rank(query, reranker, database), prior)

    def rank(self, query: EncodedQuery, reranker: str | None = None,
             database=None) -> RankedQuery:
        """Stages 3-4: retrieve the top-k map entries and re-rank them (``reranker`` None = the
        default). The node runs this for the next submap while ``verify`` registers the last."""
        name = reranker or self.default_reranker
        if name not in self.rerankers:
            raise InputError(f"reranker '{name}' is not one of {sorted(self.rerankers)}")
        db = database if database is not None else self.database
        if name == self.default_reranker and self.aerial_reranker and is_aerial_map(db):
            name = self.aerial_reranker    # a map of aerial tiles: the cross-source score
        timings = dict(query.timings_ms)
        with torch.inference_mode():
            t = time.perf_counter()
            k = min(self.top_k, len(db))
            indices, scores = db.search(query.global_desc, k)
            indices = np.asarray(indices, dtype=np.int64).reshape(-1)
            scores = np.asarray(scores, dtype=np.float64).reshape(-1)
            keep = indices >= 0
            indices, scores = indices[keep], scores[keep]
            cand_levels = [self.candidate_cache.levels(db, int(i), self.device)
                           for i in indices]
            timings['retrieve'] = _ms(t)

            t = time.perf_counter()
            order, rr_scores = self._rerank(name, query, cand_levels, scores, indices, db)
            timings['rerank'] = _ms(t)

            candidates = [
                Candidate(index=int(indices[j]), T_map_cand=np.asarray(db.pose(int(indices[j])),
                                                                       dtype=np.float64),
                          retrieval_score=float(scores[j]),
                          rerank_score=None if rr_scores is None else float(rr_scores[j]),
                          stamp_ns=int(db.stamp(int(indices[j]))))
                for j in order]
        return RankedQuery(query, candidates, [cand_levels[j] for j in order], db, timings)

    def verify(self, ranked: RankedQuery, prior=None) -> LocalisationResult:
        """Stages 5-7 of a ``rank`` output: register candidates in re-ranked order (the
        configured policy), gate, pose and covariance in the map frame.

        ``prior``: an ``odometry_gate.OdometryPrior`` for this stamp (``OdometryGate.
        early_prior``) or None. With the ``adaptive`` selection, the first near miss (an
        attempt short of ``min_inliers`` with >= ``agree_inliers`` that passes every other
        gate, as ``near_miss``) that ``prior.agrees`` with is accepted at once, marked
        ``odometry_confirmed``: the pose the gate's promotion of that near miss would publish,
        without registering the next candidates. The other selections ignore it."""
        timings = dict(ranked.timings_ms)
        self._work = {'registrations': 0, 'icp_runs': 0}
        with torch.inference_mode():
            t = time.perf_counter()
            result = self._register(ranked.query, ranked.candidates, ranked.cand_levels,
                                    ranked.database, prior)
            timings['register'] = _ms(t)
        timings['total'] = sum(timings[s] for s in
                               ('preprocess', 'encode', 'retrieve', 'rerank', 'register'))
        result.timings_ms = timings
        result.work = dict(self._work)
        return result

    def _rerank(self, name: str, query: EncodedQuery, cand_levels, scores: np.ndarray,
                indices: np.ndarray, db):
        """-> (order (k,) int64 positions into the retrieval list, best first; scores (k,)
        float64 per retrieval position, or None for 'none')."""
        if len(cand_levels) == 0:
            return np.zeros(0, np.int64), None
        reranker = self.rerankers[name]
        extra = {}
        if getattr(reranker, 'needs_polar', False):
            from hotfloc_core.rerank.polar import PolarMaps

            maps = db.polar_maps(indices) if hasattr(db, 'polar_maps') else None
            extra['polar'] = None if maps is None or query.polar_map is None else \
                PolarMaps(query.polar_map, torch.from_numpy(maps),
                          getattr(self.network, 'polar_weighted', False))
        if getattr(reranker, 'needs_up', False):
            extra['up'] = query.up
        order, rr_scores = reranker.rerank(query.levels, cand_levels, scores, **extra)
        order = np.asarray(order, dtype=np.int64).reshape(-1)
        if name == 'none':
            return order, None
        # Re-ranker contract: scores[i] belongs to candidate i (input order).
        return order, np.asarray(rr_scores, dtype=np.float64).reshape(-1)

    def _gate(self, reg, cand: Candidate, min_inliers: int | None = None,
              flatness: bool = True) -> str:
        """'' when the registration passes every gate, else the reasons (``min_inliers``:
        instead of the configured inlier gate; ``flatness`` False: without the yaw-flatness
        gate, for a pose that other evidence confirms)."""
        reasons = []
        need = self.min_inliers if min_inliers is None else min_inliers
        if reg.inlier_count < need:
            reasons.append(f'inliers {reg.inlier_count} < {need}')
        if reg.inlier_ratio < self.min_inlier_ratio:
            reasons.append(f'inlier ratio {reg.inlier_ratio:.3f} < {self.min_inlier_ratio:.3f}')
        if cand.rerank_score is not None and cand.rerank_score < self.min_rerank_score:
            reasons.append(f'rerank score {cand.rerank_score:.3f} < {self.min_rerank_score:.3f}')
        if not np.isfinite(reg.T_cand_query).all():
            reasons.append('non-finite transform')
        if flatness and self._too_flat(reg):
            reasons.append(f'yaw flatness {reg.yaw_flatness:.2f} > {self.max_yaw_flatness:.2f}')
        if need > 0 and getattr(reg, 'guided', False):
            reasons.append('pose-guided (partial view): needs an agreeing second map entry')
        return ', '.join(reasons)

    def _register(self, query: EncodedQuery, candidates: list[Candidate], cand_levels,
                  db, prior=None) -> LocalisationResult:
        """Register the first ``max_registrations`` candidates in re-ranked order.

        ``first_passing``: accept the first registration that passes the gates (each attempt
        ICP-refined first when refinement is on).
        ``most_inliers``: register all of them (or stop at a passing one with at least
        ``confident_inliers``); with refinement on, ICP-refine the ``refine.candidates`` with
        most inliers and keep only those; accept, among those passing the gates, the one with
        most inliers (ties: better rank). Not accepted: the result still carries the
        attempt the localiser settled on (first_passing: the first; most_inliers: the most
        inliers) so evaluation can score it.
        """
        if self.selection == 'adaptive':
            return self._register_adaptive(query, candidates, cand_levels, db, prior)
        attempts = []                       # (rank, candidate, registration, levels)
        reasons = []
        first_passing = self.selection == 'first_passing'
        for rank, (cand, levels) in enumerate(zip(candidates[:self.max_registrations],
                                                  cand_levels)):
            try:
                reg = self._register_pair(query.levels, levels, db, cand.index)
                if first_passing:
                    reg = self._refine_pair(query, levels, reg, db, cand.index)
            except (RegistrationError, InputError) as exc:
                reasons.append(f'#{rank} (map {cand.index}): {exc}')
                continue
            attempts.append((rank, cand, reg, levels))
            passes = not self._gate(reg, cand)
            if passes and (first_passing or (self.confident_inliers
                                             and reg.inlier_count >= self.confident_inliers)):
                break
        if not first_passing and self.refine.candidates:
            attempts = self._refine_most_inliers(query, attempts, reasons, db)
        attempts = [(rank, cand, self._with_flatness(query, levels, reg, db, cand.index), levels)
                    for rank, cand, reg, levels in attempts]
        gated = [(rank, cand, reg, self._gate(reg, cand)) for rank, cand, reg, _ in attempts]
        reasons += [f'#{rank} (map {cand.index}): {why}' for rank, cand, _, why in gated if why]
        passing = [a for a in gated if not a[3]]
        if passing:
            rank, cand, reg, _ = passing[0] if first_passing else max(passing, key=_most_inliers)
            return self._accepted(query, candidates, cand, reg)
        if not candidates:
            reasons.append('map returned no candidates')
        settled = None
        if gated:
            settled = gated[0] if first_passing else max(gated, key=_most_inliers)
        return LocalisationResult(
            query.stamp_ns, False, None, None, candidates,
            settled[2] if settled else None, settled[1].index if settled else None, {},
            reason='; '.join(reasons) or 'no registration attempted')

    def _register_adaptive(self, query: EncodedQuery, candidates: list[Candidate], cand_levels,
                           db, prior=None) -> LocalisationResult:
        """``adaptive``: register in re-ranked order and stop at the first attempt that passes.

        An attempt is *promising* when the head found at least ``promising_inliers`` inliers;
        only promising attempts are ICP-refined (refinement did not lift a single weaker one
        over the gates on the validation split, bench/policy.py). After ``free_registrations``
        attempts, registering goes on (up to ``max_registrations``) only while some attempt
        reached ``continue_inliers`` (head or refined): a near miss says the right place may
        be next, a query whose first attempts found little is given up. Two attempts against
        different map entries that each have ``agree_inliers`` (and pass the other gates) and
        put the query at the same map pose (within ``agree_m`` / ``agree_deg``) confirm each
        other: the one with more inliers is accepted. With ``confirm_neighbour``, after the
        ``free_registrations`` attempts, the map entry nearest the strongest near miss's pose is
        registered next, once (``_neighbour_first``). With an odometry ``prior`` (``verify``),
        a near miss that agrees with it is accepted. Not accepted: the result carries the
        attempt with most inliers (refined ones counted after refinement).
        """
        attempts, reasons = [], []          # attempts: (rank, candidate, registration)
        near = []                           # (candidate, registration, T_map_query) for agreement
        best = 0                            # most inliers of an attempt so far (head or refined)
        queue = list(zip(candidates, cand_levels))
        for rank in range(self.max_registrations):
            if not queue:
                break
            cand, levels = queue.pop(0)
            if rank >= self.free_registrations and best < self.continue_inliers:
                reasons.append(f'stopped after {rank} attempts: none had '
                               f'{self.continue_inliers} inliers')
                break
            try:
                reg = self._guided_first(query, levels, db, cand.index)
                if reg is None:
                    reg = self._register_pair(query.levels, levels, db, cand.index)
                    head_inliers = int(reg.inlier_count)
                    reg = self._refine_pair(query, levels, reg, db, cand.index,
                                            head=head_inliers >= self.promising_inliers)
                else:
                    head_inliers = int(reg.inlier_count)
                best = max(best, head_inliers, int(reg.inlier_count))
            except (RegistrationError, InputError) as exc:
                reasons.append(f'#{rank} (map {cand.index}): {exc}')
                continue
            attempts.append((rank, cand, reg))
            why = self._gate(reg, cand)
            if not why:
                return self._accepted(query, candidates, cand, reg)
            reasons.append(f'#{rank} (map {cand.index}): {why}')
            if prior is not None and self._near_miss(reg, cand) and \
                    prior.agrees(cand.T_map_cand @ np.asarray(reg.T_cand_query, np.float64)):
                return dataclasses.replace(self._accepted(query, candidates, cand, reg),
                                           odometry_confirmed=True)
            pair = self._agreeing(near, cand, reg)
            if pair is not None:
                log.debug('map entries %d and %d agree on the pose', *(c.index for c, _ in pair))
                best = max(pair, key=lambda a: int(a[1].inlier_count))
                return self._accepted(query, candidates, *best)
            if self.confirm_neighbour and rank + 1 == self.free_registrations and near:
                strongest = max(near, key=lambda n: int(n[1].inlier_count))
                queue = self._neighbour_first(queue, strongest[2], attempts, db)
        if not candidates:
            reasons.append('map returned no candidates')
        settled = max(attempts, key=lambda a: (int(a[2].inlier_count), -a[0]), default=None)
        near_miss = None
        if settled and self._near_miss(settled[2], settled[1]):
            T_map_cand = settled[1].T_map_cand
            near_miss = (T_map_cand @ np.asarray(settled[2].T_cand_query, dtype=np.float64),
                         covariance_to_map(settled[2].covariance, T_map_cand))
        return LocalisationResult(
            query.stamp_ns, False, None, None, candidates,
            settled[2] if settled else None, settled[1].index if settled else None, {},
            reason='; '.join(reasons) or 'no registration attempted', near_miss=near_miss)

    def _near_miss(self, reg, cand: Candidate) -> bool:
        """At least ``agree_inliers`` (on) and every gate but the inlier count and the yaw
        flatness passed: what odometry or a second map entry may confirm."""
        return bool(self.agree_inliers) and reg.inlier_count >= self.agree_inliers and \
            not self._gate(reg, cand, min_inliers=0, flatness=False)

    def _neighbour_first(self, queue: list, T_map_query: np.ndarray, attempts: list,
                         db) -> list:
        """``queue`` ((candidate, levels) still to register) with the map entry nearest (2-D)
        ``T_map_query`` that no attempt has tried moved (or added) to its front."""
        tried = {a[1].index for a in attempts}
        poses = getattr(db, 'poses', None)
        if poses is None:
            poses = np.stack([np.asarray(db.pose(i)) for i in range(len(db))])
        xy = np.asarray(poses, dtype=np.float64)[:, :2, 3]
        order = np.argsort(np.linalg.norm(xy - T_map_query[:2, 3], axis=1), kind='stable')
        j = next((int(i) for i in order[:len(tried) + 1] if int(i) not in tried), None)
        if j is None:
            return queue
        rest = [qc for qc in queue if qc[0].index != j]
        found = [qc for qc in queue if qc[0].index == j]
        if not found:
            found = [(Candidate(index=j, T_map_cand=np.asarray(db.pose(j), dtype=np.float64),
                                retrieval_score=float('nan'), stamp_ns=int(db.stamp(j))),
                      self.candidate_cache.levels(db, j, self.device))]
        return found + rest

    def _agreeing(self, near: list, cand: Candidate, reg) -> tuple | None:
        """((cand, reg), (cand, reg)) when ``reg`` agrees with an earlier near miss in
        ``near`` (which it joins when it qualifies), else None."""
        if not self.agree_inliers or reg.inlier_count < self.agree_inliers:
            return None
        # every gate but the inlier count and the yaw flatness: an agreeing second map entry
        # (or, for a near miss, the odometry) is the evidence that the pose is determined
        if self._gate(reg, cand, min_inliers=0, flatness=False):
            return None
        T = cand.T_map_cand @ np.asarray(reg.T_cand_query, dtype=np.float64)
        for c, r, T_other in near:
            if c.index != cand.index and rte_m(T, T_other) < self.agree_m and \
                    rre_deg(T, T_other) < self.agree_deg:
                return (c, r), (cand, reg)
        near.append((cand, reg, T))
        return None

    @staticmethod
    def _accepted(query: EncodedQuery, candidates: list[Candidate], cand: Candidate,
                  reg) -> LocalisationResult:
        T_map_query = cand.T_map_cand @ np.asarray(reg.T_cand_query, dtype=np.float64)
        return LocalisationResult(
            query.stamp_ns, True, T_map_query, covariance_to_map(reg.covariance, cand.T_map_cand),
            candidates, reg, cand.index, {}, reason='')

    def _refine_most_inliers(self, query: EncodedQuery, attempts: list, reasons: list,
                             db) -> list:
        """The ``refine.candidates`` attempts with most inliers, ICP-refined (rank order)."""
        best = sorted(attempts, key=_most_inliers, reverse=True)[:self.refine.candidates]
        kept = {a[0] for a in best}
        for rank, cand, _, _ in attempts:
            if rank not in kept:
                reasons.append(f'#{rank} (map {cand.index}): not among the '
                               f'{self.refine.candidates} refined')
        refined = []
        for rank, cand, reg, levels in sorted(best, key=lambda a: a[0]):
            try:
                refined.append((rank, cand, self._refine_pair(query, levels, reg, db,
                                                              cand.index), levels))
            except InputError as exc:
                reasons.append(f'#{rank} (map {cand.index}): refinement: {exc}')
        return refined

    def _refine_pair(self, query: EncodedQuery, levels, reg, db=None, index: int | None = None,
                     head: bool = True):
        """``_refine_unguided``; for a partial view (``refine.guided_coverage``) whose result
        fails the inlier or flatness gate, the pose-guided registration (``_guided``) replaces
        it when that has more inliers (it then counts only towards an agreement)."""
        out = self._refine_unguided(query, levels, reg, db, index, head)
        if self._passes_alone(out) or not self._partial_view(query):
            return out
        guided = self._guided(query, levels, reg, db, index, out)
        return guided if guided is not None and guided.inlier_count > out.inlier_count else out

    def _partial_view(self, query: EncodedQuery) -> bool:
        """The query saw only part of the azimuths: its polar map's ``seen_share`` is under
        ``refine.guided_coverage``."""
        limit = self.refine.guided_coverage
        if limit <= 0 or query.polar_map is None:
            return False
        return seen_share(query.polar_map) < limit

    def _guided_first(self, query: EncodedQuery, levels, db, index: int):
        """A partial view against a full-view map entry (its stored polar map has at least
        ``refine.guided_coverage`` of its sectors seen): the free registration would fail
        (docs/evaluation.md "Solid-state sensors"), so the attempt is the guided registration
        from the polar yaw start (translation 0) after ICP, ICP-refined, marked ``guided``
        (guided from the yaw start itself with a wider radius localised fewer). None where that
        does not apply (the attempt then runs the usual way)."""
        if not self._partial_view(query):
            return None
        cand_map = self._entry_polar_map(db, index)
        if cand_map is None or seen_share(cand_map) < self.refine.guided_coverage:
            return None           # no polar map to tell, or a partial view too
        T = self._polar_yaw_start(query, db, index, cand_map)
        if T is None:
            return None
        if self.refine.candidates:    # ICP from the yaw start: the guide (no inliers to count)
            empty = np.zeros((0, 3))
            start = RegistrationResult(T, 3, 0.0, 0, 0.0, np.eye(6) * FAILED_COVARIANCE,
                                       empty, empty)
            T = self._icp(query, levels, start, 0, db, index).T_cand_query
        return self._guided_from(query, levels, db, index, T)

    def _guided_from(self, query: EncodedQuery, levels, db, index: int, T: np.ndarray):
        """The registration guided by T_cand_query ``T`` (4, 4) (the head marks it
        ``guided``; ICP and the flatness keep the mark), ICP-refined when it found inliers,
        with its yaw flatness."""
        guided = self._register_pair(query.levels, levels, db, index, guide=T)
        if guided.inlier_count >= 3 and self.refine.candidates:
            guided = self._icp(query, levels, guided, self.refine.hypotheses, db, index)
        return self._with_flatness(query, levels, guided, db, index)

    def _guided(self, query: EncodedQuery, levels, reg, db, index: int | None, out):
        """The candidate registered again with coarse matches restricted to node pairs near
        each other under the polar yaw + ICP pose (``_polar_refined``; else ``out``'s pose),
        then ICP-refined; marked ``guided``. None without a finite guiding pose or inliers."""
        start = self._polar_refined(query, levels, reg, db, index, out) \
            if self.refine.polar_yaw else None
        T = np.asarray((start if start is not None and start.refined else out).T_cand_query,
                       dtype=np.float64)
        if index is None or not np.isfinite(T).all():
            return None
        guided = self._guided_from(query, levels, db, index, T)
        return guided if guided.inlier_count >= 3 else None

    def _refine_unguided(self, query: EncodedQuery, levels, reg, db=None,
                         index: int | None = None, head: bool = True):
        """``_refine_icp``, then the refined pose's yaw flatness (``_with_flatness``). A pose too
        flat to be accepted alone gets the polar yaw start (``refine.polar_yaw``) like one
        below the inlier gate: the start's ICP result replaces it when that passes the inlier
        gate and is not flat (a single sweep's rings hold the head at a wrong yaw of the right
        place)."""
        out = self._with_flatness(query, levels,
                                  self._refine_icp(query, levels, reg, db, index, head),
                                  db, index)
        if not (self.refine.candidates and self.refine.polar_yaw) or not self._too_flat(out):
            return out
        alt = self._polar_refined(query, levels, reg, db, index, out)
        if alt is None or not alt.refined:
            return out
        alt = self._with_flatness(query, levels, alt, db, index)
        return alt if self._passes_alone(alt) else out

    def _passes_alone(self, reg) -> bool:
        """Enough inliers and a determined yaw: the gates that an agreement may waive."""
        return reg.inlier_count >= self.min_inliers and not self._too_flat(reg)

    def _too_flat(self, reg) -> bool:
        flat = getattr(reg, 'yaw_flatness', None)
        return self.max_yaw_flatness > 0 and flat is not None and flat > self.max_yaw_flatness

    def _with_flatness(self, query: EncodedQuery, levels, reg, db=None,
                       index: int | None = None):
        """``reg`` with its ``yaw_flatness`` (``model.yaw_flatness`` on the fine level), where the
        gate uses it: the check on, not computed yet, enough inliers to pass alone (agreeing
        near misses are not held to it), a finite pose."""
        if self.max_yaw_flatness <= 0 or reg.yaw_flatness is not None or \
                reg.inlier_count < self.min_inliers or not np.isfinite(reg.T_cand_query).all():
            return reg
        lv = getattr(self.network.registration, 'fine_level', 0)
        tree = self._cand_geometry(levels, db, index)[0]
        q_xyz = query.levels[lv].xyz.detach().cpu().numpy().astype(np.float64)
        flat = yaw_flatness(q_xyz, tree, reg.T_cand_query, self.flatness_yaw_deg,
                            self.flatness_radius_m)
        return dataclasses.replace(reg, yaw_flatness=float(flat))

    def _refine_icp(self, query: EncodedQuery, levels, reg, db=None, index: int | None = None,
                    head: bool = True):
        """ICP refinement of one registration (unchanged when off or without correspondences).

        ``head``: refine from the head's pose (and its runner-ups). With ``refine.polar_yaw``,
        a result below ``min_inliers`` is also refined from the polar maps' yaw (translation
        0, ``polar_yaw_start``); it replaces the head's result with more recounted inliers
        and no lower fitness (more inliers alone once picked a pose 9 deg off)."""
        if not self.refine.candidates or reg.corr_query is None:
            return reg
        out = self._icp(query, levels, reg, self.refine.hypotheses, db, index) if head else reg
        if not self.refine.polar_yaw or out.inlier_count >= self.min_inliers:
            return out
        alt = self._polar_refined(query, levels, reg, db, index, out)
        better = alt is not None and alt.refined and alt.inlier_count > out.inlier_count and \
            alt.fitness >= out.fitness
        return alt if better else out

    def _icp(self, query: EncodedQuery, levels, reg, hypotheses: int, db=None,
             index: int | None = None):
        """``refine_registration`` of ``reg`` on the fine levels with the refine settings."""
        net = self.network.registration
        lv = net.fine_level
        self._count('icp_runs')
        tree, grid = self._cand_geometry(levels, db, index, self.refine.search)
        return refine_registration(
            reg, query.levels[lv].xyz.detach().cpu().numpy(),
            levels[lv].xyz.detach().cpu().numpy(), net.acceptance_radius_m,
            self.refine.radii_m, self.refine.iterations, self.refine.tolerance_m, hypotheses,
            self.refine.screen_points, self.refine.fine_points, self.refine.search,
            cand_tree=tree, grid=grid)

    def _cand_geometry(self, levels, db=None, index: int | None = None, search=None) -> tuple:
        """(cKDTree of the candidate's fine octant centroids (float64), its fitness-search
        OccupancyGrid for ``search`` or None): kept in the candidate cache's preparation of map
        entry ``index`` (the head's fitness uses the same tree), built here otherwise."""
        head = self.network.registration
        prep = None
        if index is not None and self.candidate_cache.size and hasattr(head, 'prepare'):
            prep = self.candidate_cache.prepared(db, index, levels, head)
        xyz = levels[getattr(head, 'fine_level', 0)].xyz
        prep = {} if prep is None else prep
        if prep.get('fine_tree') is None:
            prep['fine_tree'] = fine_tree(xyz)
        if search is None:
            return prep['fine_tree'], None
        key = ('fitness_grid', search)
        if prep.get(key) is None:
            prep[key] = search_grid(xyz.detach().cpu().numpy(), search)
        return prep['fine_tree'], prep[key]

    def _polar_refined(self, query: EncodedQuery, levels, reg, db, index, out):
        """ICP from the polar yaw start (translation 0) with the head's correspondences of
        ``reg``, or None when there is no such start or it is within POLAR_YAW_SAME_DEG of
        ``out``'s rotation."""
        T_yaw = self._polar_yaw_start(query, db, index)
        if T_yaw is None or rre_deg(T_yaw, np.asarray(out.T_cand_query)) < POLAR_YAW_SAME_DEG:
            return None
        start = dataclasses.replace(reg, T_cand_query=T_yaw, alternatives=None,
                                    inlier_count=max(int(reg.inlier_count), 3),
                                    yaw_flatness=None)
        return self._icp(query, levels, start, 0, db, index)

    def _polar_yaw_start(self, query: EncodedQuery, db, index: int | None,
                         cand_map: torch.Tensor | None = None):
        """T_cand_query (4, 4) float64 of the polar yaw hypothesis, or None (no polar maps, a
        map of aerial tiles). ``cand_map``: the entry's ``_entry_polar_map`` when read
        already."""
        if query.polar_map is None or db is None or is_aerial_map(db):
            return None
        cand_map = self._entry_polar_map(db, index) if cand_map is None else cand_map
        if cand_map is None:
            return None
        return polar_yaw_start(query.polar_map, cand_map,
                               getattr(self.network, 'polar_weighted', False))

    @staticmethod
    def _entry_polar_map(db, index: int | None) -> torch.Tensor | None:
        """Map entry ``index``'s stored polar map (C, R, S) float32, or None (no polar maps)."""
        if index is None or db is None or not hasattr(db, 'polar_maps'):
            return None
        maps = db.polar_maps(np.array([int(index)]))
        return None if maps is None else torch.from_numpy(np.asarray(maps))[0]

    def _register_pair(self, q_levels, levels, db, index: int, guide: np.ndarray | None = None):
        """One registration (pose-guided with ``guide``, T_cand_query (4, 4)); the map entry's
        preparation comes from the candidate cache."""
        head = self.network.registration
        self._count('registrations')
        kwargs = {} if guide is None else {'guide': guide,
                                           'guide_radius_m': self.refine.guided_radius_m}
        if self.candidate_cache.size and hasattr(head, 'prepare'):
            prepared = self.candidate_cache.prepared(db, index, levels, head)
            return head.register(q_levels, levels, cand_prepared=prepared, **kwargs)
        return head.register(q_levels, levels, **kwargs)

    def _count(self, what: str) -> None:
        """One more ``what`` ('registrations', 'icp_runs') for the query ``verify`` runs."""
        work = getattr(self, '_work', None)
        if work is not None:
            work[what] += 1


def changed_inference_keys(reg_cfg) -> tuple[str, ...]:
    """The registration inference settings (``REGISTRATION_INFERENCE_KEYS``) that ``reg_cfg``
    sets to other values than the defaults: those a config changes on a loaded head; the rest
    keep the values the weights file was saved with (a file trained with another
    ``num_correspondences`` keeps it under the default config)."""
    default = RegistrationConfig()
    return tuple(k for k in REGISTRATION_INFERENCE_KEYS
                 if getattr(reg_cfg, k) != getattr(default, k))


def seen_share(polar_map: torch.Tensor) -> float:
    """Share of the sector columns of a polar map (C, R, S) that saw anything (column norm >
    SEEN_COLUMN; with coverage weighting a sector with under ~1/5 of the cloud's mean count
    per sector is below it): 1 = every azimuth, ~0.25 for a 70-deg field of view."""
    norms = polar_map.float().flatten(0, 1).norm(dim=0)
    return float((norms > SEEN_COLUMN).float().mean())


def _most_inliers(attempt) -> tuple[int, int]:
    rank, _, reg, _ = attempt
    return int(reg.inlier_count), -rank


def estimate_pose(result: LocalisationResult, database) -> np.ndarray | None:
    """Query pose of the registration the localiser settled on, accepted or not (for scoring)."""
    if result.T_map_query is not None:
        return result.T_map_query
    if result.registration is None or result.matched_index is None:
        return None
    T_map_cand = np.asarray(database.pose(result.matched_index), dtype=np.float64)
    return T_map_cand @ np.asarray(result.registration.T_cand_query, dtype=np.float64)

