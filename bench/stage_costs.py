"""CPU cost per stage of MSGV re-ranking and of one registration, on real held-out data.

Stages (process CPU ms, one thread):
- ``msgv``: the MSGV re-ranker (``MSGVReranker.rerank``, polar fusion included) for k
  retrieved candidates seen for the first time (with the default ``msgv.geometry: false``
  that is the polar fusion alone; ``--msgv-geometry`` times MSGV's logit too);
  ``msgv_warm``: the same with the candidates' sides memoised (map entries that the previous
  queries retrieved too);
- ``register``: one ``RegistrationHead.register`` of the query against a candidate whose
  preparation (``prepare``) is done and with the query's preparation memoised (as for the
  2nd..kth candidate of a query, or a map entry in the candidate cache); split into
  ``decode`` (cross blocks of the Geometric Transformer), ``coarse`` (superpoint matching),
  ``fine_weights`` (Sinkhorn per patch group + mutual top-k), ``lgr`` (local-to-global),
  ``covariance`` and ``fitness``;
- ``icp``: ``model.icp.refine_registration`` of that registration with the localiser's
  refinement settings;
- ``prepare_query`` / ``prepare_cand``: the once-per-cloud preparation (for reference).

Queries: ``--queries`` clouds evenly spaced over the session; the registered candidates are
the ``--registrations`` best re-ranked ones of each query. ``--save FILE`` writes the outputs
(MSGV logits and orders, inlier counts, transforms, fitness) and ``--compare FILE`` checks the
current code's outputs against such a file (same orders and inlier counts, logits and
transforms close), which is how an optimisation is shown not to change results.

    OMP_NUM_THREADS=1 .venv/bin/python bench/stage_costs.py [--queries 10] [--repeats 5]
        [--registrations 2] [--profile msgv|register] [--save OUT.npz] [--compare OUT.npz]
"""

from __future__ import annotations

import os

os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _speed_probe import probe_text  # noqa: E402

from hotfloc_core.config import HotflocConfig  # noqa: E402
from hotfloc_core.io.folders import iter_folder  # noqa: E402
from hotfloc_core.localiser import Localiser  # noqa: E402
from hotfloc_core.model import registration as reg_module  # noqa: E402
from hotfloc_core.model.icp import refine_registration  # noqa: E402
from hotfloc_core.types import Submap  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MAP = ROOT / 'bench_out/heldout/maps/eucalypt_dense_s1'
SESSION = ROOT / 'bench_out/heldout/worlds/eucalypt_dense_1/folders/session_01'
SUB_STAGES = ('decode', 'coarse', 'fine_weights', 'lgr', 'covariance', 'fitness')
STAGES = ('msgv', 'msgv_warm', 'register', *SUB_STAGES, 'icp', 'prepare_query', 'prepare_cand')


class Timers:
    """Per-stage CPU seconds of the current repeat (wrapped functions add to them)."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.acc[name] += time.process_time() - t0
        return timed


def instrument(head, timers: Timers) -> None:
    """Time the registration's sub-stages (module functions and head methods it calls)."""
    for name, attr in (('coarse', 'coarse_matches'), ('lgr', 'local_to_global'),
                       ('covariance', 'registration_covariance')):
        setattr(reg_module, attr, timers.wrap(name, getattr(reg_module, attr)))
    for name in ('decode', 'fine_weights'):
        setattr(head, name, timers.wrap(name, getattr(head, name)))
    head._fitness = timers.wrap('fitness', head._fitness)


def pick_queries(n: int) -> list[tuple[np.ndarray, int]]:
    clouds = [(pts, stamp) for _, stamp, pts, _ in iter_folder(SESSION)]
    idx = np.unique(np.linspace(0, len(clouds) - 1, n).round().astype(int))
    return [clouds[i] for i in idx]


def polar_extra(loc, reranker, query, indices, db) -> dict:
    if not getattr(reranker, 'needs_polar', False):
        return {}
    from hotfloc_core.rerank.polar import PolarMaps

    maps = db.polar_maps(indices)
    return {'polar': PolarMaps(query.polar_map, torch.from_numpy(maps),
                               loc.network.polar_weighted)}


def cpu_ms(repeats: int, fn, *args, **kwargs) -> tuple[float, object]:
    """Median CPU ms of ``repeats`` calls ``fn(*args, **kwargs)`` and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn(*args, **kwargs)
        times.append((time.process_time() - t0) * 1e3)
    return float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--queries', type=int, default=10)
    ap.add_argument('--k', type=int, default=20)
    ap.add_argument('--registrations', type=int, default=2,
                    help='best re-ranked candidates registered per query')
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--fine-points', type=int, default=None,
                    help="ICP fine_points (default: the localiser's refine settings)")
    ap.add_argument('--profile', choices=('msgv', 'register'), default=None,
                    help='cProfile that stage (top functions by own time)')
    ap.add_argument('--msgv-geometry', action='store_true',
                    help="compute MSGV's logit in the msgv stage (msgv.geometry: true)")
    ap.add_argument('--save', type=Path, default=None)
    ap.add_argument('--compare', type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cfg = HotflocConfig()
    cfg.msgv.geometry = args.msgv_geometry
    loc = Localiser.from_config(cfg, MAP, rerankers=('msgv',), verify_map=False)
    db, head, reranker = loc.database, loc.network.registration, loc.rerankers['msgv']
    msgv = reranker.msgv
    fl = head.fine_level
    timers = Timers()
    instrument(head, timers)
    prof = cProfile.Profile() if args.profile else None

    rows: dict[str, list[float]] = defaultdict(list)
    out: dict[str, list] = defaultdict(list)
    for qi, (points, stamp) in enumerate(pick_queries(args.queries)):
        with torch.inference_mode():
            query = loc.encode(Submap(points, stamp))
            indices, scores = db.search(query.global_desc, args.k)
            indices = np.asarray(indices, np.int64).reshape(-1)
            scores = np.asarray(scores, np.float64).reshape(-1)
            cands = [loc.candidate_cache.levels(db, int(i), 'cpu') for i in indices]
            extra = polar_extra(loc, reranker, query, indices, db)
            if prof and args.profile == 'msgv':
                prof.enable()
            times = []
            for _ in range(args.repeats):      # cold: no candidate side memoised
                getattr(msgv, 'clear_candidate_memo', lambda: None)()
                t0 = time.process_time()
                order, rr = reranker.rerank(query.levels, cands, scores, **extra)
                times.append((time.process_time() - t0) * 1e3)
            rows['msgv'].append(float(np.median(times)))
            ms, (order_w, _) = cpu_ms(args.repeats, reranker.rerank, query.levels, cands,
                                      scores, **extra)
            if prof:
                prof.disable()
            rows['msgv_warm'].append(ms)
            assert np.array_equal(order, order_w)
            out['order'].append(np.asarray(order))
            out['rerank_score'].append(np.asarray(rr))
            out['msgv_logit'].append(msgv.logits(query.levels, cands).double().numpy())

            ms, _ = cpu_ms(1, head.prepare, query.levels)
            rows['prepare_query'].append(ms)
            for j in order[:args.registrations]:
                c = cands[int(j)]
                ms, prep = cpu_ms(1, head.prepare, c)
                rows['prepare_cand'].append(ms)
                head.register(query.levels, c, cand_prepared=prep)  # memoises the query
                sub = defaultdict(list)
                times = []
                for _ in range(args.repeats):
                    timers.acc.clear()
                    if prof and args.profile == 'register':
                        prof.enable()
                    t0 = time.process_time()
                    reg = head.register(query.levels, c, cand_prepared=prep)
                    times.append((time.process_time() - t0) * 1e3)
                    if prof:
                        prof.disable()
                    for s in SUB_STAGES:
                        sub[s].append(timers.acc.get(s, 0.0) * 1e3)
                rows['register'].append(float(np.median(times)))
                for s in SUB_STAGES:
                    rows[s].append(float(np.median(sub[s])))
                qx, cx = query.levels[fl].xyz.numpy(), c[fl].xyz.numpy()
                r = loc.refine
                # as Localiser._refine_pair calls it (fine_points where the settings have it)
                fine = getattr(r, 'fine_points', None) if args.fine_points is None \
                    else args.fine_points
                extra_icp = {} if fine is None else {'fine_points': fine}
                extra_icp['search'] = getattr(r, 'search', None)
                ms, refined = cpu_ms(
                    args.repeats, refine_registration, reg, qx, cx, head.acceptance_radius_m,
                    r.radii_m, r.iterations, r.tolerance_m, r.hypotheses, r.screen_points,
                    **extra_icp)
                rows['icp'].append(ms)
                out['inliers'].append(reg.inlier_count)
                out['correspondences'].append(reg.correspondences)
                out['T'].append(np.asarray(reg.T_cand_query))
                out['fitness'].append(reg.fitness)
                out['icp_inliers'].append(refined.inlier_count)
        print(f'query {qi}: msgv {rows["msgv"][-1]:.1f} ms, register '
              f'{np.mean(rows["register"][-args.registrations:]):.1f} ms, inliers '
              f'{out["inliers"][-args.registrations:]}', flush=True)

    load = os.getloadavg()
    print(f'\nCPU ms per stage (median of {args.repeats} repeats per item, mean over items; '
          f'{args.threads} thread(s); load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; '
          f'{probe_text()})')
    print(f'{"stage":<16}{"mean":>9}{"p50":>9}{"max":>9}{"n":>5}')
    for s in STAGES:
        v = np.asarray(rows[s])
        if len(v):
            print(f'{s:<16}{v.mean():9.1f}{np.median(v):9.1f}{v.max():9.1f}{len(v):5d}')
    if prof:
        pstats.Stats(prof).sort_stats('tottime').print_stats(25)

    arrays = {key: np.stack([np.asarray(x) for x in val]) for key, val in out.items()}
    if args.save:
        np.savez(args.save, **arrays)
        print(f'outputs saved to {args.save}')
    if args.compare:
        ref = np.load(args.compare)
        ok = True
        for key in ('order', 'inliers', 'correspondences', 'icp_inliers'):
            same = np.array_equal(ref[key], arrays[key])
            ok &= same
            print(f'{key:<16} {"identical" if same else "DIFFERENT"}')
        for key in ('msgv_logit', 'rerank_score', 'T', 'fitness'):
            diff = float(np.abs(ref[key] - arrays[key]).max())
            print(f'{key:<16} max |diff| {diff:.2e}')
        print('outputs match the reference' if ok else 'OUTPUTS DIFFER from the reference')


if __name__ == '__main__':
    main()
