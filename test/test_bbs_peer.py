"""The BBS peer (hdl_global_localization's branch-and-bound scan matching): its pyramid bounds
every finer offset, and it finds a known (x, y, yaw) in a synthetic trunk forest on a slope."""

from __future__ import annotations

import numpy as np

from hotfloc_core.eval.peers.bbs import BbsMap, BbsSettings, trunk_slice
from hotfloc_core.geometry import make_transform, rotation_z, rre_deg, rte_m
from hotfloc_ros.commands.evaluate import parse_peers


def forest(rng, extent: float = 45.0, stems: int = 260) -> np.ndarray:
    """Map-frame points: a sloping, wavy ground and vertical trunks standing on it (metres)."""
    def ground(x, y):
        return 0.08 * x + 0.4 * np.sin(y / 6.0)

    gx, gy = rng.uniform(-extent, extent, (2, 12000))
    pts = [np.c_[gx, gy, ground(gx, gy) + rng.normal(0, 0.03, gx.size)]]
    for x, y in rng.uniform(-extent, extent, (stems, 2)):
        h = np.arange(0.0, 8.0, 0.3)
        a = rng.uniform(0, 2 * np.pi, h.size)
        pts.append(np.c_[x + 0.15 * np.cos(a), y + 0.15 * np.sin(a), ground(x, y) + h])
    return np.concatenate(pts)


def body(points: np.ndarray, T_map_body: np.ndarray, radius: float = 28.0) -> np.ndarray:
    """The points within ``radius`` (x/y) of the body origin, in the body frame."""
    local = (points - T_map_body[:3, 3]) @ T_map_body[:3, :3]
    return local[np.hypot(local[:, 0], local[:, 1]) < radius]


def test_pyramid_levels_bound_every_offset_of_their_window():
    rng = np.random.default_rng(0)
    pts = forest(rng, extent=20.0, stems=60)
    bm = BbsMap({0: pts}, {0: np.eye(4)}, BbsSettings(depth=3))
    g = bm.levels[0]
    for h in range(1, 4):
        w, lv = 2 ** h, bm.levels[h]
        for x, y in rng.integers(0, np.array(g.shape) - w, (200, 2)):
            assert lv[x, y] >= g[x:x + w, y:y + w].max()
        assert lv.max() == g.max()


def test_bbs_finds_a_known_pose_without_an_initial_guess():
    rng = np.random.default_rng(3)
    world = forest(rng)
    poses = {i: make_transform(rotation_z(0.3 * i), [x, 0.08 * x, 0.0])
             for i, x in enumerate((-24.0, -8.0, 8.0, 24.0))}
    clouds = {i: body(world, T) for i, T in poses.items()}
    bm = BbsMap(clouds, poses)
    T_true = make_transform(rotation_z(np.deg2rad(137.0)), [5.0, -6.0, 0.08 * 5.0 + 1.5])
    query = body(world, T_true) + rng.normal(0, 0.03, (1, 3))
    assert len(trunk_slice(query, bm.settings)) > 100
    T, score = bm.localise(query)
    assert rte_m(T, T_true) < 0.5 and rre_deg(T, T_true) < 2.0
    assert 0.4 < score <= 1.0      # slice cells on occupied map cells
    # the same query turned by 90 degrees is found turned
    turn = make_transform(rotation_z(np.pi / 2), [0.0, 0.0, 0.0])
    T2, _ = bm.localise(query @ turn[:3, :3])        # = points of the body frame T_true @ turn
    assert rte_m(T2, T_true @ turn) < 0.5 and rre_deg(T2, T_true @ turn) < 2.0


def test_peers_all_leaves_the_slow_bbs_out_but_it_can_be_named():
    assert parse_peers('all') == ['scan_context', 'fpfh_ransac', 'kiss_matcher']
    assert parse_peers('bbs,scan_context') == ['bbs', 'scan_context']
