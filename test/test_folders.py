import numpy as np
import pytest
from map_fakes import random_cloud, random_pose

from hotfloc_core.errors import InputError
from hotfloc_core.io import open_source
from hotfloc_core.io.folders import (
    POSES_HEADER,
    load_cloud,
    read_poses_csv,
    write_folder_dataset,
)


def _dataset(tmp_path, n=3, seed=0):
    rng = np.random.default_rng(seed)
    clouds = [random_cloud(rng, 50) for _ in range(n)]
    poses = [random_pose(rng) for _ in range(n)]
    write_folder_dataset(tmp_path / 'ds', clouds, poses, [10 * i for i in range(n)])
    return tmp_path / 'ds', clouds, poses


def test_round_trip_through_open_source(tmp_path):
    root, clouds, poses = _dataset(tmp_path)
    src = open_source(root)
    assert src.kind == 'folder' and len(src) == 3
    got = list(src)
    for (submap, T), cloud, pose in zip(got, clouds, poses):
        np.testing.assert_array_equal(submap.points, cloud)
        np.testing.assert_allclose(T, pose, atol=1e-8)
    assert [s.stamp_ns for s, _ in got] == [0, 10, 20]


def test_other_formats(tmp_path):
    import open3d as o3d

    pts = random_cloud(np.random.default_rng(1), 40)
    kitti = np.c_[pts, np.ones(len(pts), np.float32)].astype('<f4')
    kitti.tofile(tmp_path / 'a.bin')
    np.testing.assert_array_equal(load_cloud(tmp_path / 'a.bin'), pts)
    for suffix in ('.pcd', '.ply'):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        o3d.io.write_point_cloud(str(tmp_path / f'a{suffix}'), cloud)
        np.testing.assert_allclose(load_cloud(tmp_path / f'a{suffix}'), pts, atol=1e-5)
    with pytest.raises(InputError, match='unsupported'):
        load_cloud(tmp_path / 'a.txt')


def test_bad_csv(tmp_path):
    root, _, _ = _dataset(tmp_path)
    text = (root / 'poses.csv').read_text().splitlines()
    (root / 'poses.csv').write_text('\n'.join(['file,stamp,x,y,z,qx,qy,qz,qw'] + text[1:]))
    with pytest.raises(InputError, match='header'):
        read_poses_csv(root)
    (root / 'poses.csv').write_text(','.join(POSES_HEADER) + '\nmissing.npy,0,0,0,0,0,0,0,1\n')
    with pytest.raises(InputError, match='missing.npy'):
        read_poses_csv(root)
    (root / 'poses.csv').write_text(','.join(POSES_HEADER) + '\n000000.npy,0,0,0,0,0,0,0,0\n')
    with pytest.raises(InputError, match='quaternion'):
        read_poses_csv(root)


def test_not_a_dataset(tmp_path):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(InputError, match='neither'):
        open_source(tmp_path / 'empty')
    with pytest.raises(InputError, match='no such'):
        open_source(tmp_path / 'nope')
