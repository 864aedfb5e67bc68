"""bench/foreign_forest.py on a tiny world: its bags read through the project's readers (another
driver's PointCloud2 layout, Odometry ground truth beside /odom) and the public CLI scores them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
WEIGHTS = REPO / 'weights' / 'cpu-small.safetensors'
sys.path.insert(0, str(REPO / 'bench'))


def test_the_bags_hold_what_was_simulated(tmp_path):
    import foreign_forest as ff

    from hotfloc_core.io import bags
    from hotfloc_core.odometry_gate import read_bag_odometry

    sc = next(s for s in ff.SCENARIOS if s.name == 'savanna_os0')
    world = ff.make_world(sc, 20.0, margin_m=15.0)
    clouds, T_gt, stamps, odom, odom_stamps = ff.simulate(world, sc, 0, 3, 4.0)
    assert len(clouds) >= 2 and all(len(c[0]) > 1000 for c in clouds)
    bag = tmp_path / 'session_00'
    ff.write_bag(bag, ff.SENSORS[sc.map_sensor], clouds, T_gt, stamps, odom, odom_stamps)
    read = list(bags.read_clouds(bag))           # the only PointCloud2 topic: /points
    assert [s for s, _ in read] == [int(s) for s in stamps]
    for (_, pts), (sim, _) in zip(read, clouds):
        np.testing.assert_array_equal(pts, sim)  # Ouster layout: padding after z skipped
    gt_stamps, poses = bags.read_poses(bag, bags.resolve_pose_topic(bag, None))
    np.testing.assert_allclose(poses, T_gt, atol=1e-9)
    odo = read_bag_odometry(bag, exclude=('/ground_truth',))
    assert odo is not None and odo.topic == '/odom'


def test_a_forward_solid_state_sensor_sees_only_its_field_of_view_and_round_trips(tmp_path):
    import foreign_forest as ff

    from hotfloc_core.io import bags

    sc = next(s for s in ff.SOLID_STATE if s.name == 'conifer_avia')
    sensor = ff.SENSORS['avia']
    world = ff.make_world(sc, 22.0, margin_m=15.0)
    clouds, T_gt, stamps, odom, odom_stamps = ff.simulate(world, sc, 0, 1, 4.0)
    pts = clouds[0][0]
    assert len(pts) > 5000 and clouds[0][1].max() <= 5          # 6 emitter lines
    # one sweep from the body origin: every ray within +-35.2 deg of x forward
    import open3d as o3d

    verts, faces = ff.session_mesh(world, sc, 0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    T, _ = ff.session_trajectory(world, sc, 0)
    sweep, _ = ff.scan(scene, sensor, T[len(T) // 2], np.random.default_rng(0))
    azimuth = np.degrees(np.arctan2(sweep[:, 1], sweep[:, 0]))
    assert len(sweep) > 1000 and np.abs(azimuth).max() <= sensor.hfov_deg / 2 + 1e-3
    bag = tmp_path / 'session_00'
    ff.write_bag(bag, sensor, clouds, T_gt, stamps, odom, odom_stamps)
    read = list(bags.read_clouds(bag))           # livox layout: uint8 + float64 fields
    np.testing.assert_array_equal(read[0][1], pts)


@pytest.mark.skipif(not WEIGHTS.is_file(), reason='shipped weights missing')
def test_the_cli_protocol_scores_a_tiny_foreign_world(tmp_path):
    out = tmp_path / 'out'
    cmd = [sys.executable, str(REPO / 'bench' / 'foreign_forest.py'), '--out', str(out),
           '--only', 'savanna', '--submaps', '5', '--margin', '15', '--no-peers']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = json.loads((out / 'summary.json').read_text())
    assert [r['scenario'] for r in rows] == ['savanna_os0']
    r = rows[0]
    assert r['queries'] >= 3
    assert 0 <= r['wrong'] <= r['wrong'] + r['localised'] <= 100
    assert '| savanna_os0 | os0_128 / os0_128 |' in proc.stdout
    assert (out / 'savanna_os0' / 'map' / 'manifest.json').is_file()
