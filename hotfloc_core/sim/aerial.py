"""Nadir ALS (aerial) tiles of a world, on a square grid over the tracks.

Each tile's frame is axis-aligned with the map, origin at the tile centre on the ground
(T_map_tile is a pure translation); points (N, 3) float32 in the tile frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hotfloc_core.geometry import make_transform
from hotfloc_core.sim.lidar import aerial_tile
from hotfloc_core.sim.session import voxelise
from hotfloc_core.sim.world import World, make_scene, session_layout, session_mesh

log = logging.getLogger(__name__)


@dataclass
class AerialData:
    """tiles: K arrays (N_i, 3) float32 tile frame; T_map_tile: (K, 4, 4) float64."""

    tiles: list[np.ndarray]
    T_map_tile: np.ndarray
    stamp_ns: int


def tile_centres(world: World, spacing: float, max_track_distance: float) -> np.ndarray:
    """Grid centres (K, 2) within ``max_track_distance`` of a track."""
    b = world.bounds
    xs = np.arange(b[0] + spacing / 2, b[2], spacing)
    ys = np.arange(b[1] + spacing / 2, b[3], spacing)
    gx, gy = np.meshgrid(xs, ys, indexing='xy')
    c = np.column_stack([gx.ravel(), gy.ravel()])
    d = np.min(np.stack([t.tree.query(c)[0] for t in world.tracks]), axis=0)
    return c[d <= max_track_distance]


def simulate_aerial(world: World, session: int = 0, stamp_ns: int = 0, scene=None,
                    progress: bool = False) -> AerialData:
    """ALS tiles of the world as it is in ``session`` (default: the database session);
    ``scene``: that session's prebuilt RaycastingScene to reuse."""
    spec = world.preset.aerial
    if scene is None:
        scene = make_scene(*session_mesh(world, session_layout(world, session)))
    centres = tile_centres(world, spec.tile_spacing_m, spec.tile_spacing_m * 0.75)
    z = world.terrain.height(centres) if len(centres) else np.zeros(0)
    tiles, poses = [], []
    items = enumerate(zip(centres, z))
    if progress:
        from tqdm import tqdm
        items = tqdm(items, total=len(centres), desc='aerial', unit='tile', leave=False)
    for k, (c, zz) in items:
        rng = np.random.default_rng([world.seed, 5000, k])
        pts = aerial_tile(scene, spec, c, float(zz), rng)
        T = make_transform(np.eye(3), [c[0], c[1], zz])
        tiles.append(voxelise(pts - T[:3, 3].astype(np.float32), spec.voxel_m))
        poses.append(T)
    log.info('aerial: %d tiles', len(tiles))
    return AerialData(tiles, np.array(poses).reshape(-1, 4, 4), stamp_ns)
