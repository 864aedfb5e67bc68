"""`hotfloc build-map SOURCE -o MAP`: encode a prior session into a map database."""

from __future__ import annotations

import argparse
import json
import logging

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('source', help='prior session: rosbag2 dir / .mcap / .db3, or folder dataset')
    p.add_argument('-o', '--output', required=True, metavar='MAP', help='map database directory')
    p.add_argument('--cloud-topic', default=None, help='PointCloud2 topic (bags; auto if one)')
    p.add_argument('--pose-topic', default=None,
                   help='pose topic: PoseStamped, PoseWithCovarianceStamped, Odometry, or '
                        '/tf:CHILD_FRAME or /tf:MAP_FRAME>CHILD_FRAME, TF chains composed '
                        '(bags; auto if one, else /gt_pose)')
    p.add_argument('--weights', default=None, help='weights file (default: shipped weights)')
    p.add_argument('--config', default=None, help='YAML config (default: config/default.yaml)')
    p.add_argument('--device', default=None, help='torch device (default: runtime.device)')
    p.add_argument('--overwrite', action='store_true',
                   help='replace an existing map (atomically, once the new one is complete)')
    p.add_argument('--append', action='store_true', help='add this session to an existing map')
    p.add_argument('--keyframe-spacing', type=float, default=None, metavar='M',
                   help='keep submaps at least M metres apart (default: build.keyframe_spacing_m)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    import torch

    from hotfloc_core.config import load_config
    from hotfloc_core.mapping import build_map
    from hotfloc_core.model.network import load_network
    from hotfloc_core.preprocess import Preprocessor

    overrides = {}
    if args.keyframe_spacing is not None:
        overrides = {'build': {'keyframe_spacing_m': args.keyframe_spacing}}
    cfg = load_config(args.config, overrides)
    device = args.device or cfg.runtime.device
    if str(device) == 'cpu':
        torch.set_num_threads(cfg.runtime.num_threads)
    network = load_network(args.weights, device)
    summary = build_map(args.source, args.output, network.encode, network.fingerprint(),
                        network.level_dims, Preprocessor.from_config(cfg.preprocess), cfg,
                        cloud_topic=args.cloud_topic, pose_topic=args.pose_topic,
                        overwrite=args.overwrite, append=args.append,
                        progress=not args.no_progress)
    print(json.dumps(summary, indent=2))
    return 0
