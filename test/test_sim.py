"""Simulator: output layout, determinism, overlap, bag round trips, aerial/ground agreement."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hotfloc_core.geometry import apply, make_transform, quat_to_matrix
from hotfloc_core.sim import generate, get_preset, simulate
from hotfloc_ros.cli import main


@pytest.fixture(scope='module')
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp('sim') / 'tiny'
    assert main(['simulate', str(out), '--preset', 'tiny', '--seed', '3']) == 0
    return out


def _poses(folder: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    with open(folder / 'poses.csv') as f:
        rows = list(csv.DictReader(f))
    files = [r['file'] for r in rows]
    stamps = np.array([int(r['stamp_ns']) for r in rows])
    T = np.array([make_transform(quat_to_matrix([float(r[k]) for k in ('qx', 'qy', 'qz', 'qw')]),
                                 [float(r[k]) for k in 'xyz']) for r in rows])
    return files, stamps, T


def test_output_layout(run_dir: Path):
    for name in ('world.json', 'splits.json', 'summary.md', 'world.png', 'submaps.png'):
        assert (run_dir / name).is_file(), name
    header = (run_dir / 'folders/session_00/poses.csv').read_text().splitlines()[0]
    assert header == 'file,stamp_ns,x,y,z,qx,qy,qz,qw'
    world = json.loads((run_dir / 'world.json').read_text())
    assert world['preset'] == 'tiny' and world['seed'] == 3 and world['counts']['trees'] > 10
    for s in ('session_00', 'session_01'):
        files, stamps, T = _poses(run_dir / 'folders' / s)
        assert len(files) == get_preset('tiny').num_submaps
        assert np.all(np.diff(stamps) > 0)
        for f in files:
            pts = np.load(run_dir / 'folders' / s / f)
            assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3
            assert len(pts) > 500
            # Cropped to the radius and voxelised (no two points in one 0.4 m voxel).
            assert np.linalg.norm(pts, axis=1).max() <= 25.0 + 1e-3
            keys = np.floor(pts / 0.4).astype(np.int64)
            assert len(np.unique(keys, axis=0)) == len(pts)
    assert (run_dir / 'bags/session_01').is_dir()


def test_query_database_overlap_as_configured(run_dir: Path):
    splits = json.loads((run_dir / 'splits.json').read_text())
    assert splits['database'] == ['session_00'] and splits['query'] == ['session_01']
    assert set(splits['train']) == {'session_00', 'session_01'}
    pos = splits['positives']['session_01']['session_00']
    _, _, Tq = _poses(run_dir / 'folders/session_01')
    _, _, Td = _poses(run_dir / 'folders/session_00')
    # Positives agree with the poses on disk.
    d = np.linalg.norm(Tq[:, None, :2, 3] - Td[None, :, :2, 3], axis=2)
    for i, p in enumerate(pos):
        assert p == sorted(np.flatnonzero(d[i] <= splits['positive_radius_m']).tolist())
    frac = np.mean([len(p) > 0 for p in pos])
    overlap = get_preset('tiny').trajectory.overlap
    assert abs(frac - overlap) <= 0.2, (frac, overlap)
    # The query runs in the opposite direction over the shared part.
    yaw_q = np.arctan2(Tq[:, 1, 0], Tq[:, 0, 0])
    i = next(k for k, p in enumerate(pos) if p)
    yaw_d = np.arctan2(Td[pos[i][0], 1, 0], Td[pos[i][0], 0, 0])
    assert np.cos(yaw_q[i] - yaw_d) < -0.5


def _check_cloud_bytes(data: bytes | np.ndarray, width: int, expected: np.ndarray) -> None:
    pts = np.frombuffer(bytes(data), dtype='<f4').reshape(width, 3)
    np.testing.assert_array_equal(pts, expected)


def test_bag_roundtrip_rosbags(run_dir: Path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    folder = run_dir / 'folders/session_00'
    files, stamps, T = _poses(folder)
    clouds, gts, odom = [], [], []
    with Reader(run_dir / 'bags/session_00') as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            '/submap': 'sensor_msgs/msg/PointCloud2', '/gt_pose': 'geometry_msgs/msg/PoseStamped',
            '/odom': 'nav_msgs/msg/Odometry'}
        for conn, t, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
            assert stamp == t
            {'/submap': clouds, '/gt_pose': gts, '/odom': odom}[conn.topic].append((stamp, msg))
    assert [s for s, _ in clouds] == stamps.tolist() == [s for s, _ in gts]
    for (_, m), f in zip(clouds, files):
        assert m.header.frame_id == 'base_link' and [x.name for x in m.fields] == ['x', 'y', 'z']
        _check_cloud_bytes(m.data, m.width, np.load(folder / f))
    for (_, m), Ti in zip(gts, T):
        assert m.header.frame_id == 'map'
        p = m.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], Ti[:3, 3], atol=1e-5)
    assert all(m.header.frame_id == 'odom' and m.child_frame_id == 'base_link' for _, m in odom)
    rate = (len(odom) - 1) / ((odom[-1][0] - odom[0][0]) * 1e-9)
    assert rate >= 9.9
    # The twist integrates to the pose change (yaw rate about body z).
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                   m.pose.pose.orientation.z, m.pose.pose.orientation.w] for _, m in odom])
    yaw = np.unwrap([np.arctan2(R[1, 0], R[0, 0]) for R in map(quat_to_matrix, q)])
    t_s = np.array([s for s, _ in odom]) * 1e-9
    wz = np.array([m.twist.twist.angular.z for _, m in odom])
    assert abs(np.sum(wz[1:] * np.diff(t_s)) - (yaw[-1] - yaw[0])) < 0.05
    # Odometry drifts, but between consecutive submaps it agrees with the ground truth.
    o_xyz = np.array([[m.pose.pose.position.x, m.pose.pose.position.y,
                       m.pose.pose.position.z] for _, m in odom])
    o_at = o_xyz[np.searchsorted(t_s, stamps * 1e-9 - 1e-6)]
    step_gt = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    step_odom = np.linalg.norm(np.diff(o_at, axis=0), axis=1)
    np.testing.assert_allclose(step_odom, step_gt, rtol=0.1, atol=0.1)


def test_bag_roundtrip_mcap_ros2(run_dir: Path):
    from mcap_ros2.reader import read_ros2_messages

    folder = run_dir / 'folders/session_01'
    files, stamps, _ = _poses(folder)
    bag = next((run_dir / 'bags/session_01').glob('*.mcap'))
    got = [(m.log_time_ns, m.ros_msg) for m in read_ros2_messages(str(bag), topics=['/submap'])]
    assert [t for t, _ in got] == stamps.tolist()
    for (_, msg), f in zip(got, files):
        _check_cloud_bytes(msg.data, msg.width, np.load(folder / f))


def test_sqlite3_storage(tmp_path: Path):
    from rosbags.rosbag2 import Reader

    res = generate(tmp_path / 'sq', 'tiny', seed=1, num_sessions=1, num_submaps=2,
                   storage='sqlite3', aerial=False, summary=False)
    bag = tmp_path / 'sq/bags/session_00'
    assert list(bag.glob('*.db3'))
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts['/submap'] == 2 == len(res.sessions[0].submaps)


def test_aerial_tiles_agree_with_ground_submaps(run_dir: Path):
    a_files, _, Ta = _poses(run_dir / 'aerial')
    assert len(a_files) >= 1
    aerial = np.concatenate([apply(T, np.load(run_dir / 'aerial' / f).astype(np.float64))
                             for f, T in zip(a_files, Ta)])
    tree = cKDTree(aerial)
    files, _, T = _poses(run_dir / 'folders/session_00')
    for f, Ti in list(zip(files, T))[::3]:
        body = np.load(run_dir / 'folders/session_00' / f).astype(np.float64)
        ground = body[body[:, 2] < -1.0]  # mostly terrain below the sensor
        d, _ = tree.query(apply(Ti, ground))
        assert np.median(d) < 0.6, np.median(d)
        # A wrong pose (3 m off) agrees clearly worse: the check can fail.
        d_bad, _ = tree.query(apply(Ti, ground) + np.array([3.0, 0.0, 1.0]))
        assert np.median(d_bad) > np.median(d) + 0.3


def test_deterministic_and_seed_dependent():
    a = simulate('tiny', seed=5, num_sessions=2, num_submaps=2, aerial=False)
    b = simulate('tiny', seed=5, num_sessions=2, num_submaps=2, aerial=False)
    c = simulate('tiny', seed=6, num_sessions=1, num_submaps=2, aerial=False)
    for sa, sb in zip(a.sessions, b.sessions):
        np.testing.assert_array_equal(sa.T_map_body, sb.T_map_body)
        np.testing.assert_array_equal(sa.stamps_ns, sb.stamps_ns)
        for pa, pb in zip(sa.submaps, sb.submaps):
            np.testing.assert_array_equal(pa, pb)
    assert not np.allclose(a.sessions[0].T_map_body[0], c.sessions[0].T_map_body[0])


def test_sessions_change_the_world():
    from hotfloc_core.sim.generate import make_world
    from hotfloc_core.sim.world import session_layout

    p = get_preset('tiny')
    p.changes.p_fall, p.changes.p_cut = 0.2, 0.1
    world = make_world(p, 0, 4, 2)
    s0, s1 = session_layout(world, 0), session_layout(world, 1)
    st0 = [t.state for t in s0.trees]
    st1 = [t.state for t in s1.trees[:len(st0)]]
    assert set(st0) == {'standing'}
    changed = np.mean([a != b for a, b in zip(st0, st1)])
    assert 0.15 < changed < 0.45
    assert len(s1.trees) >= len(s0.trees)  # saplings
    assert not np.array_equal(s0.shrubs, s1.shrubs)  # undergrowth replaced
    growth = [b.crown_scale / a.crown_scale for a, b in zip(s0.trees, s1.trees)]
    assert np.std(growth) > 0.02  # crowns grew or shrank


def test_parked_cars_move_between_sessions():
    from hotfloc_core.sim.generate import make_world
    from hotfloc_core.sim.world import session_layout

    world = make_world(get_preset('urban'), 1, 20, 2)
    assert len(world.buildings) > 3 and len(world.poles) > 3 and len(world.car_slots) > 6
    c0, c1 = session_layout(world, 0).cars, session_layout(world, 1).cars
    assert len(c0) > 2 and len(c1) > 2
    same = {tuple(np.round(r[:2], 3)) for r in c0} & {tuple(np.round(r[:2], 3)) for r in c1}
    assert len(same) < 0.8 * min(len(c0), len(c1))


def test_mixed_presets_vary_by_seed():
    a, b, a2 = get_preset('mixed', 1), get_preset('mixed', 2), get_preset('mixed', 1)
    assert a.to_dict() == a2.to_dict()
    assert a.to_dict() != b.to_dict()
    names = {get_preset('mixed', s).world.layout for s in range(12)}
    assert len(names) >= 2


def test_varied_worlds_change_the_lidar_of_later_sessions_only():
    from hotfloc_core.sim.presets import varied_preset

    seeds = range(2000, 2012)
    changed = [s for s in seeds
               if varied_preset(s).sensor_for(1) != varied_preset(s).sensor_for(0)]
    assert 3 <= len(changed) <= 10          # about VARIED_SENSOR_PROB of the worlds
    for s in seeds:   # the first session is the mixed world's, a later window never longer
        v, m = varied_preset(s), get_preset('mixed', s)
        assert v.sensor_for(0) == m.sensor and v.trajectory_for(0) == m.trajectory
        assert v.trajectory_for(1).window_m <= m.trajectory.window_m
    seed = next(s for s in changed                 # same window: submaps at the same places
                if varied_preset(s).trajectory_for(1).window_m ==
                varied_preset(s).trajectory_for(0).window_m)
    a = simulate('mixed', seed, num_sessions=2, num_submaps=2, aerial=False)
    b = simulate(f'varied_{seed}', seed, num_sessions=2, num_submaps=2, aerial=False)
    for x, y in zip(a.sessions[0].submaps, b.sessions[0].submaps):
        np.testing.assert_array_equal(x, y)
    # another LiDAR sees the same world differently: other points, same place
    assert not np.array_equal(a.sessions[1].submaps[0], b.sessions[1].submaps[0])
    assert len(b.sessions[1].submaps[0]) > 2000
    np.testing.assert_allclose(a.sessions[1].T_map_body[:, :2, 3],
                               b.sessions[1].T_map_body[:, :2, 3], atol=1.0)


@pytest.mark.parametrize('name', ['eucalypt_dense', 'pine_plantation', 'open_woodland', 'urban',
                                  'mixed', 'varied'])
def test_every_preset_yields_lidar_submaps(name):
    res = simulate(name, seed=2, num_sessions=1, num_submaps=1, aerial=False)
    pts = res.sessions[0].submaps[0]
    crop = res.preset.trajectory.crop_radius_m
    assert len(pts) > 2000
    assert np.linalg.norm(pts, axis=1).max() <= crop + 1e-3
    # Ground below the sensor and structure above it (trunks, crowns or buildings).
    h = res.preset.sensor.mount_height_m
    assert np.mean(pts[:, 2] < -h + 1.0) > 0.1
    assert np.mean(pts[:, 2] > 0.5) > 0.02


def test_deciduous_trees_lose_leaves_in_winter():
    from hotfloc_core.sim.generate import make_world
    from hotfloc_core.sim.world import session_layout, session_season

    p = get_preset('tiny')
    p.changes.deciduous_fraction, p.changes.p_shed = 1.0, 0.0
    world = make_world(p, 4, 4, 2)
    seasons = [session_season(world, k) for k in range(4)]
    assert sorted(seasons) == sorted(['summer', 'autumn', 'winter', 'spring'])
    keep = {}
    for k, season in enumerate(seasons):
        trees = session_layout(world, k).trees[:len(world.trees)]
        keep[season] = np.mean([t.foliage_keep for t in trees if t.species == 'broadleaf'])
        other = [t.foliage_keep for t in trees if t.species == 'eucalypt']
        assert other and min(other) == 1.0  # evergreen
    assert keep['winter'] < 0.1 < keep['autumn'] < keep['spring'] < keep['summer'] == 1.0


def test_terrain_mesh_covers_the_ground_without_holes():
    import open3d as o3d

    from hotfloc_core.sim.generate import make_world
    from hotfloc_core.sim.world import make_scene

    world = make_world(get_preset('tiny'), 3, 8, 1)
    v, f = world.terrain.mesh(world.bounds, 35.0)
    scene = make_scene(v.astype(np.float32), f.astype(np.uint32))
    rng = np.random.default_rng(0)
    track = world.tracks[0]
    s = rng.uniform(0, track.length, 400)
    xy, t = track.at(s)
    xy = xy + rng.uniform(-30, 30, (400, 1)) * np.column_stack([-t[:, 1], t[:, 0]])
    rays = np.column_stack([xy, np.full(400, 500.0), np.tile([0.0, 0.0, -1.0], (400, 1))])
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))['t_hit'].numpy()
    z = 500.0 - hit
    assert np.isfinite(hit).all()
    # The mesh follows the height field (ruts included) up to roughness and interpolation.
    assert np.percentile(np.abs(z - world.terrain.height(xy)), 95) < 0.25


@pytest.mark.parametrize('overlap', [0.3, 1.0])
def test_overlap_is_configurable(overlap):
    from hotfloc_core.sim.writers import positive_pairs

    p = get_preset('tiny')
    p.trajectory.overlap = overlap
    res = simulate(p, seed=8, num_sessions=2, num_submaps=10, aerial=False)
    db, q = (s.T_map_body[:, :3, 3] for s in res.sessions)
    frac = np.mean([len(x) > 0 for x in positive_pairs(q, db, 3.0)])
    assert abs(frac - overlap) <= 0.15, (frac, overlap)


def test_a_map_built_from_aerial_tiles_is_re_ranked_by_terrain(run_dir: Path, tmp_path: Path):
    """`hotfloc build-map RUN/aerial` gives a map the localiser recognises as aerial tiles: the
    default re-ranker runs as `terrain` (query levelled by its trunks); a ground map keeps it."""
    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.database import is_aerial_map
    from hotfloc_core.io import open_source
    from hotfloc_core.localiser import Localiser

    cfg = HotflocConfig()
    maps = {}
    for name, source in (('aerial', run_dir / 'aerial'),
                         ('ground', run_dir / 'folders/session_00')):
        maps[name] = tmp_path / name
        assert main(['build-map', str(source), '-o', str(maps[name]), '--no-progress']) == 0
    submap = next(iter(open_source(str(run_dir / 'folders/session_01'), None, None,
                                   cfg.build.max_pose_gap_s)))[0]
    aerial = Localiser.from_config(cfg, maps['aerial'], rerankers=('msgv',))
    assert is_aerial_map(aerial.database) and aerial.aerial_reranker == 'terrain'
    query = aerial.encode(submap)
    assert query.up is not None and query.up[2] > 0.9
    ranked = aerial.rank(query)                       # the default: msgv -> terrain
    cands = [aerial.candidate_cache.levels(aerial.database, c.index, aerial.device)
             for c in ranked.candidates]
    _, direct = aerial.rerankers['terrain'].rerank(
        query.levels, cands, np.array([c.retrieval_score for c in ranked.candidates]), up=query.up)
    assert [c.rerank_score for c in ranked.candidates] == pytest.approx(direct.tolist())
    ground = Localiser.from_config(cfg, maps['ground'], rerankers=('msgv',))
    assert not is_aerial_map(ground.database) and 'terrain' in ground.rerankers
    assert ground.encode(submap).up is None           # no trunk levelling for a ground map
