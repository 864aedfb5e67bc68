"""`ros2 run hotfloc_ros localiser`: the global localisation node (thin layer over the core).

Threads: the executor runs the callbacks, which only hand messages over (never block); a
worker thread takes the *latest* submap (older unprocessed ones are dropped and counted) and
runs ``hotfloc_core.localiser.Localiser``: with ``node.pipelined`` (off by default) it encodes and
re-ranks (``rank``) and hands the result to a second worker that registers, gates and
publishes (``verify``), so the next submap is encoded while the last one registers; the
hand-over holds one ranked submap (the first worker waits for the second, so no work is thrown
away and the latest input still wins). Without it (default: lower latency on 2 cores,
docs/performance.md "Node") one worker does both. In ``scans`` mode a thread
accumulates raw scans with odometry into submaps (hotfloc_ros/scan_accumulator.py). With
odometry (``odom``, optional in ``submap`` mode) every accepted fix passes the odometry
consistency gate (hotfloc_core/odometry_gate.py, ``accept.odometry``) before it is published.

Topics (node-relative, remappable): sub ``cloud`` (PointCloud2; sensor-data QoS unless
``reliability:=reliable``) and ``odom`` (nav_msgs/Odometry; required in scans mode, feeds the
odometry gate in both modes); pub ``~/pose``
(PoseWithCovarianceStamped in ``map_frame``, stamp = submap stamp, reliable + transient local,
depth 1, like AMCL), ``~/candidates`` (PoseArray, re-ranked order), ``~/markers``
(MarkerArray) and ``/diagnostics`` (DiagnosticArray). Services ``~/reload_map`` and
``~/relocalise`` (std_srvs/Trigger). No TF is broadcast (see README: robot_localization EKF).
"""

from __future__ import annotations

import os

# OpenMP's default spinning wait collapses 2-thread torch on a CPU shared with other processes
# (docs/performance.md, Encoder); must be set before torch is imported. Override by exporting it.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

import argparse
import logging
import queue
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from hotfloc_core.database import is_aerial_map
from hotfloc_core.errors import ConfigError, HotflocError
from hotfloc_core.odometry_gate import OdometryGate, OdometryTrack
from hotfloc_core.types import LocalisationResult, Submap
from hotfloc_ros import diagnostics as diag
from hotfloc_ros.conversions import (
    candidates_to_pose_array,
    odometry_to_matrix,
    pointcloud2_to_submap,
    result_to_pose_msg,
    stamp_to_ns,
)
from hotfloc_ros.latest_slot import LatestSlot
from hotfloc_ros.live_config import apply_live_config
from hotfloc_ros.markers import result_markers
from hotfloc_ros.params import (
    apply_changes,
    config_from_values,
    declare_parameters,
    needs_localiser_rebuild,
    parameter_specs,
)
from hotfloc_ros.qos import OUTPUT_QOS, POSE_QOS, subscribe_clouds

log = logging.getLogger(__name__)
HEARTBEAT_PERIOD_S = 1.0
BUSY_WARN_S = 30.0  # heartbeat WARN when one submap has been in the pipeline this long


class LocaliserNode(Node):
    """The localiser node; see the module docstring for topics, services and threads."""

    def __init__(self, node_name: str = 'localiser', **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self._specs = parameter_specs()
        values = declare_parameters(self, self._specs)
        self.cfg = config_from_values(values, self._specs)  # raises ConfigError with the path
        self._lock = threading.Lock()  # guards cfg, _pending, _localiser, counters
        self._pending: set[str] = set()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.counters = diag.NodeCounters()
        self._localiser = None
        self._map_error = 'loading'
        self._force_next = threading.Event()
        self._stop = threading.Event()
        self._slot = LatestSlot()
        self._last_stamp_ns: int | None = None
        self._busy_since: float | None = None  # monotonic s when the current submap started
        self._back_busy_since: float | None = None  # the same for the registering worker
        self._ranked: queue.Queue = queue.Queue(maxsize=1)  # rank -> verify hand-over
        self._verify_lock = threading.Lock()  # one verify sees one set of live settings
        self._hw = self.get_fully_qualified_name()
        self._odom_track = OdometryTrack()
        self._gate = OdometryGate(self.cfg.accept.odometry, self._odom_track)  # verify side only
        self._gate_reset = threading.Event()

        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, '~/pose', POSE_QOS)
        self.cand_pub = self.create_publisher(PoseArray, '~/candidates', OUTPUT_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, '~/markers', OUTPUT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)

        self._sub_group = MutuallyExclusiveCallbackGroup()
        self._srv_group = MutuallyExclusiveCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()
        node_cfg = self.cfg.node
        self._scans = None
        self._duplicates = None
        if node_cfg.input_mode == 'scans':
            from hotfloc_ros.scan_input import ScanInput
            self._scans = ScanInput(self, node_cfg, self._slot.put, self._report_error,
                                    self._sub_group, on_odometry=self._odom_track.add)
            self._duplicates = self._scans.duplicates
        else:
            self._duplicates = subscribe_clouds(self, PointCloud2, node_cfg.cloud_topic,
                                                self._on_cloud, node_cfg.reliability,
                                                self._sub_group)
            self.create_subscription(Odometry, node_cfg.odom_topic, self._on_odom, 50,
                                     callback_group=self._sub_group)
        self.create_service(Trigger, '~/reload_map', self._on_reload_map,
                            callback_group=self._srv_group)
        self.create_service(Trigger, '~/relocalise', self._on_relocalise,
                            callback_group=self._srv_group)
        self.create_timer(HEARTBEAT_PERIOD_S, self._heartbeat, callback_group=self._timer_group,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._worker = threading.Thread(target=self._run, name='hotfloc-localiser', daemon=True)
        self._back = None
        if node_cfg.pipelined:
            self._back = threading.Thread(target=self._run_back, name='hotfloc-register',
                                          daemon=True)
            self._back.start()
        self._worker.start()

    # ------------------------------------------------------------------ callbacks (never block)
    def _on_cloud(self, msg: PointCloud2) -> None:
        with self._lock:
            self.counters.received += 1
        if self._slot.put(msg):
            with self._lock:
                self.counters.dropped_stale += 1

    def _on_odom(self, msg: Odometry) -> None:
        try:
            stamp, T = odometry_to_matrix(msg)
        except HotflocError as exc:
            self._report_error(f'bad odometry: {exc}', 0)
            return
        self._odom_track.add(stamp, T)

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        with self._lock:
            try:
                cfg, changed = apply_changes(self.cfg, changes, self._specs)
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            self.cfg = cfg
            self._pending.update(d for d in changed if needs_localiser_rebuild(d))
        return SetParametersResult(successful=True)

    def _on_relocalise(self, request, response):
        self._force_next.set()
        response.success = True
        response.message = 'the next submap is processed even if rate-limited'
        return response

    def _on_reload_map(self, request, response):
        with self._lock:
            cfg = self.cfg
            loc = self._localiser
        path = cfg.node.map_path
        try:
            if not path:
                raise ConfigError('map_path: not set; set the parameter, then call reload_map')
            if loc is None:
                self._load_localiser(cfg)
                n = len(self._localiser.database)
            else:
                from hotfloc_core.database import MapDatabase
                db = MapDatabase.open(path, expected_fingerprint=loc.network.fingerprint(),
                                      verify=cfg.node.verify_map,
                                      skip_damaged=cfg.node.skip_damaged_entries)
                loc.swap_database(db)
                self._gate_reset.set()   # the worker's next fix starts a new reference
                n = len(db)
                with self._lock:   # a map used without damaged entries stays a WARN
                    self._map_error = _dropped_note(loc)[2:]
        except (HotflocError, OSError, ValueError) as exc:
            kept = 'keeping the previous map' if loc is not None else 'no map loaded'
            response.success = False
            response.message = f'reload_map {path!r} failed: {exc}; {kept}'
            with self._lock:
                self._map_error = response.message if loc is not None else str(exc)
            self.get_logger().error(response.message)
            self._report_error(response.message, 0)
            return response
        response.success = True
        note = _dropped_note(self._localiser)
        response.message = f'map {path!r} loaded ({n} entries{note})'
        (self.get_logger().warning if note else self.get_logger().info)(response.message)
        return response

    def _counters_snapshot(self) -> diag.NodeCounters:
        """A copy of the counters with the duplicate filter's count (caller holds _lock)."""
        counters = diag.NodeCounters(**vars(self.counters))
        if self._duplicates is not None:
            counters.duplicates = self._duplicates.duplicates
        return counters

    def _heartbeat(self) -> None:
        self.diag_pub.publish(diag.diagnostic_array([self.heartbeat_status()], self._now_ns()))

    def heartbeat_status(self):
        """Node status: map loaded?, last reload failure, worker stuck?, counters."""
        with self._lock:
            loaded = self._localiser is not None
            message = 'running' if loaded else f'no map: {self._map_error}'
            level = diag.OK if loaded else diag.ERROR
            if loaded and self._map_error:
                level, message = diag.WARN, self._map_error
            counters = self._counters_snapshot()
        since = [t for t in (self._busy_since, self._back_busy_since) if t is not None]
        busy = 0.0 if not since else time.monotonic() - min(since)
        if busy > BUSY_WARN_S and level == diag.OK:
            level, message = diag.WARN, f'one submap has been in the pipeline for {busy:.0f} s'
        extra = self._info_pairs() + [('worker_busy_s', f'{busy:.1f}')]
        return diag.heartbeat_status(level, message, counters, self._hw, extra)

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        with self._lock:
            cfg = self.cfg
        if cfg.node.map_path:
            try:
                self._load_localiser(cfg)
            except (HotflocError, OSError, ValueError) as exc:
                self.get_logger().error(f'could not load map / weights: {exc}')
                with self._lock:
                    self._map_error = str(exc)
        else:
            with self._lock:
                self._map_error = 'map_path is not set'
        while not self._stop.is_set():
            item = self._slot.get(timeout=0.25)
            if item is None:
                continue
            self._busy_since = time.monotonic()
            try:
                self._process(item)
            except Exception as exc:  # the worker must survive anything a message can cause
                log.exception('unexpected error while processing a submap')
                self._report_error(f'internal error: {type(exc).__name__}: {exc}', 0)
            finally:
                self._busy_since = None

    def _load_localiser(self, cfg) -> None:
        from hotfloc_core.localiser import Localiser

        t0 = time.perf_counter()
        loc = Localiser.from_config(cfg, cfg.node.map_path, cfg.node.weights or None,
                                    device=cfg.runtime.device,
                                    verify_map=cfg.node.verify_map,
                                    skip_damaged=cfg.node.skip_damaged_entries)
        with self._lock:
            self._localiser, self._map_error = loc, _dropped_note(loc)[2:]
        note = _dropped_note(loc)
        (self.get_logger().warning if note else self.get_logger().info)(
            f'loaded map {cfg.node.map_path!r} ({len(loc.database)} entries{note}) in '
            f'{time.perf_counter() - t0:.1f} s')

    def _rate_limited(self, stamp_ns: int, limit_hz: float) -> bool:
        if self._force_next.is_set():
            self._force_next.clear()
            return False
        last = self._last_stamp_ns
        if limit_hz <= 0 or last is None or stamp_ns < last:
            return False
        return stamp_ns - last < 1e9 / limit_hz

    def _process(self, item: PointCloud2 | Submap) -> None:
        stamp_ns = item.stamp_ns if isinstance(item, Submap) else stamp_to_ns(item.header.stamp)
        with self._lock:
            cfg = self.cfg
            loc = self._localiser
        if self._rate_limited(stamp_ns, cfg.node.publish_rate_limit):
            with self._lock:
                self.counters.dropped_rate_limit += 1
            return
        self._last_stamp_ns = stamp_ns
        t0 = time.perf_counter()
        try:
            submap = item if isinstance(item, Submap) else pointcloud2_to_submap(item)
            decode_ms = (time.perf_counter() - t0) * 1e3
            if loc is None:
                self._report_error(f'no map loaded ({self._map_error})', stamp_ns)
                return
            with self._lock:
                pending, self._pending = self._pending, set()
                cfg = self.cfg
            if pending:
                with self._verify_lock:
                    apply_live_config(loc, cfg, pending)
            if self._back is None:          # one worker: the whole pipeline here
                self._finish(loc.localise(submap, prior=self._prior(cfg, submap.stamp_ns)), cfg,
                             stamp_ns, decode_ms)
                return
            ranked = loc.rank(loc.encode(submap))
        except HotflocError as exc:
            self._report_error(f'{type(exc).__name__}: {exc}', stamp_ns)
            return
        job = (loc, ranked, cfg, stamp_ns, decode_ms)
        while not self._stop.is_set():      # wait for the registering worker: nothing dropped
            try:
                self._ranked.put(job, timeout=0.25)
                return
            except queue.Full:
                continue

    def _run_back(self) -> None:
        """The registering worker (``node.pipelined``): verify, gate and publish."""
        while not self._stop.is_set():
            try:
                job = self._ranked.get(timeout=0.25)
            except queue.Empty:
                continue
            self._back_busy_since = time.monotonic()
            loc, ranked, cfg, stamp_ns, decode_ms = job
            try:
                with self._verify_lock:
                    result = loc.verify(ranked, self._prior(cfg, ranked.query.stamp_ns))
                self._finish(result, cfg, stamp_ns, decode_ms)
            except HotflocError as exc:
                self._report_error(f'{type(exc).__name__}: {exc}', stamp_ns)
            except Exception as exc:  # the worker must survive anything a message can cause
                log.exception('unexpected error while registering a submap')
                self._report_error(f'internal error: {type(exc).__name__}: {exc}', 0)
            finally:
                self._back_busy_since = None

    def _sync_gate(self, cfg) -> None:
        """The odometry gate with the live config (and reset after a map swap)."""
        if self._gate_reset.is_set():
            self._gate_reset.clear()
            self._gate.reset()
        self._gate.cfg = cfg.accept.odometry

    def _prior(self, cfg, stamp_ns: int):
        """The gate's odometry prior for the localiser's early acceptance (or None)."""
        self._sync_gate(cfg)
        return self._gate.early_prior(stamp_ns)

    def _finish(self, result: LocalisationResult, cfg, stamp_ns: int, decode_ms: float) -> None:
        """Pass a localisation through the odometry gate and publish it."""
        try:
            self._sync_gate(cfg)
            result = self._gate.apply(result)
        except HotflocError as exc:
            self._report_error(f'{type(exc).__name__}: {exc}', stamp_ns)
            return
        result.timings_ms['decode'] = decode_ms
        self._publish(result, cfg.node.map_frame)

    def _publish(self, result: LocalisationResult, map_frame: str) -> None:
        gate = self._gate.last
        if result.accepted:
            self.pose_pub.publish(result_to_pose_msg(result, map_frame))
        self.cand_pub.publish(candidates_to_pose_array(result.candidates, result.stamp_ns,
                                                       map_frame))
        self.marker_pub.publish(result_markers(result, map_frame))
        with self._lock:
            self.counters.processed += 1
            if result.accepted:
                self.counters.accepted += 1
            else:
                self.counters.rejected += 1
            if gate.status == 'held':
                self.counters.held_odometry += 1
            counters = self._counters_snapshot()
        status = diag.result_status(result, counters, self._hw,
                                    self._info_pairs() + gate.as_pairs())
        self.diag_pub.publish(diag.diagnostic_array([status], self._now_ns()))

    def _report_error(self, reason: str, stamp_ns: int) -> None:
        """ERROR diagnostic (bad cloud, no map, failed reload); the node carries on."""
        with self._lock:
            self.counters.errors += 1
            counters = self._counters_snapshot()
        self.get_logger().warning(reason, throttle_duration_sec=1.0)
        status = diag.error_status(reason, stamp_ns, counters, self._hw, self._info_pairs())
        self.diag_pub.publish(diag.diagnostic_array([status], self._now_ns()))

    def _info_pairs(self) -> list[tuple[str, str]]:
        cfg, loc = self.cfg, self._localiser
        entries, reranker = '', cfg.reranker
        if loc is not None:
            try:
                entries = str(len(loc.database))
                if getattr(loc, 'aerial_reranker', None) and is_aerial_map(loc.database):
                    reranker = f'{loc.aerial_reranker} (map of aerial tiles)'
            except Exception:  # a deleted or broken map must not break diagnostics
                entries = '?'
        return [('map_path', cfg.node.map_path), ('map_entries', entries),
                ('reranker', reranker), ('input_mode', cfg.node.input_mode)]

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    # ------------------------------------------------------------------ lifecycle
    def shutdown(self) -> None:
        """Stop the worker threads (called before destroy_node)."""
        self._stop.set()
        self._slot.close()
        if self._scans is not None:
            self._scans.stop()
        self._worker.join(timeout=5.0)
        if self._back is not None:
            self._back.join(timeout=5.0)


def _dropped_note(loc) -> str:
    """', N damaged entries dropped (...)' for a map opened with skip_damaged_entries."""
    db = loc.database
    dropped = getattr(db, 'dropped_entries', ())
    if not dropped:
        return ''
    noun = 'entry' if len(dropped) == 1 else 'entries'
    return f', {len(dropped)} damaged {noun} dropped: {db.damage.describe()}'


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='localiser',
        description='HOTFLoc++ global LiDAR localisation node: PointCloud2 submaps in, '
                    'map-frame PoseWithCovarianceStamped out.',
        epilog='ROS arguments follow --ros-args, e.g. localiser --ros-args --params-file '
               'config/localiser.yaml -p map_path:=/maps/forest -r cloud:=/points. '
               'Run with --list-parameters for every parameter with unit and range.')
    parser.add_argument('--list-parameters', action='store_true',
                        help='print every parameter (name, default, unit, range) and exit')
    return parser


def main(argv: list[str] | None = None) -> int:
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(argv)[1:])
    if args.list_parameters:
        for s in parameter_specs():
            flag = ' (read-only)' if s.read_only else ''
            print(f'{s.name} = {s.default!r}  # {s.description}{flag}')
        return 0
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    rclpy.init(args=argv)
    node = None
    try:
        node = LocaliserNode()
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        executor.spin()
    except ConfigError as exc:
        print(f'localiser: invalid parameter: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
