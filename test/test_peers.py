"""Peer baselines: Scan Context retrieval, FPFH+RANSAC and KISS-Matcher on hand-made forests."""

from __future__ import annotations

import numpy as np
import pytest

from hotfloc_core.errors import InputError
from hotfloc_core.eval.peers.fpfh_ransac import fpfh_ransac
from hotfloc_core.eval.peers.kiss_matcher import kiss_matcher
from hotfloc_core.eval.peers.scan_context import ScanContextIndex, sc_distance, scan_context
from hotfloc_core.geometry import apply, invert, make_transform, rotation_z, rre_deg, rte_m


def forest(rng: np.random.Generator, n_trees: int = 40, half: float = 25.0) -> np.ndarray:
    """(N, 3) float32 world points: bumpy ground + vertical trunks of varied radius/height."""
    g = rng.uniform(-half, half, size=(3000, 2))
    ground = np.c_[g, 0.3 * np.sin(g[:, 0] / 5) + 0.02 * rng.normal(size=len(g))]
    trunks = []
    for _ in range(n_trees):
        c = rng.uniform(-half, half, 2)
        r, h = rng.uniform(0.2, 0.8), rng.uniform(4, 15)
        a = rng.uniform(0, 2 * np.pi, 150)
        z = rng.uniform(0, h, 150)
        trunks.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), z])
    return np.vstack([ground, *trunks]).astype(np.float32)


def crop(points: np.ndarray, T_world_body: np.ndarray, radius: float) -> np.ndarray:
    body = apply(invert(T_world_body), points.astype(np.float64))
    return body[np.hypot(body[:, 0], body[:, 1]) < radius].astype(np.float32)


def test_scan_context_bins_max_height():
    pts = np.array([[1.0, 0.1, 0.0], [1.0, 0.1, 2.0], [-5.0, 0.1, 1.0]], np.float32)
    d = scan_context(pts, num_rings=4, num_sectors=4, max_radius_m=8.0)
    assert d.shape == (4, 4)
    # Ring 0 (r < 2 m), angle ~0 -> sector 2 (theta + pi in [pi, 1.5 pi)); max height 2.
    assert d[0, 2] == pytest.approx(2.0)
    assert d[2, 3] == pytest.approx(1.0)  # r = 5 -> ring 2, angle ~pi -> last sector
    assert np.count_nonzero(d) == 2
    with pytest.raises(InputError):
        scan_context(np.zeros((0, 3)))


def test_sc_distance_is_yaw_invariant_and_finds_shift():
    rng = np.random.default_rng(0)
    world = forest(rng)
    T = make_transform(np.eye(3), [0, 0, 0])
    q = scan_context(crop(world, T, 20.0), max_radius_m=20.0)
    yaw_sectors = 15  # 90 degrees at 60 sectors
    Tr = make_transform(rotation_z(np.pi / 2), [0, 0, 0])
    c = scan_context(crop(world, Tr, 20.0), max_radius_m=20.0)
    dist, shift = sc_distance(q, c[None])
    assert dist[0] < 0.05
    assert shift[0] in (yaw_sectors, 60 - yaw_sectors)
    other = scan_context(crop(forest(np.random.default_rng(5)), T, 20.0), max_radius_m=20.0)
    assert sc_distance(q, other[None])[0][0] > dist[0] + 0.1


def test_scan_context_index_retrieves_revisited_place():
    rng = np.random.default_rng(1)
    world = forest(rng, n_trees=80, half=60.0)
    places = [make_transform(rotation_z(rng.uniform(-3, 3)), [x, y, 0])
              for x in (-30, 0, 30) for y in (-30, 0, 30)]
    index = ScanContextIndex(np.stack([scan_context(crop(world, T, 25.0), max_radius_m=25.0)
                                       for T in places]), num_candidates=5)
    hits = 0
    for i, T in enumerate(places):
        Tq = T @ make_transform(rotation_z(1.0), [0.5, -0.5, 0])
        idx, dist = index.search(scan_context(crop(world, Tq, 25.0), max_radius_m=25.0), 3)
        assert len(idx) == 3 and np.all(np.diff(dist) >= 0)
        hits += int(idx[0] == i)
    assert hits >= 8


def test_scan_context_is_exhaustive_on_small_maps_and_prefilters_large_ones():
    """Up to exhaustive_max entries every entry is compared (the strong form), so a place whose
    ring key is far from the query's is still found; beyond it only the nearest ring keys."""
    rng = np.random.default_rng(3)
    descs = rng.random((30, 20, 60)).astype(np.float32)
    query = np.roll(descs[7], 13, axis=1)
    descs[7] *= 3.0            # same column pattern (cosine 1), ring key far from the query's
    small = ScanContextIndex(descs, num_candidates=5)
    assert small.exhaustive and small.search(query, 1)[0][0] == 7
    assert 'exhaustive over 30 map entries' in small.settings()
    large = ScanContextIndex(descs, num_candidates=5, exhaustive_max=10)
    assert not large.exhaustive and large.search(query, 1)[0][0] != 7
    assert 'ring-key pre-filter to 5 candidates' in large.settings()


@pytest.fixture(scope='module')
def pair():
    rng = np.random.default_rng(2)
    world = forest(rng)
    T_w_a = make_transform(np.eye(3), [0, 0, 0])
    T_w_b = make_transform(rotation_z(0.6), [3.0, -2.0, 0.1])
    a, b = crop(world, T_w_a, 22.0), crop(world, T_w_b, 22.0)
    return a, b, invert(T_w_a) @ T_w_b   # T_a_b maps b's points into a


def test_fpfh_ransac_recovers_transform(pair):
    a, b, T_a_b = pair
    T, info = fpfh_ransac(b, a, voxel_m=0.5, max_iterations=50_000)
    assert rte_m(T, T_a_b) < 0.5 and rre_deg(T, T_a_b) < 2.0
    assert info['fitness'] > 0.2 and info['correspondences'] > 10
    assert info['features_cpu_ms'] > 0 and info['ransac_cpu_ms'] > 0   # the split timings


def test_kiss_matcher_recovers_transform(pair):
    a, b, T_a_b = pair
    T, info = kiss_matcher(b, a, voxel_m=0.4)
    assert info['valid']
    assert rte_m(T, T_a_b) < 0.5 and rre_deg(T, T_a_b) < 2.0


def test_registration_peers_reject_tiny_clouds():
    with pytest.raises(InputError):
        fpfh_ransac(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(InputError):
        kiss_matcher(np.zeros((3, 3)), np.zeros((3, 3)))
