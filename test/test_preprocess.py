import numpy as np
import pytest

from hotfloc_core.config import HotflocConfig
from hotfloc_core.errors import ConfigError, InputError
from hotfloc_core.preprocess import Preprocessor, voxel_centroids


def _cloud(seed: int, n: int = 5000, scale: float = 20.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, (n, 3))


def test_from_config_matches_section():
    cfg = HotflocConfig().preprocess
    pre = Preprocessor.from_config(cfg)
    assert (pre.voxel_size_m, pre.max_points, pre.crop_radius_m) == (
        cfg.voxel_size_m, cfg.max_points, cfg.crop_radius_m)


def test_output_is_float32_finite_within_range():
    pts = _cloud(0)
    pts[::50] = np.nan
    pts[1::50] = np.inf
    pre = Preprocessor(min_range_m=2.0, crop_radius_m=15.0, voxel_size_m=0.5, max_points=10**6,
                       min_points=1)
    out = pre(pts)
    assert out.dtype == np.float32 and out.shape[1] == 3
    assert np.isfinite(out).all()
    r = np.linalg.norm(out, axis=1)
    # Centroids of in-range points stay within the crop shell (convexity of each voxel cell
    # is not guaranteed, so allow half a voxel diagonal of slack inward).
    assert r.max() <= 15.0 + 1e-5 and r.min() >= 2.0 - 0.5 * np.sqrt(3) * 0.5


def test_voxel_grid_one_centroid_per_voxel():
    rng = np.random.default_rng(1)
    centres = np.array([[0.25, 0.25, 0.25], [5.25, 0.25, 0.25], [0.25, 3.25, 1.25]])
    pts = np.concatenate([c + rng.uniform(-0.2, 0.2, (30, 3)) for c in centres])
    out = voxel_centroids(pts, 0.5)
    assert out.shape == (3, 3)
    expected = np.stack([pts[i * 30:(i + 1) * 30].mean(0) for i in range(3)])
    for e in expected:
        assert np.min(np.linalg.norm(out - e, axis=1)) < 1e-9


def test_cap_is_deterministic_and_exact():
    pre = Preprocessor(voxel_size_m=0.1, max_points=500, min_points=10)
    pts = _cloud(2)
    a, b = pre(pts), pre(pts.copy())
    assert a.shape == (500, 3)
    np.testing.assert_array_equal(a, b)


def test_too_few_points_raises():
    pre = Preprocessor(min_points=64)
    with pytest.raises(InputError, match='min_points'):
        pre(np.full((100, 3), np.nan))
    with pytest.raises(InputError):
        pre(np.zeros((0, 3)))


def test_too_many_points_raises_before_work():
    pre = Preprocessor(max_input_points=1000)
    with pytest.raises(InputError, match='max_input_points'):
        pre(np.zeros((1001, 3), dtype=np.float32))


def test_bad_shape_raises():
    with pytest.raises(InputError, match='shape'):
        Preprocessor()(np.zeros((10, 4)))


def test_bad_parameters_raise_config_error():
    with pytest.raises(ConfigError):
        Preprocessor(min_range_m=10.0, crop_radius_m=5.0)


def test_voxel_grouping_paths_agree_with_a_brute_force_reference(monkeypatch):
    """The dense occupancy table, the np.unique of linear keys and of key rows give the same
    centroids, in voxel-key order, as grouping the points one by one."""
    from collections import defaultdict

    from hotfloc_core import preprocess

    rng = np.random.default_rng(5)
    pts = rng.uniform(-12, 12, (3000, 3))
    pts[:500] = np.round(pts[:500])              # shared voxels, points on voxel faces
    groups = defaultdict(list)
    for p in pts:
        groups[tuple(np.floor(p / 0.4).astype(int))].append(p)
    ref = np.array([np.mean(groups[k], axis=0) for k in sorted(groups)])
    dense = preprocess.voxel_centroids(pts, 0.4)
    monkeypatch.setattr(preprocess, 'DENSE_VOXEL_CELLS', 0)
    linear = preprocess.voxel_centroids(pts, 0.4)
    np.testing.assert_allclose(dense, ref, atol=1e-12)
    np.testing.assert_array_equal(dense, linear)
    # a key box beyond 2**62 cells takes the row-wise np.unique path
    wide = np.concatenate([pts, [[4e3, 4e3, 4e3]]])
    out = preprocess.voxel_centroids(wide, 1e-3)
    assert len(out) == len(np.unique(np.floor(wide / 1e-3), axis=0))
