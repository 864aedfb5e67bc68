"""Registration policy: how many re-ranked candidates to register, and when to stop.

Per validation world a map of session 0 is built with the weights (``write_map_from_clouds``,
the build-map path) and every later-session submap with a map entry within --radius is
localised by the real ``Localiser`` once per policy (a fresh Localiser and encoding per policy, so
no policy's time benefits from caches another one warmed; within a policy the candidate cache
works across queries as in the node). Per policy:
success of the settled pose (SR all: RTE < 2 m and RRE < 5 deg, gates ignored), what the node
would publish (localised / wrong / silent), registrations per query and the mean time of the
re-rank + register stages.

    .venv/bin/python bench/policy.py weights/cpu-small.safetensors \
        data/train/val/mixed_200{0,1,2,3} --json bench_out/policy.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from _speed_probe import load_and_probe_text  # noqa: E402

# name -> (selection, max_registrations, confident_inliers); adaptive uses the config's
# accept.free_registrations / promising_inliers / agree_* (agreement off where named)
POLICIES = {
    'all 20, most inliers': ('most_inliers', 20, 0),
    'top 5, most inliers': ('most_inliers', 5, 0),
    'top 2, most inliers': ('most_inliers', 2, 0),
    'top 1': ('first_passing', 1, 0),
    'top 5, first passing': ('first_passing', 5, 0),
    'adaptive, up to 5, no agreement': ('adaptive', 5, 0),
    'adaptive, up to 5 (default)': ('adaptive', 5, 0),
}
AGREEMENT_OFF = {'adaptive, up to 5, no agreement'}    # accept.agree_inliers 0


def _counted(fn, name: str, calls: dict):
    """``fn`` that also counts its calls in ``calls[name]``."""
    def counting(*a, **k):
        calls[name] += 1
        return fn(*a, **k)
    return counting


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('data', nargs='+', help='validation worlds (simulator runs)')
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--reranker', default=None, help='default: the config reranker')
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--limit', type=int, default=None, help='queries per world (smoke runs)')
    ap.add_argument('--json', default=None)
    ap.add_argument('--policies', default=None,
                    help="'|'-separated policy-name substrings (default: every policy)")
    ap.add_argument('--head', nargs='*', default=[], metavar='KEY=VALUE',
                    help='registration head inference settings (model.registration names)')
    ap.add_argument('--set', nargs='*', default=[], metavar='SECTION.KEY=VALUE',
                    help='config overrides, e.g. refine.hypotheses=0 accept.min_inliers=60')
    args = ap.parse_args(argv)
    policies = {name: p for name, p in POLICIES.items()
                if args.policies is None or any(s in name for s in args.policies.split('|'))}
    if not policies:
        raise SystemExit(f'--policies {args.policies!r} names none of {list(POLICIES)}')

    import torch
    from _head_settings import apply_config_settings, apply_head_settings
    from tqdm import tqdm

    from hotfloc_core import localiser as localiser_module
    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.eval.report import write_json
    from hotfloc_core.geometry import rre_deg, rte_m
    from hotfloc_core.localiser import Localiser, estimate_pose
    from hotfloc_core.mapping import write_map_from_clouds
    from hotfloc_core.model.icp import refine_registration
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.types import Submap

    cfg = HotflocConfig()
    apply_config_settings(cfg, args.set)
    cfg.runtime.num_threads = args.threads
    torch.set_num_threads(args.threads)
    reranker = args.reranker or cfg.reranker
    net = load_network(args.weights)
    identity = Preprocessor(min_range_m=0.0, crop_radius_m=1e3, voxel_size_m=1e-3,
                            max_points=10 ** 7, min_points=1)
    rows = {name: {'success': [], 'accepted': [], 'registrations': [], 'refinements': [],
                   'ms': []}
            for name in policies}
    with tempfile.TemporaryDirectory() as tmp:
        for w, world in enumerate(args.data):
            data = SubmapSet.load([world], Preprocessor.from_config(cfg.preprocess), args.cache)
            db = np.flatnonzero(data.session == data.session.min())
            qs = np.flatnonzero(data.session != data.session.min())
            qs = qs[data.distance(qs[:, None], db[None, :]).min(1) <= args.radius][:args.limit]
            path = Path(tmp) / f'map{w}'
            # clouds are already preprocessed: the identity preprocessor keeps them as they are
            write_map_from_clouds(path, net.encode, net.fingerprint(), net.level_dims, identity,
                                  [data.points[i] for i in db], data.poses[db],
                                  np.arange(len(db)), world)
            for name, (selection, n_reg, confident) in policies.items():
                # a fresh Localiser and query encoding per policy: no policy runs on the
                # candidate cache, MSGV memo or query context another one warmed
                loc = Localiser.from_config(cfg, path, args.weights, rerankers=(reranker,))
                loc.preprocessor = identity
                apply_head_settings(loc.network.registration, args.head)
                loc.selection, loc.max_registrations = selection, n_reg
                loc.confident_inliers = confident
                loc.agree_inliers = 0 if name in AGREEMENT_OFF else cfg.accept.agree_inliers
                calls = {'_register_pair': 0, 'refine_registration': 0}
                loc._register_pair = _counted(loc._register_pair, '_register_pair', calls)
                # ICP runs (the head's start and the polar yaw start count one each)
                localiser_module.refine_registration = _counted(
                    refine_registration, 'refine_registration', calls)
                for q in tqdm(qs, desc=f'{Path(world).name}: {name}', leave=False):
                    query = loc.encode(Submap(data.points[q], int(q)))
                    calls.update(dict.fromkeys(calls, 0))
                    t0 = time.perf_counter()
                    res = loc.localise_encoded(query, reranker)
                    ms = (time.perf_counter() - t0) * 1e3
                    T, T_gt = estimate_pose(res, loc.database), data.poses[q]
                    ok = T is not None and rte_m(T, T_gt) < cfg.eval.success_rte_m and \
                        rre_deg(T, T_gt) < cfg.eval.success_rre_deg
                    r = rows[name]
                    r['success'].append(ok)
                    r['accepted'].append(res.accepted)
                    r['registrations'].append(calls['_register_pair'])
                    r['refinements'].append(calls['refine_registration'])
                    r['ms'].append(ms)
    out = {'weights': args.weights, 'reranker': reranker, 'data': args.data,
           'threads': args.threads, 'head': args.head, 'policies': {}}
    print(f'{len(next(iter(rows.values()))["success"])} queries, reranker {reranker}, '
          f'head settings {args.head or "as shipped"}, '
          f'{args.threads} thread(s); SR all = settled pose within 2 m / 5 deg (gates ignored)')
    print(load_and_probe_text())
    print(f"{'policy':<30} SR all  localised  wrong  silent  registrations  ICP  "
          'ms (rerank+reg)')
    for name, r in rows.items():
        s, a = np.array(r['success']), np.array(r['accepted'])
        m = {'sr_all': float(s.mean()), 'localised': float((s & a).mean()),
             'wrong': float((~s & a).mean()), 'silent': float((~a).mean()),
             'registrations_mean': float(np.mean(r['registrations'])),
             'refinements_mean': float(np.mean(r['refinements'])),
             'ms_mean': float(np.mean(r['ms'])), 'ms_p95': float(np.percentile(r['ms'], 95)),
             'policy': dict(zip(('selection', 'max_registrations', 'confident_inliers'),
                                POLICIES[name]))}
        out['policies'][name] = m
        print(f"{name:<30} {m['sr_all']:.3f}   {m['localised']:.3f}      {m['wrong']:.3f}  "
              f"{m['silent']:.3f}   {m['registrations_mean']:5.2f}          "
              f"{m['refinements_mean']:4.2f} "
              f"{m['ms_mean']:.0f} (p95 {m['ms_p95']:.0f})")
    if args.json:
        write_json(out, args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())
