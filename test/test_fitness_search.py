"""Fine-fitness pose search (hotfloc_core.model.fitness_search): lattice aliases corrected."""

from __future__ import annotations

import numpy as np

from hotfloc_core.geometry import make_transform, rotation_z, rre_deg, rte_m
from hotfloc_core.model.fitness_search import (
    FitnessSearch,
    OccupancyGrid,
    search_grid,
    search_pose,
)
from hotfloc_core.model.icp import refine_registration
from hotfloc_core.types import RegistrationResult


def plantation(rng) -> np.ndarray:
    """Octant-centroid-like plantation (metres): trunks on a 4 m x 2.8 m lattice, plus a
    ground of 2 m cells with random relief and random clutter (what only the true pose
    lines up)."""
    rows, cols = np.meshgrid(np.arange(-4, 5) * 4.0, np.arange(-6, 7) * 2.8, indexing='ij')
    trunks = [np.stack([np.full(3, x), np.full(3, y), np.arange(3) * 2.0], 1)
              for x, y in zip(rows.ravel(), cols.ravel())]
    g = np.arange(-24.0, 24.0, 2.0)
    gx, gy = np.meshgrid(g, g)
    ground = np.stack([gx.ravel(), gy.ravel(), rng.uniform(-1.5, 1.5, gx.size)], 1)
    clutter = np.column_stack([rng.uniform(-24, 24, (600, 2)), rng.uniform(0.2, 3.0, 600)])
    return np.concatenate([ground, clutter, *trunks])


def _setup(seed: int = 0):
    rng = np.random.default_rng(seed)
    dst = plantation(rng)
    T_true = make_transform(rotation_z(np.deg2rad(170.0)), [1.2, -0.7, 0.0])
    src = (dst - T_true[:3, 3]) @ T_true[:3, :3]              # src = inv(T_true) dst
    keep = rng.random(len(src)) < 0.8                           # the query sees 80 % of it
    return src[keep], dst, T_true


def test_occupancy_share_counts_points_on_candidate_cells():
    dst = np.array([[0.1, 0.1, 0.1], [5.0, 5.0, 0.0]])
    grid = OccupancyGrid(dst)
    assert grid.share(dst) == 1.0
    assert grid.share(dst + [0.4, 0.0, 0.0]) == 1.0            # one dilated cell away
    assert grid.share(dst + [20.0, 0.0, 0.0]) == 0.0
    assert grid.share(np.stack([dst, dst + 20.0])).tolist() == [1.0, 0.0]


def test_shifted_shares_equal_shares_of_the_moved_points():
    rng = np.random.default_rng(3)
    dst = rng.uniform(-10, 10, (300, 3))
    grid = OccupancyGrid(dst, pad_xy=2 * 6 + 2)
    pts = rng.uniform(-14, 14, (200, 3))                   # some outside the occupied box
    shifts = np.array([[0, 0], [6, -6], [-6, 2], [3, 5]])
    moved = pts[None] + np.concatenate([shifts * grid.cell_m, np.zeros((4, 1))], 1)[:, None]
    np.testing.assert_allclose(grid.shifted_shares(pts, shifts), grid.share(moved))


def test_search_moves_a_lattice_alias_to_the_true_pose_and_keeps_the_true_pose():
    src, dst, T_true = _setup()
    search = FitnessSearch(yaw_deg=9.0, yaw_step_deg=3.0, xy_m=4.0, xy_step_m=1.0)
    grid = search_grid(dst, search)
    # one row along: every trunk on a trunk, the ground and clutter off
    alias = make_transform(np.eye(3), [0.0, 2.8, 0.0]) @ T_true
    T, share = search_pose(alias, src, grid, search)
    assert rte_m(T, T_true) < 0.5 and rre_deg(T, T_true) < 1.0
    assert share > 1.5 * grid.share(src @ alias[:3, :3].T + alias[:3, 3])
    T_same, _ = search_pose(T_true, src, grid, search)
    assert np.array_equal(T_same, T_true)


def test_refinement_with_search_recovers_the_alias_and_without_it_does_not():
    src, dst, T_true = _setup(1)
    alias = make_transform(np.eye(3), [0.0, 2.8, 0.0]) @ T_true
    # the head's correspondences: the trunk octants, matched the way the alias says
    trunk = src[:, 2] > 1.0
    corr_q = src[trunk]
    corr_c = corr_q @ alias[:3, :3].T + alias[:3, 3]
    reg = RegistrationResult(T_cand_query=alias, inlier_count=len(corr_q), inlier_ratio=1.0,
                             correspondences=len(corr_q), fitness=0.5, corr_query=corr_q,
                             corr_cand=corr_c)
    plain = refine_registration(reg, src, dst, 2.0)
    assert rte_m(plain.T_cand_query, T_true) > 2.0             # ICP stays in the alias
    found = refine_registration(reg, src, dst, 2.0, search=FitnessSearch())
    assert found.refined
    assert rte_m(found.T_cand_query, T_true) < 0.05
    assert rre_deg(found.T_cand_query, T_true) < 0.2
