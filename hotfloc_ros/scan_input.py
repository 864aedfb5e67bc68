"""`scans` input mode of the node: raw scans + nav_msgs/Odometry -> accumulated submaps.

Callbacks only queue (bounded deque; overflow is counted as a dropped scan). A thread pairs each
scan with the odometry pose at its stamp (waiting briefly for odometry to catch up), feeds the
ScanAccumulator and hands every finished submap to the node's worker.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2

from hotfloc_core.errors import HotflocError
from hotfloc_ros.conversions import odometry_to_matrix, pointcloud2_to_submap, stamp_to_ns
from hotfloc_ros.scan_accumulator import OdometryBuffer, ScanAccumulator

SCAN_QUEUE_DEPTH = 64
ODOM_WAIT_S = 0.5


class ScanInput:
    """Owns the scan / odometry subscriptions and the accumulation thread of one node."""

    def __init__(self, node, node_cfg, emit: Callable, report_error: Callable,
                 callback_group, on_odometry: Callable | None = None) -> None:
        from hotfloc_ros.qos import subscribe_clouds

        self._node = node
        self._emit = emit
        self._report_error = report_error
        self._on_odometry = on_odometry  # (stamp ns, T_odom_body): the node's odometry gate
        self._scans: deque = deque()
        self._cond = threading.Condition()
        self._odom = OdometryBuffer()
        self._acc = ScanAccumulator(node_cfg.accumulate_distance_m)
        self._stop = threading.Event()
        self.duplicates = subscribe_clouds(node, PointCloud2, node_cfg.cloud_topic,
                                           self._on_scan, node_cfg.reliability, callback_group)
        node.create_subscription(Odometry, node_cfg.odom_topic, self._on_odom, 50,
                                 callback_group=callback_group)
        self._thread = threading.Thread(target=self._run, name='hotfloc-scans', daemon=True)
        self._thread.start()

    def _on_scan(self, msg: PointCloud2) -> None:
        with self._cond:
            if len(self._scans) >= SCAN_QUEUE_DEPTH:
                self._scans.popleft()
                self._count_drop()
            self._scans.append(msg)
            self._cond.notify()

    def _on_odom(self, msg: Odometry) -> None:
        try:
            stamp, T = odometry_to_matrix(msg)
        except HotflocError as exc:
            self._report_error(f'bad odometry: {exc}', 0)
            return
        with self._cond:
            self._odom.add(stamp, T)
            self._cond.notify()
        if self._on_odometry is not None:
            self._on_odometry(stamp, T)

    def _count_drop(self) -> None:
        with self._node._lock:
            self._node.counters.dropped_scans += 1

    def _next_scan(self):
        with self._cond:
            while not self._scans and not self._stop.is_set():
                self._cond.wait(0.25)
            return self._scans.popleft() if self._scans else None

    def _odom_at(self, stamp_ns: int):
        deadline = time.monotonic() + ODOM_WAIT_S
        with self._cond:
            while not self._stop.is_set():
                latest = self._odom.latest_stamp
                if (latest is not None and latest >= stamp_ns) or time.monotonic() > deadline:
                    break
                self._cond.wait(0.05)
            return self._odom.lookup(stamp_ns)

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self._next_scan()
            if msg is None:
                continue
            stamp_ns = stamp_to_ns(msg.header.stamp)
            with self._node._lock:
                self._node.counters.received += 1
            try:
                scan = pointcloud2_to_submap(msg)
            except HotflocError as exc:
                self._report_error(f'{type(exc).__name__}: {exc}', stamp_ns)
                continue
            T = self._odom_at(stamp_ns)
            if T is None:
                self._count_drop()
                continue
            self._acc.distance_m = self._node.cfg.node.accumulate_distance_m
            submap = self._acc.add(scan.points, T, stamp_ns, scan.frame_id)
            if submap is not None and self._emit(submap):
                with self._node._lock:
                    self._node.counters.dropped_stale += 1

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=5.0)
