"""Shared by bench/node.py and bench/soak.py: a seeded test map, the node process, a listener
and the load loop (publish submaps at a fixed rate, record latency, drops and node RSS)."""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml
from _speed_probe import probe_text

from hotfloc_ros.replay_ros import stop_process


def add_load_arguments(p: argparse.ArgumentParser, duration_s: float) -> None:
    p.add_argument('--duration', type=float, default=duration_s, help='seconds of load')
    p.add_argument('--rate', type=float, default=20.0, help='submaps published per second')
    p.add_argument('--map', default=None, help='map database (default: build a tiny sim map)')
    p.add_argument('--weights', default=None, help='weights of --map (default: seeded init)')
    p.add_argument('--queries', default=None, help='bag/folder of submaps to publish '
                   '(default: the sim submaps the map was built from)')
    p.add_argument('--odom', default='auto', choices=('auto', 'none'),
                   help="auto: publish the query bag's odometry (nav_msgs/Odometry on /odom, "
                        'stamped like each submap, as a robot does; the node gates with it and '
                        'accepts odometry-confirmed near misses early); none: submaps only')
    p.add_argument('--reranker', default='msgv', choices=('msgv', 'sgv', 'none'))
    p.add_argument('--max-points', type=int, default=None,
                   help='preprocess.max_points for the node (default: config default)')
    p.add_argument('--reliability', default='auto', choices=('auto', 'best_effort', 'reliable'),
                   help="the node's cloud subscription QoS (node.reliability); the bench "
                        'publishes reliably')
    p.add_argument('--param', nargs='*', default=[], metavar='NAME=VALUE',
                   help='further node parameters (YAML values), e.g. pipelined=false')
    p.add_argument('--json', default=None, help='write the figures as JSON here')


@dataclass
class LoadReport:
    duration_s: float
    rate_hz: float
    published: int
    received: int  # submaps the node's subscription got (published - received = lost by DDS)
    processed: int  # submaps the node finished (diagnostics with their stamp)
    poses: int  # accepted poses received
    output_rate_hz: float  # processed per second
    pose_rate_hz: float
    latency_pose_ms: dict[str, float]  # publish -> ~/pose, accepted submaps
    latency_report_ms: dict[str, float]  # publish -> diagnostics, every processed submap
    dropped_stale: int
    dropped_rate_limit: int
    errors: int
    rss_start_mb: float
    rss_end_mb: float
    rss_max_mb: float
    rss_growth_mb: float
    rss_slope_mb_per_min: float
    node_alive: bool
    stage_ms_p50: dict[str, float] = field(default_factory=dict)  # from the diagnostics
    load_avg_1min: float = field(default_factory=lambda: os.getloadavg()[0])
    speed_probe: str = field(default_factory=lambda: probe_text())
    cpu_count: int = field(default_factory=lambda: os.cpu_count() or 0)

    def text(self) -> str:
        lp, lr = self.latency_pose_ms, self.latency_report_ms
        return '\n'.join([
            f'load: {self.published} submaps at {self.rate_hz:g} Hz for {self.duration_s:.0f} s '
            f'({self.cpu_count} CPUs)',
            f'output rate: {self.output_rate_hz:.3f} Hz processed, {self.pose_rate_hz:.3f} Hz '
            f'poses ({self.processed} processed, {self.poses} poses)',
            f'latency publish->pose ms: p50 {lp.get("p50", float("nan")):.0f}  '
            f'p95 {lp.get("p95", float("nan")):.0f}  max {lp.get("max", float("nan")):.0f}',
            f'latency publish->diagnostics ms: p50 {lr.get("p50", float("nan")):.0f}  '
            f'p95 {lr.get("p95", float("nan")):.0f}',
            f'dropped: {self.dropped_stale} stale (latest-only), {self.dropped_rate_limit} '
            f'rate-limited, {self.published - self.received} lost in transport '
            f'(best effort); errors {self.errors}',
            'node stage ms p50: ' + '  '.join(f'{k} {v:.0f}' for k, v in
                                             self.stage_ms_p50.items()),
            f'1-min load average at the end: {self.load_avg_1min:.1f}; {self.speed_probe}',
            f'node RSS MB: start {self.rss_start_mb:.0f}  end {self.rss_end_mb:.0f}  max '
            f'{self.rss_max_mb:.0f}  growth {self.rss_growth_mb:+.1f}  slope '
            f'{self.rss_slope_mb_per_min:+.2f} MB/min; alive {self.node_alive}',
        ])


def percentiles(values_ms: list[float]) -> dict[str, float]:
    if not values_ms:
        return {}
    a = np.asarray(values_ms)
    return {'n': float(len(a)), 'p50': float(np.percentile(a, 50)),
            'p95': float(np.percentile(a, 95)), 'p99': float(np.percentile(a, 99)),
            'max': float(a.max()), 'mean': float(a.mean())}


def make_sim_map(out: Path, num_submaps: int = 8, seed: int = 3, max_points: int | None = None):
    """Tiny simulated session -> seeded weights + map built from the same submaps (with the
    node's preprocessing, so a query and its map entry are the same cloud)."""
    import torch

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.mapping import write_map_from_clouds
    from hotfloc_core.model.network import HOTFLoc, save_network
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.sim.generate import simulate

    cfg = HotflocConfig()
    if max_points:
        cfg.preprocess.max_points = int(max_points)
    session = simulate('tiny', seed=seed, num_sessions=1, num_submaps=num_submaps,
                       aerial=False).sessions[0]
    torch.manual_seed(seed)
    net = HOTFLoc.from_config(cfg.model).eval()
    weights = out / 'weights.safetensors'
    save_network(net, weights)
    write_map_from_clouds(out / 'map', net.encode, net.fingerprint(), net.level_dims,
                          Preprocessor.from_config(cfg.preprocess), session.submaps,
                          session.T_map_body, session.stamps_ns, 'bench')
    return weights, out / 'map', list(session.submaps)


def load_clouds(path: str, limit: int = 50, odometry: bool = False
                ) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
    """Up to ``limit`` submaps of a bag / folder, and with ``odometry`` the bag's odometry pose
    T_odom_body (4, 4) at each submap's stamp (None: no odometry topic, a folder dataset, or a
    submap outside the odometry)."""
    from hotfloc_core.io import open_source
    from hotfloc_core.odometry_gate import read_bag_odometry

    source = open_source(path)
    clouds, stamps = [], []
    for submap, _ in source:
        clouds.append(np.asarray(submap.points, np.float32))
        stamps.append(int(submap.stamp_ns))
        if len(clouds) >= limit:
            break
    odo = read_bag_odometry(path, exclude=(str(getattr(source, 'pose_topic', '')),)) \
        if odometry else None
    poses = None if odo is None else [odo.track.at(s) for s in stamps]
    if poses is not None and any(T is None for T in poses):
        poses = None
    return clouds, poses


class Listener:
    """Records pose and diagnostics arrival times (wall clock ns) keyed by submap stamp."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        from hotfloc_ros.conversions import stamp_to_ns

        self._ns = stamp_to_ns
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('hotfloc_bench', context=self.context)
        self.lock = threading.Lock()
        self.pose_at: dict[int, int] = {}
        self.report_at: dict[int, int] = {}
        self.counters: dict[str, str] = {}
        self.stage_ms: dict[str, list[float]] = {}
        self.node_ok = False
        self.node_error = ''  # heartbeat ERROR other than 'loading' (map / weights failed)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(PoseWithCovarianceStamped, '/localiser/pose',
                                      self._on_pose, qos)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 100)
        self.pub = self.node.create_publisher(
            PointCloud2, '/cloud', QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.odom_pub = self.node.create_publisher(Odometry, '/odom', 50)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                return

    def _on_pose(self, msg) -> None:
        with self.lock:
            self.pose_at[self._ns(msg.header.stamp)] = time.time_ns()

    def _on_diag(self, msg) -> None:
        from hotfloc_ros.diagnostics import read_status

        now = time.time_ns()
        with self.lock:
            for s in msg.status:
                r = read_status(s)
                self.node_ok = self.node_ok or r.ok
                self.node_error = r.error or self.node_error
                if r.stamp_ns is not None:
                    self.report_at.setdefault(r.stamp_ns, now)
                    for key, value in r.values.items():
                        if key.endswith('_ms'):
                            self.stage_ms.setdefault(key[:-3], []).append(float(value))
                self.counters = r.values

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=5.0)


def run_load(args: argparse.Namespace, name: str) -> LoadReport:
    """Start a node, publish submaps at ``args.rate`` for ``args.duration`` s, measure."""
    import psutil

    from hotfloc_ros.conversions import matrix_to_odometry, points_to_pointcloud2

    tmp = Path(tempfile.mkdtemp(prefix=f'hotfloc_{name}_'))
    if args.map:
        weights, map_path = args.weights, Path(args.map)
        if not args.queries:
            raise SystemExit('--map needs --queries (the submaps to publish)')
        clouds, odom = load_clouds(args.queries, odometry=args.odom == 'auto')
    else:
        print('building a tiny simulated map ...', flush=True)
        weights, map_path, clouds = make_sim_map(tmp, max_points=args.max_points)
        odom = None
    print(f'odometry: {"the bag odometry at each submap" if odom else "none"}', flush=True)
    params = {'map_path': str(map_path), 'weights': str(weights or ''),
              'reranker': args.reranker, 'reliability': args.reliability}
    if args.max_points:
        params['preprocess.max_points'] = args.max_points
    for item in args.param:
        key, _, value = item.partition('=')
        params[key] = yaml.safe_load(value)
    params_file = tmp / 'params.yaml'
    params_file.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    domain = random.SystemRandom().randrange(102, 200)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    log = open(tmp / 'node.log', 'w')
    proc = subprocess.Popen([sys.executable, '-m', 'hotfloc_ros.localiser_node', '--ros-args',
                             '--params-file', str(params_file)], env=env, stdout=log,
                            stderr=subprocess.STDOUT)
    listener = Listener(domain)
    ps = psutil.Process(proc.pid)
    try:
        _wait(lambda: listener.node_ok or listener.node_error or proc.poll() is not None, 300,
              'map load')
        if proc.poll() is not None or not listener.node_ok:
            raise SystemExit(f'node did not load the map: {listener.node_error}\n'
                             f'{(tmp / "node.log").read_text()[-2000:]}')
        _wait(lambda: listener.pub.get_subscription_count() > 0, 60, 'subscription')
        # Warm-up: one submap end to end (first inference allocates), then the baseline RSS.
        warm = time.time_ns()
        listener.pub.publish(points_to_pointcloud2(clouds[0], warm, 'base_link'))
        _wait(lambda: warm in listener.report_at, 300, 'warm-up')
        time.sleep(0.5)
        with listener.lock:
            base_counters = dict(listener.counters)
        rss = [(time.monotonic(), ps.memory_info().rss / 2**20)]
        published: list[int] = []
        period = 1.0 / args.rate
        t0 = time.monotonic()
        next_t, next_rss = t0, t0 + 1.0
        print(f'publishing at {args.rate:g} Hz for {args.duration:g} s ...', flush=True)
        while time.monotonic() - t0 < args.duration and proc.poll() is None:
            stamp = time.time_ns()
            k = len(published) % len(clouds)
            if odom:        # before the cloud: the node interpolates odometry at its stamp
                listener.odom_pub.publish(matrix_to_odometry(odom[k], stamp))
            listener.pub.publish(points_to_pointcloud2(clouds[k], stamp, 'base_link'))
            published.append(stamp)
            next_t += period
            now = time.monotonic()
            if now >= next_rss:
                rss.append((now, ps.memory_info().rss / 2**20))
                next_rss += 1.0
            time.sleep(max(0.0, next_t - time.monotonic()))
        elapsed = time.monotonic() - t0
        time.sleep(min(30.0, max(2.0, 3 * _p50_report(listener, published))))
        alive = proc.poll() is None
        if alive:
            rss.append((time.monotonic(), ps.memory_info().rss / 2**20))
        with listener.lock:
            counters = dict(listener.counters)
            pose_lat = [(listener.pose_at[s] - s) / 1e6 for s in published
                        if s in listener.pose_at]
            rep_lat = [(listener.report_at[s] - s) / 1e6 for s in published
                       if s in listener.report_at]
            stages = {k: float(np.median(v)) for k, v in listener.stage_ms.items()}
    finally:
        listener.close()
        stop_process(proc, timeout_s=15.0)
        log.close()
    t = np.array([r[0] for r in rss])
    m = np.array([r[1] for r in rss])
    slope = float(np.polyfit((t - t[0]) / 60.0, m, 1)[0]) if len(rss) > 2 else 0.0

    def delta(key: str) -> int:
        return int(counters.get(key, 0)) - int(base_counters.get(key, 0))

    return LoadReport(
        duration_s=elapsed, rate_hz=args.rate, published=len(published),
        received=delta('received'), processed=len(rep_lat), poses=len(pose_lat),
        output_rate_hz=len(rep_lat) / elapsed,
        pose_rate_hz=len(pose_lat) / elapsed, latency_pose_ms=percentiles(pose_lat),
        latency_report_ms=percentiles(rep_lat), dropped_stale=delta('dropped_stale'),
        dropped_rate_limit=delta('dropped_rate_limit'), errors=delta('errors'),
        rss_start_mb=float(m[0]), rss_end_mb=float(m[-1]), rss_max_mb=float(m.max()),
        rss_growth_mb=float(m[-1] - m[0]), rss_slope_mb_per_min=slope, node_alive=alive,
        stage_ms_p50=stages)


def _p50_report(listener: Listener, published: list[int]) -> float:
    with listener.lock:
        lat = [(listener.report_at[s] - s) / 1e9 for s in published if s in listener.report_at]
    return float(np.median(lat)) if lat else 10.0


def _wait(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise SystemExit(f'timed out waiting for {what} ({timeout_s} s)')
        time.sleep(0.05)




def write_json(report: LoadReport, path: str | None, extra: dict | None = None) -> None:
    if path:
        Path(path).write_text(json.dumps({**asdict(report), **(extra or {})}, indent=2))
