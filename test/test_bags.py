import numpy as np
import pytest
from map_fakes import random_cloud, random_pose, write_bag

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import PoseInterpolator, make_transform, rotation_z, rre_deg, rte_m
from hotfloc_core.io import bags, open_source

S = 1_000_000_000


def _session(seed=0, n=4):
    rng = np.random.default_rng(seed)
    clouds = [random_cloud(rng, 40) for _ in range(n)]
    poses = [random_pose(rng) for _ in range(n + 1)]
    return clouds, [i * S + S // 2 for i in range(n)], poses, [i * S for i in range(n + 1)]


@pytest.mark.parametrize('kind', ['PoseStamped', 'PoseWithCovarianceStamped', 'Odometry', 'TF'])
def test_both_storages_read_identically(tmp_path, kind):
    clouds, cstamps, poses, pstamps = _session()
    topic = '/tf' if kind == 'TF' else '/gt_pose'
    read = {}
    for storage in ('mcap', 'sqlite3'):
        bag = write_bag(tmp_path / storage, storage, clouds, cstamps, poses, pstamps,
                        pose_type=kind, pose_topic=topic)
        pose_arg = '/tf:base_link' if kind == 'TF' else None
        read[storage] = (list(bags.read_clouds(bag)), bags.read_poses(bag, pose_arg))
    for storage, (cl, (st, ps)) in read.items():
        assert [s for s, _ in cl] == cstamps, storage
        for (_, got), ref in zip(cl, clouds):
            np.testing.assert_array_equal(got, ref)
        np.testing.assert_array_equal(st, pstamps)
        np.testing.assert_allclose(ps, np.stack(poses), atol=1e-9)


def test_single_storage_files(tmp_path):
    clouds, cstamps, poses, pstamps = _session(1)
    for storage, suffix in (('mcap', '.mcap'), ('sqlite3', '.db3')):
        bag = write_bag(tmp_path / storage, storage, clouds, cstamps, poses, pstamps)
        (bag / 'metadata.yaml').unlink()
        files = [bag, next(bag.glob(f'*{suffix}'))]
        for path in files:
            assert bags.list_topics(path)['/submap'] == 'sensor_msgs/msg/PointCloud2'
            got = list(bags.read_clouds(path, '/submap'))
            np.testing.assert_array_equal(got[2][1], clouds[2])


def test_topic_discovery_errors_are_actionable(tmp_path):
    clouds, cstamps, poses, pstamps = _session(2)
    bag = write_bag(tmp_path / 'b', 'mcap', clouds, cstamps, poses, pstamps,
                    pose_topic='/slam_pose')
    with pytest.raises(InputError, match=r"'/points' not found.*/submap.*--cloud-topic"):
        list(bags.read_clouds(bag, '/points'))
    with pytest.raises(InputError, match=r'/odom \(Odometry\).*/slam_pose.*--pose-topic'):
        bags.read_poses(bag)
    assert bags.read_poses(bag, '/slam_pose')[0].shape == (5,)
    tf_bag = write_bag(tmp_path / 'tf', 'mcap', clouds, cstamps, poses, pstamps,
                       pose_type='TF', pose_topic='/tf', extra_topics=False)
    with pytest.raises(InputError, match='/tf:CHILD_FRAME'):
        bags.read_poses(tf_bag)
    with pytest.raises(InputError, match='no such'):
        bags.list_topics(tmp_path / 'missing')


def test_gt_pose_preferred_over_odom(tmp_path):
    clouds, cstamps, poses, pstamps = _session(3)
    bag = write_bag(tmp_path / 'b', 'sqlite3', clouds, cstamps, poses, pstamps)
    src = open_source(bag)
    assert (src.cloud_topic, src.pose_topic) == ('/submap', '/gt_pose')


def test_interpolation_translation_and_slerp():
    T0 = make_transform(np.eye(3), [0.0, 0.0, 0.0])
    T1 = make_transform(rotation_z(np.pi / 2), [10.0, 0.0, 2.0])
    interp = PoseInterpolator(np.array([S, 2 * S]), np.stack([T0, T1]), max_gap_s=1.5)
    mid = interp.at(S + S // 4)
    np.testing.assert_allclose(mid[:3, 3], [2.5, 0.0, 0.5], atol=1e-9)
    assert rre_deg(mid, make_transform(rotation_z(np.pi / 8), mid[:3, 3])) < 1e-6
    np.testing.assert_array_equal(interp.at(2 * S), T1)
    assert interp.at(S - 1) is None and interp.at(2 * S + 1) is None
    assert PoseInterpolator(np.array([S, 3 * S]), np.stack([T0, T1]), 1.5).at(2 * S) is None


def test_out_of_order_and_missing_poses(tmp_path):
    rng = np.random.default_rng(4)
    clouds = [random_cloud(rng, 40) for _ in range(6)]
    cstamps = [int(x * S) for x in (0.5, 1.5, 2.5, 4.5, 6.5, 9.5)]
    pstamps = [3 * S, 0, 2 * S, S, 6 * S, 7 * S]   # out of order; gap 3-6 s; none after 7 s
    truth = {s: make_transform(rotation_z(0.1 * s / S), [s / S, 0.0, 0.0]) for s in pstamps}
    bag = write_bag(tmp_path / 'b', 'mcap', clouds, cstamps, [truth[s] for s in pstamps],
                    pstamps)
    src = open_source(bag, max_gap_s=1.0)
    got = list(src)
    assert [sm.stamp_ns for sm, _ in got] == cstamps[:3] + [cstamps[4]]
    assert src.skipped_no_pose == 2 and len(src) == 6
    for sm, T in got:
        expect = make_transform(rotation_z(0.1 * sm.stamp_ns / S), [sm.stamp_ns / S, 0.0, 0.0])
        assert rte_m(T, expect) < 1e-9 and rre_deg(T, expect) < 1e-6
    assert open_source(bag, max_gap_s=5.0).pose_topic == '/gt_pose'
    assert len(list(open_source(bag, max_gap_s=5.0))) == 5
