"""How to pick the pose among the top-N retrieved candidates: first that passes the gates vs
the registration with most inliers, with and without ICP refinement of the --refine
registrations with most inliers (the Localiser's ``refine`` section). Registers each validation
query against its descriptor top-N and prints, per policy and N, the share of queries whose
chosen pose is a success (RTE < 2 m, RRE < 5 deg), the top-N recall (a true match within
--radius among the N) and, for the default gates, the share accepted and their precision.

    .venv/bin/python bench/registration_selection.py weights/cpu-small.safetensors \\
        data/train/val/mixed_200{0,1,2,3} --top-n 10 --json bench_out/reg_selection.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights')
    ap.add_argument('data', nargs='+')
    ap.add_argument('--queries', type=int, default=160)
    ap.add_argument('--top-n', type=int, default=10)
    ap.add_argument('--radius', type=float, default=3.0)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--head', nargs='*', default=[], metavar='KEY=VALUE',
                    help='registration head settings to try (model.registration names, e.g. '
                         'num_correspondences=256)')
    ap.add_argument('--refine', type=int, default=None,
                    help='registrations refined by ICP (default: config refine.candidates)')
    ap.add_argument('--refine-hypotheses', type=int, default=None,
                    help='runner-up LGR hypotheses refined too (default: config '
                         'refine.hypotheses)')
    ap.add_argument('--screen-points', type=int, default=None,
                    help='query points of the first ICP stage (default: config '
                         'refine.screen_points; 0 = all)')
    ap.add_argument('--json', type=Path, default=None)
    args = ap.parse_args(argv)

    import numpy as np
    import torch
    from _head_settings import apply_head_settings
    from tqdm import tqdm

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.errors import HotflocError
    from hotfloc_core.geometry import rre_deg, rte_m
    from hotfloc_core.localiser import RefineSettings
    from hotfloc_core.model.icp import refine_registration
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.train.datasets import SubmapSet
    from hotfloc_core.train.validation import ValidationSplit, encode_all

    torch.set_num_threads(args.threads)
    cfg = HotflocConfig()
    refine_n = cfg.refine.candidates if args.refine is None else args.refine
    if args.refine_hypotheses is not None:
        cfg.refine.hypotheses = args.refine_hypotheses
    if args.screen_points is not None:
        cfg.refine.screen_points = args.screen_points
    net = load_network(args.weights)
    apply_head_settings(net.registration, args.head)
    data = SubmapSet.load(args.data, Preprocessor.from_config(cfg.preprocess), args.cache)
    split = ValidationSplit.make(data, args.radius, args.queries)
    db_desc, db_levels = encode_all(net, data, split.database, 'cpu')
    q_desc, q_levels = encode_all(net, data, split.queries, 'cpu')
    top = torch.cdist(q_desc, db_desc).topk(args.top_n, largest=False).indices.numpy()
    def success(T, T_gt) -> bool:
        T = np.asarray(T, dtype=np.float64)
        return bool(rte_m(T, T_gt) < cfg.eval.success_rte_m
                    and rre_deg(T, T_gt) < cfg.eval.success_rre_deg)

    rows = []
    for qi in tqdm(range(len(split.queries)), desc='register top-N'):
        q = int(split.queries[qi])
        for rank, c in enumerate(top[qi]):
            cand = int(split.database[c])
            row = {'query': qi, 'rank': rank, 'true': bool(data.distance(q, cand) <= args.radius)}
            try:
                with torch.no_grad():
                    res = net.registration.register(q_levels[qi], db_levels[c])
            except HotflocError:
                row.update(inliers=0, ratio=0.0, success=False, inliers_refined=0,
                           ratio_refined=0.0, success_refined=False)
                rows.append(row)
                continue
            T_gt = data.T_cand_query(cand, q)
            head = net.registration
            ref = refine_registration(res, q_levels[qi][head.fine_level].xyz.numpy(),
                                      db_levels[c][head.fine_level].xyz.numpy(),
                                      head.acceptance_radius_m, tuple(cfg.refine.radii_m),
                                      cfg.refine.iterations, cfg.refine.tolerance_m,
                                      cfg.refine.hypotheses, cfg.refine.screen_points,
                                      cfg.refine.fine_points,
                                      RefineSettings.from_config(cfg.refine).search)
            row.update(inliers=int(res.inlier_count), ratio=float(res.inlier_ratio),
                       success=success(res.T_cand_query, T_gt),
                       inliers_refined=int(ref.inlier_count),
                       ratio_refined=float(ref.inlier_ratio),
                       success_refined=success(ref.T_cand_query, T_gt))
            rows.append(row)
    a = cfg.accept
    by_q = [[r for r in rows if r['query'] == qi] for qi in range(len(split.queries))]

    def gate(r, sfx=''):
        return r['inliers' + sfx] >= a.min_inliers and r['ratio' + sfx] >= a.min_inlier_ratio

    def most(rs, sfx=''):
        return max(rs, key=lambda r: (r['inliers' + sfx], -r['rank']))

    def accepted(chosen, sfx=''):
        ok = [r for r in chosen if gate(r, sfx)]
        return {'accepted': len(ok) / len(chosen),
                'precision': float(np.mean([r['success' + sfx] for r in ok])) if ok else 0.0}

    summary = []
    for n in sorted({1, 3, 5, 10, 20, 30, args.top_n} & set(range(1, args.top_n + 1))):
        first = [next((r for r in rs[:n] if gate(r)), rs[0]) for rs in by_q]
        plain = [most(rs[:n]) for rs in by_q]
        refined = [most(sorted(rs[:n], key=lambda r: (-r['inliers'], r['rank']))[:refine_n],
                        '_refined') for rs in by_q] if refine_n else plain
        summary.append({
            'n': n, 'recall_at_n': float(np.mean([any(r['true'] for r in rs[:n]) for rs in by_q])),
            'success_first_passing': float(np.mean([r['success'] for r in first])),
            'success_most_inliers': float(np.mean([r['success'] for r in plain])),
            'gate_most_inliers': accepted(plain),
            f'success_most_inliers_refine{refine_n}': float(np.mean(
                [r['success_refined' if refine_n else 'success'] for r in refined])),
            f'gate_most_inliers_refine{refine_n}': accepted(refined,
                                                            '_refined' if refine_n else ''),
            'any_success': float(np.mean([any(r['success'] for r in rs[:n]) for rs in by_q])),
            'any_success_refined': float(np.mean([any(r['success_refined'] for r in rs[:n])
                                                  for rs in by_q]))})
        print(json.dumps(summary[-1]), flush=True)
    if args.json:
        args.json.write_text(json.dumps({'weights': args.weights, 'head': args.head,
                                         'summary': summary,
                                         'rows': rows}, indent=0))
    return 0


if __name__ == '__main__':
    sys.exit(main())
