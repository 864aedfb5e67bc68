"""The yaw-flatness check: a pose that the clouds pin down vs one resting on symmetric rings."""

import numpy as np
from scipy.spatial import cKDTree

from hotfloc_core.model.yaw_flatness import overlap, yaw_flatness


def _trunks(rng, n=40, radius=25.0):
    """Vertical lines of points (trunks) scattered in a disc, 0.3 m apart along each."""
    xy = rng.uniform(-radius, radius, (n, 2))
    z = np.arange(0.0, 6.0, 0.3)
    return np.concatenate([np.column_stack([np.repeat(p[None], len(z), 0), z]) for p in xy])


def _rings(step_m=0.5):
    """Concentric ground rings about the origin, as a single sweep draws them."""
    pts = []
    for r in np.arange(3.0, 25.0, 2.0):
        a = np.arange(0, 2 * np.pi, step_m / r)
        pts.append(np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)]))
    return np.concatenate(pts)


def test_a_forest_pins_the_yaw_down_and_rings_do_not():
    rng = np.random.default_rng(0)
    trunks = _trunks(rng)
    tree = cKDTree(trunks)
    T = np.eye(4)
    assert overlap(trunks, tree, T, 0.3) == 1.0
    assert yaw_flatness(trunks, tree, T, 10.0, 0.75) < 0.3
    rings = _rings()
    assert yaw_flatness(rings, cKDTree(rings), T, 10.0, 0.75) > 0.95


def test_flatness_is_measured_about_the_query_origin_under_the_pose():
    """The same clouds under a known SE(3): the query's own origin is the turning point."""
    rng = np.random.default_rng(1)
    rings = _rings()
    a = 0.7
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [12.0, -4.0, 0.5]
    cand = rings @ T[:3, :3].T + T[:3, 3]
    cand = np.concatenate([cand, _trunks(rng)])
    # turning about the query origin keeps the rings on themselves
    assert yaw_flatness(rings, cKDTree(cand), T, 10.0, 0.75) > 0.95
    # turning about the candidate origin instead (a wrong convention) would not
    T_wrong = T.copy()
    T_wrong[:3, 3] = 0.0
    assert overlap(rings, cKDTree(cand), T_wrong, 0.75) < 0.5


def test_nothing_overlapping_is_infinitely_flat():
    pts = np.zeros((5, 3))
    far = cKDTree(pts + 100.0)
    assert yaw_flatness(pts, far, np.eye(4), 10.0, 0.75) == float('inf')
