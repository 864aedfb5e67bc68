"""Node building blocks without DDS: the latest-only mailbox and scan accumulation."""

from __future__ import annotations

import threading
import time

import numpy as np

from hotfloc_core.geometry import apply, invert, make_transform, rotation_z
from hotfloc_ros.latest_slot import LatestSlot
from hotfloc_ros.scan_accumulator import OdometryBuffer, ScanAccumulator, interpolate_pose


def test_latest_slot_keeps_newest_and_counts_drops():
    slot = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.get(0.01) == 3
    assert slot.get(0.01) is None


def test_latest_slot_get_wakes_on_put_and_close():
    slot = LatestSlot()
    got = []
    t = threading.Thread(target=lambda: got.append(slot.get(5.0)))
    t.start()
    time.sleep(0.05)
    slot.put('x')
    t.join(2.0)
    assert got == ['x']
    t = threading.Thread(target=lambda: got.append(slot.get(5.0)))
    t.start()
    t0 = time.monotonic()
    slot.close()
    t.join(2.0)
    assert got == ['x', None] and time.monotonic() - t0 < 1.0


def test_interpolated_odometry():
    buf = OdometryBuffer(max_gap_ns=200_000_000)
    T0 = make_transform(rotation_z(0.0), [0.0, 0.0, 0.0])
    T1 = make_transform(rotation_z(0.4), [2.0, 0.0, 0.0])
    buf.add(1_000_000_000, T0)
    buf.add(1_100_000_000, T1)
    mid = buf.lookup(1_050_000_000)
    np.testing.assert_allclose(mid, make_transform(rotation_z(0.2), [1.0, 0, 0]), atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(T0, T1, 1.0), T1, atol=1e-12)
    assert buf.lookup(2_000_000_000) is None  # beyond max gap
    np.testing.assert_allclose(buf.lookup(1_150_000_000), T1)


def test_accumulated_submap_is_the_world_in_the_last_body_frame():
    rng = np.random.default_rng(0)
    world = rng.uniform(-40, 40, size=(3000, 3)).astype(np.float32)  # odom frame
    acc = ScanAccumulator(distance_m=10.0)
    out = []
    poses = [make_transform(rotation_z(0.05 * k), [1.5 * k, 0.2 * k, 0.0]) for k in range(12)]
    for k, T in enumerate(poses):
        idx = rng.choice(len(world), 300, replace=False)
        scan_body = apply(invert(T), world[idx])
        sub = acc.add(scan_body, T, 1000 + k, 'base_link')
        if sub is not None:
            out.append((k, idx, sub))
    # 1.5 m steps (plus a little y): the first submap closes at the 8th scan (>= 10 m).
    assert [k for k, _, _ in out] == [7]
    k, _, sub = out[0]
    assert sub.stamp_ns == 1000 + k and sub.frame_id == 'base_link'
    assert len(sub.points) == 300 * (k + 1)
    in_odom = apply(poses[k], sub.points)
    # Every accumulated point is a world point (up to float32 rounding).
    d = np.min(np.linalg.norm(in_odom[:200, None, :] - world[None, :, :], axis=2), axis=1)
    assert d.max() < 1e-3
    assert acc.travelled_m < 10.0 and acc.num_points == 300 * (11 - k)


def test_accumulator_memory_is_capped():
    acc = ScanAccumulator(distance_m=1000.0, max_points=1000)
    for k in range(10):
        acc.add(np.ones((400, 3), np.float32), make_transform(np.eye(3), [k, 0, 0]), k)
    assert acc.num_points == 1000
