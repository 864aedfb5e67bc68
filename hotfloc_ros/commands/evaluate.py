"""`hotfloc evaluate QUERIES --map MAP`: replay queries through the Localiser, paper metrics."""

from __future__ import annotations

import argparse
import logging
from itertools import islice
from pathlib import Path

from hotfloc_core.config import RERANKER_NAMES

log = logging.getLogger(__name__)

RERANKER_CHOICES = (*RERANKER_NAMES, 'all')


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('queries', help='query bag (rosbag2 dir / .mcap / .db3) or folder dataset')
    p.add_argument('--map', required=True, help='map database directory (hotfloc build-map)')
    p.add_argument('--cloud-topic', default=None, help='PointCloud2 topic (bags; auto if one)')
    p.add_argument('--gt-topic', default=None,
                   help='ground-truth pose topic (PoseStamped/Odometry or /tf:CHILD_FRAME, '
                        'TF chains composed; bags; auto if one)')
    p.add_argument('--reranker', choices=RERANKER_CHOICES, default=None,
                   help='re-ranker to evaluate; all = none, sgv, polar, msgv (and terrain on a '
                        'map of aerial tiles) sharing one encoding (default: config reranker)')
    p.add_argument('--radii', default=None,
                   help='comma-separated recall radii in metres (default: eval.recall_radii_m)')
    p.add_argument('--json', default=None, help='write the metrics JSON here')
    p.add_argument('--report', default=None,
                   help='write report.md, metrics.json and PNG plots into this directory')
    p.add_argument('--peers', nargs='?', const='all', default=None,
                   help='also run peers: all (= scan_context,fpfh_ransac,kiss_matcher) or a '
                        "comma list of those and bbs (hdl_global_localization's branch-and-"
                        'bound scan matching, ~5-15 s per query); needs the map source, see '
                        '--map-source')
    p.add_argument('--map-source', default=None,
                   help='bag/folder the map was built from (peers; default: the manifest source)')
    p.add_argument('--weights', default=None, help='weights file (default: shipped weights)')
    p.add_argument('--config', default=None, help='YAML config (default: config/default.yaml)')
    p.add_argument('--device', default=None, help='torch device (default: runtime.device)')
    p.add_argument('--limit', type=int, default=None, help='evaluate only the first N queries')
    p.add_argument('--no-verify', action='store_true',
                   help='skip the map checksum check at open (maps you trust)')
    p.add_argument('--skip-damaged', action='store_true',
                   help='use a damaged map without its damaged entries (checks the map even '
                        'with --no-verify; a warning says how many were dropped)')
    p.add_argument('--every', type=int, default=1, metavar='N',
                   help='evaluate every N-th query (a spread-out subsample; before --limit)')
    p.add_argument('--via-ros', action='store_true',
                   help='replay through a live localiser node (rclpy) instead of in-process')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--odom-topic', default=None,
                   help='nav_msgs/Odometry topic of the query bag for the odometry gate '
                        '(accept.odometry; default: /odom or the only one; none = no gate)')


def parse_radii(text: str | None, default: list[float]) -> list[float]:
    from hotfloc_core.errors import InputError

    if not text:
        return [float(r) for r in default]
    try:
        radii = [float(t) for t in text.split(',') if t.strip()]
    except ValueError as exc:
        raise InputError(f'--radii: expected comma-separated metres, got {text!r}') from exc
    if not radii or any(r <= 0 for r in radii):
        raise InputError(f'--radii: radii must be positive metres, got {text!r}')
    return radii


def parse_peers(text: str | None) -> list[str]:
    from hotfloc_core.errors import InputError
    from hotfloc_core.eval.peers import ALL_PEERS, PEER_NAMES

    if not text:
        return []
    names = list(ALL_PEERS) if text == 'all' else [t.strip() for t in text.split(',') if t]
    bad = [n for n in names if n not in PEER_NAMES]
    if bad:
        raise InputError(f'--peers: unknown {bad}; choose from {list(PEER_NAMES)} or all')
    return names


def manifest_sources(database) -> list[str]:
    """The source paths recorded in the map manifest (a list; one per build/append)."""
    manifest = getattr(database, 'manifest', None) or {}
    src = manifest.get('source') if isinstance(manifest, dict) else None
    if not src:
        return []
    return [str(s) for s in (src if isinstance(src, list) else [src])]


def _with_odometry_gate(localiser, args, cfg, queries):
    """The localiser behind the odometry gate (the node gates its fixes the same way): with
    the query bag's odometry, or without it (``--odom-topic none`` or a bag without odometry)
    behind the gate's speed bound (``accept.odometry.max_speed_mps``; 0 = ungated);
    -> (localiser, label of what gates it, or None)."""
    from hotfloc_core.odometry_gate import GatedLocaliser, read_bag_odometry

    gate = cfg.accept.odometry
    if not gate.enabled:
        return localiser, None
    odo = None if args.odom_topic == 'none' else \
        read_bag_odometry(args.queries, args.odom_topic, exclude=(str(queries.pose_topic),))
    if odo is not None:
        return GatedLocaliser(localiser, gate, odo.track), odo.topic
    if gate.max_speed_mps <= 0:
        return localiser, None
    return GatedLocaliser(localiser, gate, None), f'none, speed bound {gate.max_speed_mps:g} m/s'



def _odometry_gate_summary(localiser, topic: str | None) -> dict:
    """Payload entry ``odometry_gate`` {topic, per re-ranker GateStats}; printed too."""
    if topic is None:
        return {}
    stats = localiser.stats()
    for name, s in stats.items():
        print(f"odometry gate ({topic}), {name}: {s['held']} accepted fixes held back, "
              f"{s['confirmed']} confirmed jumps, {s['checked']} checked")
    return {'odometry_gate': {'topic': topic, 'stats': stats}}


def run(args: argparse.Namespace) -> int:
    import os

    # Spinning OpenMP threads slow 2-thread torch ~10x on a shared machine (docs/performance.md);
    # must be set before torch loads libgomp.
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    from hotfloc_core import __version__
    from hotfloc_core.config import load_config
    from hotfloc_core.config_base import to_dict
    from hotfloc_core.database import is_aerial_map
    from hotfloc_core.errors import InputError
    from hotfloc_core.eval.ground_truth import load_map_clouds
    from hotfloc_core.eval.report import (
        build_payload,
        gated_peers_table,
        operating_table,
        results_table,
        write_json,
        write_markdown,
    )
    from hotfloc_core.eval.runner import RERANKERS, PeerOptions, run_evaluation
    from hotfloc_core.io import open_source
    from hotfloc_core.localiser import Localiser

    cfg = load_config(args.config)
    if args.skip_damaged:   # also for the replay node of --via-ros
        cfg.node.skip_damaged_entries = True
    radii = parse_radii(args.radii, cfg.eval.recall_radii_m)
    peers = parse_peers(args.peers)
    choice = args.reranker or cfg.reranker
    rerankers = list(RERANKERS) if choice == 'all' else [choice]
    queries = open_source(args.queries, args.cloud_topic, args.gt_topic,
                          cfg.build.max_pose_gap_s)
    odom_topic = None
    if args.via_ros:
        from hotfloc_core.eval.runner import run_from_poses

        if args.every != 1:
            raise InputError('--via-ros replays every query; --every is not supported')
        from hotfloc_ros.replay_ros import replay_via_ros

        if len(rerankers) != 1 or peers:
            raise InputError('--via-ros evaluates one re-ranker and no peers')
        localiser = Localiser.from_config(cfg, args.map, args.weights, device=args.device,
                                          rerankers=tuple(rerankers),
                                          verify_map=not args.no_verify,
                                          skip_damaged=args.skip_damaged)
        poses = replay_via_ros(queries=args.queries, map_path=args.map, weights=args.weights,
                               config=cfg, reranker=rerankers[0], cloud_topic=args.cloud_topic,
                               gt_topic=args.gt_topic, limit=args.limit,
                               progress=not args.no_progress)
        run_data = run_from_poses(localiser.database, queries, poses, rerankers[0],
                                  limit=args.limit)
    else:
        localiser = Localiser.from_config(cfg, args.map, args.weights, device=args.device,
                                          rerankers=tuple(rerankers),
                                          verify_map=not args.no_verify,
                                          skip_damaged=args.skip_damaged)
        aerial = is_aerial_map(localiser.database)
        rerankers = [r for r in rerankers if r in localiser.rerankers and   # 'all': what it has
                     (aerial or r != 'terrain' or choice == 'terrain')]
        localiser, odom_topic = _with_odometry_gate(localiser, args, cfg, queries)
        map_clouds = None
        if peers:
            sources = [args.map_source] if args.map_source else \
                manifest_sources(localiser.database)
            if not sources or not all(Path(s).exists() for s in sources):
                raise InputError(f'--peers needs the map source clouds; pass --map-source '
                                 f'(manifest sources: {sources})')
            map_clouds = {}
            for source in sources:
                map_clouds.update(load_map_clouds(source, localiser.database,
                                                  localiser.preprocessor))
            for i in getattr(localiser.database, 'dropped_entries', ()):   # --skip-damaged
                map_clouds.pop(i, None)     # the peers search the same entries as we do
        every = max(1, args.every)
        run_data = run_evaluation(localiser, islice(queries, 0, None, every), rerankers, peers,
                                  map_clouds,
                                  PeerOptions(sc_max_radius_m=cfg.preprocess.crop_radius_m),
                                  limit=args.limit, total=-(-len(queries) // every),
                                  progress=not args.no_progress)
    payload = build_payload(
        run_data, radii_m=radii, map_path=args.map, queries=args.queries,
        weights=args.weights or 'shipped default', config=to_dict(cfg), version=__version__,
        success_rte_m=cfg.eval.success_rte_m, success_rre_deg=cfg.eval.success_rre_deg,
        pr_success_radius_m=cfg.eval.pr_success_radius_m or None,
        model_fingerprint=localiser.network.fingerprint(),
        extra={'via_ros': bool(args.via_ros), **_odometry_gate_summary(localiser, odom_topic)})
    print('What the node publishes (percent of queries; gates as configured):')
    print(operating_table(payload))
    gated = gated_peers_table(payload)
    if gated:
        print(f"Peers behind a gate tuned to {100 * payload['peer_gate']['precision_target']:.1f}"
              f" % precision ({payload['peer_gate']['target_from']}), test split:")
        print(gated)
    print('Paper protocol (gates ignored):')
    print(results_table(payload))
    for name, text in run_data.peer_settings.items():
        print(f'peer {name}: {text}')
    if args.json:
        write_json(payload, args.json)
        log.info('metrics JSON written to %s', args.json)
    if args.report:
        from hotfloc_core.eval.plots import write_plots

        out = Path(args.report)
        write_json(payload, out / 'metrics.json')
        plots = write_plots(run_data, out, radii, cfg.eval.success_rte_m,
                            cfg.eval.success_rre_deg)
        write_markdown(payload, out / 'report.md', plots)
        log.info('report written to %s', out / 'report.md')
    return 0
