"""`hotfloc evaluate --via-ros`: replay queries into a live localiser node over DDS.

A localiser node is started as a subprocess (use_sim_time, reliable cloud QoS, private ROS
domain). For each query the replayer publishes ``/clock`` = the query stamp, then the submap as
PointCloud2 (after the bag's odometry up to that stamp, when it has a nav_msgs/Odometry topic,
on the node's ``odom`` topic for its odometry gate), and waits until the node reports that stamp
on ``/diagnostics`` (OK, WARN or ERROR) and, when accepted, its ``~/pose``. Queries are sent in
lockstep (none dropped, so every query is scored); ``rate`` > 0 additionally caps the replay at
``rate`` x bag time.
"""

from __future__ import annotations

import logging
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from hotfloc_core.config import HotflocConfig
from hotfloc_core.config_base import set_dotted
from hotfloc_core.errors import HotflocError
from hotfloc_ros.params import config_as_yaml_params

log = logging.getLogger(__name__)
NODE_NAME = 'hotfloc_replay_localiser'
# Config sections passed to the node (model.* comes with the weights).
NODE_SECTIONS = ('reranker', 'preprocess', 'sgv', 'retrieval', 'accept', 'runtime')


def node_params_file(cfg: HotflocConfig, map_path: str, weights: str | None,
                     directory: Path) -> Path:
    """A ROS parameters file for the replay node (only the sections the node tunes)."""
    cfg = set_dotted(cfg, 'node.map_path', str(map_path))
    cfg = set_dotted(cfg, 'node.weights', str(weights or ''))
    cfg = set_dotted(cfg, 'node.reliability', 'reliable')
    cfg = set_dotted(cfg, 'node.publish_rate_limit', 0.0)
    cfg = set_dotted(cfg, 'node.input_mode', 'submap')
    params = config_as_yaml_params(cfg, NODE_NAME)[NODE_NAME]['ros__parameters']
    keep = {k: v for k, v in params.items()
            if k in NODE_SECTIONS or k in vars(cfg.node)}
    keep['use_sim_time'] = True
    path = directory / 'replay_params.yaml'
    path.write_text(yaml.safe_dump({NODE_NAME: {'ros__parameters': keep}}, sort_keys=False))
    return path


class _Collector:
    """Subscriptions of the replay side (pose + diagnostics), keyed by stamp."""

    def __init__(self, node, node_name: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        from hotfloc_ros.conversions import pose_to_matrix, stamp_to_ns

        self._to_T, self._to_ns = pose_to_matrix, stamp_to_ns
        self.cond = threading.Condition()
        self.poses: dict[int, np.ndarray] = {}
        self.reports: dict[int, dict[str, str]] = {}
        self.node_ok = False
        self.node_error = ''  # heartbeat ERROR other than 'loading' (map / weights failed)
        pose_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(PoseWithCovarianceStamped, f'/{node_name}/pose', self._on_pose,
                                 pose_qos)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 100)
        self._hw = f'/{node_name}'

    def _on_pose(self, msg) -> None:
        with self.cond:
            self.poses[self._to_ns(msg.header.stamp)] = self._to_T(msg.pose.pose)
            self.cond.notify_all()

    def _on_diag(self, msg) -> None:
        from hotfloc_ros.diagnostics import read_status

        with self.cond:
            for s in msg.status:
                if s.hardware_id != self._hw:
                    continue
                r = read_status(s)
                self.node_ok = self.node_ok or r.ok
                self.node_error = r.error or self.node_error
                if r.stamp_ns is not None:
                    self.reports[r.stamp_ns] = {**r.values, '_level': str(r.level)}
            self.cond.notify_all()

    def wait(self, predicate, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout_s)


def _node_command(executable: str | None, params_file: Path) -> list[str]:
    base = [executable] if executable else [sys.executable, '-m', 'hotfloc_ros.localiser_node']
    return base + ['--ros-args', '-r', f'__node:={NODE_NAME}', '--params-file',
                   str(params_file)]


def replay_via_ros(queries: str | Path, map_path: str | Path, weights: str | Path | None = None,
                   config: HotflocConfig | None = None, reranker: str | None = None,
                   cloud_topic: str | None = None, gt_topic: str | None = None,
                   rate: float = 0.0, timeout_s: float = 120.0, limit: int | None = None,
                   executable: str | None = None, domain_id: int | None = None,
                   progress: bool = True) -> list[tuple[int, np.ndarray | None, list[int]]]:
    """Replay ``queries`` (bag or folder dataset) through a live node; returns, in query order,
    ``(stamp_ns, T_map_query (4, 4) float64 or None, ranked map indices)``.

    timeout_s bounds the node start-up and each query's answer; a query the node never answers
    gives ``(stamp, None, [])``. ``executable`` defaults to
    ``python -m hotfloc_ros.localiser_node``.
    """
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2
    from tqdm import tqdm

    from hotfloc_core.io import open_source
    from hotfloc_ros.conversions import ns_to_stamp, points_to_pointcloud2

    cfg = config if config is not None else HotflocConfig()
    if reranker:
        cfg = set_dotted(cfg, 'reranker', reranker)
    source = open_source(queries, cloud_topic, gt_topic, cfg.build.max_pose_gap_s)
    domain = domain_id if domain_id is not None else random.SystemRandom().randrange(102, 200)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    results: list[tuple[int, np.ndarray | None, list[int]]] = []
    with tempfile.TemporaryDirectory(prefix='hotfloc_replay_') as tmp:
        params = node_params_file(cfg, str(map_path), str(weights) if weights else None,
                                  Path(tmp))
        log_file = open(Path(tmp) / 'node.log', 'w')
        proc = subprocess.Popen(_node_command(executable, params), env=env, stdout=log_file,
                                stderr=subprocess.STDOUT)
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain)
        node = rclpy.create_node('hotfloc_replayer', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spin = threading.Thread(target=_spin, args=(executor, context), daemon=True)
        spin.start()
        try:
            col = _Collector(node, NODE_NAME)
            reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
            topic = cfg.node.cloud_topic
            cloud_pub = node.create_publisher(PointCloud2, '/' + topic.lstrip('/'), reliable)
            clock_pub = node.create_publisher(Clock, '/clock', 10)
            odom = _bag_odometry(cfg, queries, source)
            odom_pub = None if odom is None else node.create_publisher(
                Odometry, '/' + cfg.node.odom_topic.lstrip('/'), QoSProfile(
                    depth=200, reliability=ReliabilityPolicy.RELIABLE))
            odom_sent = 0
            if not col.wait(lambda: col.node_ok or col.node_error or proc.poll() is not None,
                            timeout_s):
                raise HotflocError(f'localiser node did not load the map in {timeout_s} s; '
                                   f'log: {_tail(Path(tmp) / "node.log")}')
            if col.node_error and not col.node_ok:
                raise HotflocError(f'localiser node: {col.node_error}')
            if proc.poll() is not None:
                raise HotflocError(f'localiser node exited ({proc.returncode}): '
                                   f'{_tail(Path(tmp) / "node.log")}')
            _wait_matched(cloud_pub, timeout_s)
            if odom_pub is not None:
                _wait_matched(odom_pub, timeout_s)
            total = len(source) if limit is None else min(limit, len(source))
            last_stamp, last_wall = None, 0.0
            for n, (submap, _T_gt) in enumerate(tqdm(source, total=total, disable=not progress,
                                                     desc='via-ros', unit='query')):
                if limit is not None and n >= limit:
                    break
                stamp = int(submap.stamp_ns)
                if rate > 0 and last_stamp is not None:
                    wait = (stamp - last_stamp) / 1e9 / rate - (time.monotonic() - last_wall)
                    if wait > 0:
                        time.sleep(wait)
                last_stamp, last_wall = stamp, time.monotonic()
                clock_pub.publish(Clock(clock=ns_to_stamp(stamp)))
                if odom_pub is not None:
                    odom_sent = _publish_odometry(odom_pub, odom, odom_sent, stamp)
                cloud_pub.publish(points_to_pointcloud2(submap.points, stamp, submap.frame_id))
                answered = col.wait(lambda s=stamp: s in col.reports, timeout_s)
                report = col.reports.get(stamp, {})
                if answered and report.get('accepted') == 'True':
                    col.wait(lambda s=stamp: s in col.poses, 5.0)
                T = col.poses.get(stamp)
                ranked = [int(v) for v in report.get('candidate_ids', '').split(',') if v]
                results.append((stamp, T, ranked))
                if not answered:
                    log.warning('query %d ns: no answer from the node in %.0f s', stamp,
                                timeout_s)
        finally:
            node.destroy_node()
            rclpy.try_shutdown(context=context)
            spin.join(timeout=5.0)
            stop_process(proc)
            log_file.close()
    return results


def _bag_odometry(cfg: HotflocConfig, queries, source):
    """(stamps, T_odom_body) of the query bag's odometry for the node's gate, or None (gate
    off, no odometry topic, folder dataset): what `hotfloc evaluate` gates with in process."""
    if not cfg.accept.odometry.enabled:
        return None
    from hotfloc_core.odometry_gate import read_bag_odometry

    odo = read_bag_odometry(queries, exclude=(str(source.pose_topic),))
    return None if odo is None else odo.track.samples()


def _publish_odometry(pub, odom, start: int, stamp_ns: int) -> int:
    """Publish odometry samples from index ``start`` up to the first one at or after
    ``stamp_ns`` (the node interpolates at the submap stamp); returns the next index."""
    from hotfloc_ros.conversions import matrix_to_odometry

    stamps, poses = odom
    i = start
    while i < len(stamps):
        pub.publish(matrix_to_odometry(poses[i], int(stamps[i])))
        i += 1
        if stamps[i - 1] >= stamp_ns:
            break
    return i


def _spin(executor, context) -> None:
    while context.ok():
        try:
            executor.spin_once(timeout_sec=0.05)
        except Exception:  # context shut down while spinning
            return


def _wait_matched(publisher, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while publisher.get_subscription_count() == 0 and time.monotonic() < end:
        time.sleep(0.05)
    if publisher.get_subscription_count() == 0:
        raise HotflocError(f'no localiser subscribed to {publisher.topic_name} in {timeout_s} s')


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGINT ``proc`` (a node shuts down cleanly), SIGKILL it after ``timeout_s``."""
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _tail(path: Path, n: int = 1500) -> str:
    try:
        return path.read_text(errors='replace')[-n:]
    except OSError:
        return '(no log)'
