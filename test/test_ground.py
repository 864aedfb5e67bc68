"""Ground planes of clouds (model.ground) and the levelled LGR refinement they enable."""

import numpy as np
import pytest
import torch

from hotfloc_core.geometry import axis_angle_to_matrix, make_transform, rotation_z, rre_deg
from hotfloc_core.model.ground import ground_normal, levelling_rotation
from hotfloc_core.model.lgr import local_to_global, tilt_disagreement_deg


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def _forest(rng, normal, n_ground=6000):
    """Body-frame cloud: rough ground on the plane through 0 with ``normal``, 40 trunks (0-8 m
    above it), canopy blobs 10-20 m up, rocks (0.3-0.8 m up) in 5 % of the ground."""
    xy = rng.uniform(-25, 25, (n_ground, 2))
    height = lambda p: -(normal[0] * p[:, 0] + normal[1] * p[:, 1]) / normal[2]  # noqa: E731
    ground = np.c_[xy, height(xy) + rng.normal(0, 0.08, n_ground)]
    rocks = ground[rng.uniform(size=n_ground) < 0.05] + [0, 0, 0.5]
    trunks_xy = rng.uniform(-20, 20, (40, 2))
    trunks = np.concatenate([np.c_[np.repeat(t[None], 30, 0), height(t[None]) +
                                   np.linspace(0, 8, 30)] for t in trunks_xy])
    canopy = np.c_[rng.uniform(-20, 20, (3000, 2)), rng.uniform(10, 20, 3000)]
    return np.concatenate([ground, rocks, trunks, canopy])


@pytest.mark.parametrize('seed', range(3))
def test_ground_normal_recovers_a_tilted_plane_under_clutter(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=2)
    tilt = axis_angle_to_matrix(np.r_[axis / np.linalg.norm(axis) * np.radians(6.0), 0.0])
    normal = tilt @ np.array([0.0, 0.0, 1.0])
    n = ground_normal(_forest(rng, normal))
    assert n is not None and n[2] > 0 and abs(np.linalg.norm(n) - 1) < 1e-12
    assert _angle_deg(n, normal) < 0.5
    # the normal turns with the cloud (a body frame rolled / pitched by 8 deg and yawed)
    R = rotation_z(1.1) @ axis_angle_to_matrix([0.1, -0.08, 0.0])
    n_rot = ground_normal(torch.tensor(_forest(rng, normal) @ R.T, dtype=torch.float32))
    assert _angle_deg(n_rot, R @ normal) < 0.5


def test_ground_normal_refuses_what_is_not_a_ground_plane():
    rng = np.random.default_rng(4)
    assert ground_normal(np.zeros((0, 3))) is None
    assert ground_normal(np.zeros((5, 2))) is None                       # wrong shape
    assert ground_normal(rng.uniform(-3, 3, (200, 3))) is None           # < 20 columns
    slope = np.c_[rng.uniform(-20, 20, (4000, 2)), np.zeros(4000)]
    slope[:, 2] = slope[:, 0]                                            # a 45 deg slope
    assert ground_normal(slope) is None
    steps = np.c_[rng.uniform(-20, 20, (4000, 2)), np.zeros(4000)]
    checker = (np.floor(steps[:, 0] / 2) + np.floor(steps[:, 1] / 2)) % 2 == 1
    steps[checker, 2] = 4.0              # every other 2 m column 4 m higher: not one surface
    assert ground_normal(steps) is None
    flat = np.c_[rng.uniform(-20, 20, (4000, 2)), rng.normal(0, 0.05, 4000)]
    flat[:10] = np.nan                                                   # non-finite rows ignored
    assert _angle_deg(ground_normal(flat), [0, 0, 1]) < 0.3


@pytest.mark.parametrize('normal', [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.1, -0.2, 0.97]])
def test_levelling_rotation_takes_the_normal_to_z_without_turning_about_it(normal):
    n = np.asarray(normal) / np.linalg.norm(normal)
    A = levelling_rotation(n)
    np.testing.assert_allclose(A @ n, [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(A @ A.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(A) == pytest.approx(1.0)
    if n[2] > 0:  # the smallest rotation: its axis lies in the xy plane
        w, v = np.linalg.eig(A)
        axis = np.real(v[:, np.argmin(np.abs(w - 1))])
        assert abs(axis[2]) < 1e-9


def _biased_pairs(rng, T, n_src, n=600, bias=0.08):
    """Paired points of one patch each (B = n, K = L = 1, weight 1): dst = T src + noise whose
    height grows with x (bias m per m), which tilts any 6-DoF fit by ~atan(bias)."""
    src = np.c_[rng.uniform(-15, 15, (n, 2)), rng.uniform(0, 15, n)]
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.05, (n, 3))
    dst[:, 2] += bias * dst[:, 0]
    return (torch.tensor(src)[:, None], torch.tensor(dst)[:, None],
            torch.ones(n, 1, 1, dtype=torch.float64))


def _levelling(n_src, n_dst):
    return (torch.tensor(levelling_rotation(n_src)), torch.tensor(levelling_rotation(n_dst)))


def test_levelled_refinement_removes_a_tilt_bias_that_6dof_keeps():
    rng = np.random.default_rng(7)
    T = make_transform(rotation_z(0.7) @ axis_angle_to_matrix([0.06, -0.03, 0.0]),
                       [4.0, -2.0, 0.5])
    n_src = axis_angle_to_matrix([0.02, 0.05, 0.0]) @ np.array([0.0, 0.0, 1.0])
    n_dst = T[:3, :3] @ n_src                         # the same ground seen from both frames
    src, dst, w = _biased_pairs(rng, T, n_src)
    plain = local_to_global(src, dst, w, acceptance_radius_m=2.0, correspondence_threshold=1)
    assert not plain.levelled and rre_deg(plain.T_dst_src.numpy(), T) > 3.0
    res = local_to_global(src, dst, w, acceptance_radius_m=2.0, correspondence_threshold=1,
                          levelling=_levelling(n_src, n_dst))
    est = res.T_dst_src.numpy()
    assert res.levelled and rre_deg(est, T) < 0.5
    assert tilt_disagreement_deg(res.T_dst_src, _levelling(n_src, n_dst)) < 1e-6
    assert res.inliers.dtype == torch.bool and int(res.inliers.sum()) > 0.9 * len(src)


def test_levelling_is_not_used_where_the_6dof_pose_already_agrees_with_the_ground():
    """Unbiased correspondences: the 6-DoF tilt is within the normals' own error (< 2 deg),
    so the 6-DoF pose stays as it is."""
    rng = np.random.default_rng(9)
    T = make_transform(rotation_z(0.4) @ axis_angle_to_matrix([0.03, 0.02, 0.0]), [2, 1, 0])
    n_src = np.array([0.0, 0.0, 1.0])
    src, dst, w = _biased_pairs(rng, T, n_src, bias=0.0)
    slightly_off = axis_angle_to_matrix([0.015, 0.0, 0.0]) @ T[:3, :3] @ n_src   # 0.9 deg
    plain = local_to_global(src, dst, w, 2.0, correspondence_threshold=1)
    res = local_to_global(src, dst, w, 2.0, correspondence_threshold=1,
                          levelling=_levelling(n_src, slightly_off))
    assert not res.levelled
    torch.testing.assert_close(res.T_dst_src, plain.T_dst_src)


def test_levelling_that_contradicts_the_6dof_pose_is_not_used():
    rng = np.random.default_rng(8)
    T = make_transform(rotation_z(-1.3), [1.0, 2.0, 0.0])
    src, dst, w = _biased_pairs(rng, T, np.array([0.0, 0.0, 1.0]), bias=0.0)
    wrong = axis_angle_to_matrix([0.35, 0.0, 0.0]) @ np.array([0.0, 0.0, 1.0])  # 20 deg off
    plain = local_to_global(src, dst, w, 2.0, correspondence_threshold=1)
    res = local_to_global(src, dst, w, 2.0, correspondence_threshold=1,
                          levelling=_levelling(np.array([0.0, 0.0, 1.0]), wrong))
    assert not res.levelled
    torch.testing.assert_close(res.T_dst_src, plain.T_dst_src)
    assert rre_deg(res.T_dst_src.numpy(), T) < 0.1
