"""Cross-source terrain re-ranking: trunk levelling, DEM alignment, aerial-map detection and the
localiser's swap of the default re-ranker on maps of aerial tiles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hotfloc_core.database import is_aerial_map
from hotfloc_core.geometry import make_transform, rotation_z
from hotfloc_core.rerank import make_reranker
from hotfloc_core.rerank.terrain import (
    TerrainGrid,
    TerrainReranker,
    compare_grids,
    terrain_grids,
    up_from_trunks,
)
from hotfloc_core.types import LevelFeatures

_BUMPS = np.random.default_rng(42).uniform([-90, -90, -2.0, 4.0], [90, 90, 2.0, 12.0], (60, 4))


def _terrain_height(xy: np.ndarray) -> np.ndarray:
    """A smooth, non-periodic terrain (metres): a tilted wave plus 60 seeded Gaussian bumps."""
    x, y = xy[:, 0], xy[:, 1]
    z = 3.0 * np.sin(x / 17.0) * np.cos(y / 23.0) + 0.04 * x - 0.02 * y
    for cx, cy, amp, width in _BUMPS:
        z = z + amp * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * width ** 2))
    return z


def _world(rng: np.random.Generator, size: float = 160.0):
    """Ground points on a 0.7 m grid and trunk points (vertical lines) of 250 trees."""
    g = np.arange(-size / 2, size / 2, 0.7)
    gx, gy = np.meshgrid(g, g)
    ground = np.column_stack([gx.ravel(), gy.ravel()])
    ground = np.column_stack([ground, _terrain_height(ground)])
    trees = rng.uniform(-size / 2, size / 2, (250, 2))
    base = _terrain_height(trees)
    h = np.arange(0.0, 8.0, 0.5)
    trunks = np.concatenate([np.column_stack([np.full_like(h, t[0]), np.full_like(h, t[1]), b + h])
                             for t, b in zip(trees, base)])
    return np.concatenate([ground, trunks])


def _crop(world: np.ndarray, T_map_body: np.ndarray, radius: float = 30.0) -> np.ndarray:
    """World points within ``radius`` (2-D) of the body origin, in the body frame."""
    local = (world - T_map_body[:3, 3]) @ T_map_body[:3, :3]
    return local[np.hypot(local[:, 0], local[:, 1]) < radius].astype(np.float32)


def _tilt(roll: float, pitch: float) -> np.ndarray:
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return ry @ rx


def _levels(xyz: np.ndarray) -> list[LevelFeatures]:
    t = torch.from_numpy(np.asarray(xyz, np.float32))
    n = len(t)
    return [LevelFeatures(t, torch.zeros(n, 1), torch.full((n,), -1),
                          torch.zeros(n, dtype=torch.long))]


def test_trunks_give_the_up_direction_of_a_tilted_cloud():
    rng = np.random.default_rng(0)
    world = _world(rng)
    R = _tilt(math.radians(7.0), math.radians(-9.0))
    cloud = _crop(world, np.eye(4)) @ R.T            # body frame tilted by R
    up = up_from_trunks(cloud)
    assert up is not None
    truth = R @ np.array([0.0, 0.0, 1.0])
    assert math.degrees(math.acos(np.clip(up @ truth, -1, 1))) < 1.0
    # No trunks (bare ground): no estimate rather than a wrong one.
    bare = _crop(world[:len(world) - 250 * 16], np.eye(4))
    assert up_from_trunks(bare) is None


def test_dem_of_the_true_tile_fits_best_and_the_reranker_ranks_it_first():
    rng = np.random.default_rng(1)
    world = _world(rng)
    T_query = make_transform(rotation_z(1.1), [12.0, -7.0, 0.0])
    T_query[:3, :3] = T_query[:3, :3] @ _tilt(math.radians(5.0), math.radians(4.0))
    query = _crop(world, T_query)
    # The true tile (14 m from the query) and four tiles over other ground (>= 60 m away).
    centres = [(0.0, 0.0), (75.0, 5.0), (-70.0, 20.0), (0.0, 75.0), (60.0, -65.0)]
    tiles = [_crop(world, make_transform(np.eye(3), [cx, cy, 0.0])) for cx, cy in centres]
    yaws = torch.arange(36, dtype=torch.float64) * (2 * math.pi / 36)
    up = up_from_trunks(query)
    q = terrain_grids(torch.from_numpy(query), yaws, up)
    c = [terrain_grids(torch.from_numpy(t), torch.zeros(1, dtype=torch.float64)) for t in tiles]
    cands = TerrainGrid(*(torch.cat([getattr(x, k) for x in c])
                          for k in ('z', 'z_mask', 'gx', 'gy', 'g_mask')))
    rmse, grad = compare_grids(cands, q)
    assert int(np.argmin(rmse)) == 0 and rmse[0] < 0.3
    assert grad[0] > 0.9            # the gradient fields of the true place correlate
    order, scores = TerrainReranker().rerank(_levels(query), [_levels(t) for t in tiles],
                                             np.zeros(len(tiles)), up=up)
    assert order[0] == 0
    assert scores.shape == (5,) and np.all((scores >= 0) & (scores <= 1))
    assert scores[0] == scores.max()


def test_terrain_reranker_is_built_by_name_and_handles_empty_lists():
    from hotfloc_core.config import HotflocConfig

    rr = make_reranker('terrain', None, HotflocConfig())
    order, scores = rr.rerank(_levels(np.zeros((5, 3))), [], np.zeros(0))
    assert len(order) == 0 and len(scores) == 0


class _Poses:
    def __init__(self, poses):
        self.poses = np.asarray(poses)


def test_aerial_map_detection_from_entry_poses():
    tiles = [make_transform(np.eye(3), [50.0 * i, 25.0 * (i % 2), 3.0]) for i in range(6)]
    assert is_aerial_map(_Poses(tiles))
    ground = [make_transform(rotation_z(0.3 * i), [3.0 * i, 0.0, 0.0]) for i in range(6)]
    assert not is_aerial_map(_Poses(ground))
    # One turned entry makes it a ground map; a single entry proves nothing.
    assert not is_aerial_map(_Poses(tiles[:5] + ground[1:2]))
    assert not is_aerial_map(_Poses(tiles[:1]))
    assert not is_aerial_map(object())


def test_localiser_runs_the_aerial_reranker_in_place_of_the_default_on_aerial_maps():
    from test_localiser import FakeDatabase, IdentityReranker, ReverseReranker, make, submap

    from hotfloc_core.errors import InputError
    from hotfloc_core.localiser import Localiser

    class AerialDatabase(FakeDatabase):
        @property
        def poses(self):
            return np.stack(self.T)

    rerankers = {'none': IdentityReranker(), 'rev': ReverseReranker()}
    results = {}
    for name, db in (('ground', FakeDatabase(yaw=0.4)), ('aerial', AerialDatabase())):
        loc = Localiser(make()[0].network, db, rerankers, preprocessor=lambda p: p,
                        default_reranker='none', aerial_reranker='rev', top_k=4)
        results[name] = [c.index for c in loc.rank(loc.encode(submap(2.0))).candidates]
    assert results['aerial'] == results['ground'][::-1]
    with pytest.raises(InputError, match='aerial reranker'):
        Localiser(make()[0].network, AerialDatabase(), rerankers, preprocessor=lambda p: p,
                  default_reranker='none', aerial_reranker='terrain')
