"""Offline evaluation: replay queries through one Localiser (and the peers), collect records.

Every query is preprocessed and encoded once; each re-ranker then reuses that encoding
(``Localiser.localise_encoded``), so `--reranker all` costs one encoding per query.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from hotfloc_core.errors import InputError
from hotfloc_core.eval.ground_truth import map_xy
from hotfloc_core.eval.metrics import QueryRecord
from hotfloc_core.localiser import Localiser, estimate_pose
from hotfloc_core.types import Submap

log = logging.getLogger(__name__)

# 'all'; polar where the network has it, terrain on maps of aerial tiles
RERANKERS = ('none', 'sgv', 'polar', 'terrain', 'msgv')


@dataclass
class PeerOptions:
    """Peer settings: registration voxel sizes (metres) and Scan Context geometry."""

    fpfh_voxel_m: float = 0.8
    fpfh_iterations: int = 100_000
    kiss_voxel_m: float = 0.4
    sc_rings: int = 20
    sc_sectors: int = 60
    sc_max_radius_m: float = 30.0
    sc_candidates: int = 50          # ring-key candidates, only on maps above sc_exhaustive_max
    sc_exhaustive_max: int = 2000    # entries: smaller maps are searched exhaustively


@dataclass
class EvalRun:
    """records: {method: per-query QueryRecord list, all in query order}."""

    records: dict[str, list[QueryRecord]]
    db_xy: np.ndarray
    num_inputs: int = 0
    input_errors: list[str] = field(default_factory=list)
    pair_method: str | None = None
    peer_settings: dict[str, str] = field(default_factory=dict)
    gate_thresholds: dict[str, float] = field(default_factory=dict)   # {method: shipped}
    confidence_names: dict[str, str] = field(default_factory=dict)    # {method: what it is}


OURS_CONFIDENCE = 'inliers of the settled registration'
PEER_CONFIDENCE = {'fpfh_ransac': 'RANSAC inlier correspondences',
                   'scan_context': 'RANSAC inlier correspondences',
                   'kiss_matcher': 'KISS-Matcher final inliers',
                   'bbs': 'BBS score (share of slice points on occupied cells)'}


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _failed_record(stamp: int, T_gt: np.ndarray) -> QueryRecord:
    return QueryRecord(stamp, T_gt, np.zeros(0, np.int64), None, False, {})


class _Peers:
    """Runs the requested peers for one query given our ranking of it."""

    def __init__(self, names: list[str], database, map_clouds: dict[int, np.ndarray],
                 opts: PeerOptions) -> None:
        self.names, self.db, self.clouds, self.opts = list(names), database, map_clouds, opts
        self.sc_index = None
        if 'scan_context' in self.names:
            from hotfloc_core.eval.peers.scan_context import ScanContextIndex

            ids = sorted(map_clouds)
            self.sc_ids = np.array(ids, np.int64)
            self.sc_index = ScanContextIndex(np.stack([self._sc(map_clouds[i]) for i in ids]),
                                             opts.sc_candidates, opts.sc_exhaustive_max)
        self.bbs = None
        if 'bbs' in self.names:
            from hotfloc_core.eval.peers.bbs import BbsMap

            poses = {i: np.asarray(database.pose(i), dtype=np.float64) for i in map_clouds}
            self.bbs = BbsMap(map_clouds, poses)
            self.bbs_ids = np.array(sorted(map_clouds), np.int64)     # ranked by position
            self.bbs_xy = np.array([poses[int(i)][:2, 3] for i in self.bbs_ids]).reshape(-1, 2)

    def settings(self) -> dict[str, str]:
        """{peer: one line of its settings} for the report."""
        o = self.opts
        out = {'fpfh_ransac': f'FPFH + RANSAC, voxel {o.fpfh_voxel_m:g} m, '
                              f'{o.fpfh_iterations} iterations',
               'kiss_matcher': f'KISS-Matcher, voxel {o.kiss_voxel_m:g} m'}
        if self.bbs is not None:
            out['bbs'] = self.bbs.describe()
        if self.sc_index is not None:
            out['scan_context'] = self.sc_index.settings() + \
                ', FPFH + RANSAC on its top-1'
        return {k: v for k, v in out.items() if k in self.names}

    def _sc(self, points: np.ndarray) -> np.ndarray:
        from hotfloc_core.eval.peers.scan_context import scan_context

        o = self.opts
        return scan_context(points, o.sc_rings, o.sc_sectors, o.sc_max_radius_m)

    def _register(self, name: str, query_pts: np.ndarray, cand: int
                  ) -> tuple[np.ndarray | None, float | None]:
        """(T_map_query or None, inlier count: the peer's confidence)."""
        if cand not in self.clouds:
            return None, None
        try:
            if name == 'kiss_matcher':
                from hotfloc_core.eval.peers.kiss_matcher import kiss_matcher

                T, info = kiss_matcher(query_pts, self.clouds[cand], self.opts.kiss_voxel_m)
                conf = info['inliers']
            else:
                from hotfloc_core.eval.peers.fpfh_ransac import fpfh_ransac

                T, info = fpfh_ransac(query_pts, self.clouds[cand], self.opts.fpfh_voxel_m,
                                      self.opts.fpfh_iterations)
                conf = info['correspondences']
        except InputError as exc:
            log.debug('%s on map %d: %s', name, cand, exc)
            return None, None
        return np.asarray(self.db.pose(cand), dtype=np.float64) @ T, float(conf)

    def _bbs(self, query_pts: np.ndarray) -> tuple:
        """(T_map_query or None, BBS score or None, map entries by distance from the estimate,
        timings): the search covers the whole map, so its 'ranking' is by position."""
        t = time.perf_counter()
        try:
            est, conf = self.bbs.localise(query_pts)
        except InputError as exc:
            log.debug('bbs: %s', exc)
            est, conf = None, None
        ms = _ms(t)
        ranked = self.bbs_ids[:0]
        if est is not None:
            gap = np.hypot(*(self.bbs_xy - est[:2, 3]).T)
            ranked = self.bbs_ids[np.argsort(gap, kind='stable')]
        return est, conf, ranked, {'register': ms}

    def run(self, stamp: int, T_gt: np.ndarray, query_pts: np.ndarray, ours: QueryRecord,
            k: int) -> dict[str, QueryRecord]:
        out = {}
        for name in self.names:
            if name == 'scan_context':
                t = time.perf_counter()
                desc = self._sc(query_pts)
                t_desc = _ms(t)
                t = time.perf_counter()
                pos, _ = self.sc_index.search(desc, k)
                ranked = self.sc_ids[pos]
                t_ret = _ms(t)
                t = time.perf_counter()
                est, conf = self._register('fpfh_ransac', query_pts, int(ranked[0])) if len(
                    ranked) else (None, None)
                timings = {'encode': t_desc, 'retrieve': t_ret, 'register': _ms(t)}
            elif name == 'bbs':
                est, conf, ranked, timings = self._bbs(query_pts)
            else:
                # Exactly the pair our registration settled on (the re-ranked top-1 unless the
                # localiser's most-inliers selection picked another of the top candidates).
                ranked = ours.ranked_indices
                pair = ours.matched_index if ours.matched_index is not None else \
                    (int(ranked[0]) if len(ranked) else None)
                t = time.perf_counter()
                est, conf = self._register(name, query_pts, int(pair)) if pair is not None \
                    else (None, None)
                timings = {s: v for s, v in ours.timings_ms.items() if s != 'total'}
                timings['register'] = _ms(t)
            timings['total'] = sum(timings.values())
            # No gate of their own: a peer publishes every estimate (gates.py tunes one).
            out[name] = QueryRecord(stamp, T_gt, np.asarray(ranked, np.int64), est,
                                    est is not None, timings, confidence=conf)
        return out


def settled_summary(res) -> dict:
    """The settled registration of a LocalisationResult as JSON-ready numbers: map entry,
    inliers, correspondences, inlier ratio, fitness, yaw flatness (None = not computed),
    guided, ICP-refined, whether the odometry confirmed it (``odometry_confirmed``: accepted
    below the inlier gate during registration), the query's ``registrations`` and ``icp_runs``
    (``LocalisationResult.work``), and the localiser's reason when it did not
    accept (for tracing a wrong or missing pose without re-running)."""
    reg = res.registration
    out = {'matched_index': None if res.matched_index is None else int(res.matched_index),
           'reason': res.reason, 'odometry_confirmed': bool(res.odometry_confirmed),
           **{k: int(v) for k, v in res.work.items()}}
    if reg is not None:
        flat = getattr(reg, 'yaw_flatness', None)
        out.update({'inliers': int(reg.inlier_count),
                    'correspondences': int(reg.correspondences),
                    'inlier_ratio': float(reg.inlier_ratio), 'fitness': float(reg.fitness),
                    'yaw_flatness': None if flat is None else float(flat),
                    'guided': bool(getattr(reg, 'guided', False)),
                    'refined': bool(reg.refined)})
    return out


def passes_other_gates(localiser: Localiser, res) -> bool:
    """Whether the settled registration passes every gate but ``accept.min_inliers`` (the
    threshold the precision-recall curve sweeps; hotfloc_core.eval.gates). A registration that
    passes all the localiser's gates yet was not accepted was held back by a gate outside the
    localiser (the odometry gate): it counts as failing the other gates."""
    if res.accepted:
        return True
    reg = res.registration
    if reg is None:
        return False
    cand = next((c for c in res.candidates if c.index == res.matched_index), None)
    rerank_ok = cand is None or cand.rerank_score is None or \
        cand.rerank_score >= localiser.min_rerank_score
    ok = bool(reg.inlier_ratio >= localiser.min_inlier_ratio and rerank_ok
              and np.isfinite(reg.T_cand_query).all())
    return ok and reg.inlier_count < localiser.min_inliers


def run_evaluation(localiser: Localiser, queries: Iterable[tuple[Submap, np.ndarray]],
                   rerankers: list[str], peers: list[str] = (),
                   map_clouds: dict[int, np.ndarray] | None = None,
                   peer_options: PeerOptions | None = None, limit: int | None = None,
                   total: int | None = None, progress: bool = True) -> EvalRun:
    """Localise every (submap, T_map_gt) with each re-ranker (and peer); one encoding per query.

    Peers need ``map_clouds`` ({map entry: (N, 3) preprocessed body-frame points}); the
    registration peers use the ranking of 'msgv' when evaluated, else of the first re-ranker.
    A query that cannot be preprocessed counts as a failure for every method. The localiser's
    default re-ranker localises each query first, so its timings are what the node pays; the
    others reuse the query's registration preparation and the candidates it prepared.
    """
    db = localiser.database
    peers = list(peers)
    if peers and not map_clouds:
        raise InputError('the peers need the map clouds (pass the map source)')
    pair_method = 'msgv' if 'msgv' in rerankers else rerankers[0]
    peer_runner = _Peers(peers, db, map_clouds or {}, peer_options or PeerOptions()) \
        if peers else None
    methods = list(rerankers) + peers
    records: dict[str, list[QueryRecord]] = {m: [] for m in methods}
    run = EvalRun(records, map_xy(db), pair_method=pair_method if peers else None,
                  peer_settings=peer_runner.settings() if peer_runner else {},
                  gate_thresholds={m: float(localiser.min_inliers) for m in rerankers},
                  confidence_names={**{m: OURS_CONFIDENCE for m in rerankers},
                                    **{p: PEER_CONFIDENCE[p] for p in peers}})
    timing_order = sorted(rerankers, key=lambda r: r != localiser.default_reranker)
    bar = tqdm(queries, total=limit or total, desc='evaluate', unit='query',
               disable=not progress)
    for n, (submap, T_gt) in enumerate(bar):
        if limit is not None and n >= limit:
            break
        run.num_inputs += 1
        T_gt = np.asarray(T_gt, dtype=np.float64)
        try:
            query = localiser.encode(submap, keep_points=bool(peers))
        except InputError as exc:
            run.input_errors.append(f'{submap.stamp_ns}: {exc}')
            log.warning('query %d (stamp %d): %s', n, submap.stamp_ns, exc)
            for m in methods:
                records[m].append(_failed_record(submap.stamp_ns, T_gt))
            continue
        for name in timing_order:
            res = localiser.localise_encoded(query, name, database=db)
            reg = res.registration
            records[name].append(QueryRecord(
                query.stamp_ns, T_gt, np.array([c.index for c in res.candidates], np.int64),
                estimate_pose(res, db), res.accepted, dict(res.timings_ms), res.matched_index,
                None if reg is None else float(reg.inlier_count),
                passes_other_gates(localiser, res), settled_summary(res)))
        if peer_runner is not None:
            got = peer_runner.run(query.stamp_ns, T_gt, query.points, records[pair_method][-1],
                                  localiser.top_k)
            for name, rec in got.items():
                records[name].append(rec)
    return run


def run_from_poses(database, queries: Iterable[tuple[Submap, np.ndarray]], poses: list,
                   method: str, limit: int | None = None) -> EvalRun:
    """Score poses returned by a replay through the ROS node (``--via-ros``).

    poses: [(stamp_ns, T_map_query (4, 4) or None[, ranked map indices])] in query order. Without
    ranked indices the recalls cannot be measured and come out as 0 for every query.
    """
    gt = []
    for n, (submap, T_gt) in enumerate(queries):
        if limit is not None and n >= limit:
            break
        gt.append((int(submap.stamp_ns), np.asarray(T_gt, dtype=np.float64)))
    by_stamp = {int(p[0]): p for p in poses}
    records = []
    for stamp, T_gt in gt:
        got = by_stamp.get(stamp)
        est = None if got is None or got[1] is None else np.asarray(got[1], dtype=np.float64)
        ranked = np.asarray(got[2], np.int64) if got is not None and len(got) > 2 else \
            np.zeros(0, np.int64)
        records.append(QueryRecord(stamp, T_gt, ranked, est, est is not None, {}))
    return EvalRun({method: records}, map_xy(database), num_inputs=len(gt))
