"""Shared by the cross-source benches (cross_source.py, fit_terrain_weights.py): their common
arguments, and one world's ground submaps against its ALS tiles with the tiles encoded once."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def add_world_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument('weights')
    ap.add_argument('worlds', nargs='+', help='simulator runs with aerial/ tiles')
    ap.add_argument('--session', default='session_01')
    ap.add_argument('--radius', type=float, default=30.0)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--cache', default='cache/train')
    ap.add_argument('--json', default=None)


@dataclass
class AerialWorld:
    """tiles / ground: SubmapSets (preprocessed points, T_map_body); dist (G, T) float64 2-D
    metres from every ground submap to every tile; queries: the ground submaps with a tile
    within the radius; tile_levels / tile_desc (T, D): the tiles' encodings, made once (the
    same LevelFeatures objects for every query, so the re-rankers' per-entry memos hit)."""

    tiles: object
    ground: object
    dist: np.ndarray
    queries: np.ndarray
    tile_levels: list
    tile_desc: np.ndarray
    tile_polar_maps: object


def load_world(world: str, net, preprocessor, args) -> AerialWorld:
    import torch

    from hotfloc_core.train.datasets import SubmapSet

    tiles = SubmapSet.load([str(Path(world) / 'aerial')], preprocessor, args.cache)
    ground = SubmapSet.load([str(Path(world) / 'folders' / args.session)], preprocessor,
                            args.cache)
    dist = np.linalg.norm(ground.poses[:, None, :2, 3] - tiles.poses[None, :, :2, 3], axis=-1)
    with torch.no_grad():
        enc = [net.encode([torch.from_numpy(p)]) for p in tiles.points]
    maps = None if enc[0].polar_maps is None else torch.cat([e.polar_maps for e in enc])
    return AerialWorld(tiles, ground, dist, np.flatnonzero(dist.min(1) <= args.radius),
                       [e.cloud(0) for e in enc],
                       torch.cat([e.global_desc for e in enc]).numpy(), maps)
