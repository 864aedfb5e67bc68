"""Helpers for tests that talk to a real localiser process over DDS (no mocks).

``NodeProcess`` starts an executable (the colcon-installed ``localiser`` or the console script)
in its own ROS domain; ``Probe`` is an rclpy node in the test process with publishers,
subscriptions and service / parameter clients, spun in a background executor thread.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import threading
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger


def unique_domain_id() -> int:
    """A ROS_DOMAIN_ID in [102, 200) picked per test run (other suites use lower ids)."""
    return 102 + (os.getpid() * 7 + random.SystemRandom().randrange(1000)) % 98


def ros_env(domain_id: int, base: dict | None = None) -> dict:
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['OMP_NUM_THREADS'] = '1'
    env['PYTHONUNBUFFERED'] = '1'
    return env


class NodeProcess:
    """A node executable running in a subprocess; logs go to ``log_path``."""

    def __init__(self, cmd: list[str], env: dict, log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, 'w')
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors='replace')

    def stop(self, timeout: float = 10.0) -> int:
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def _param_value(value) -> ParameterValue:
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))


class Probe:
    """Test-side rclpy node: publishes clouds, records pose / candidates / diagnostics."""

    def __init__(self, domain_id: int, node_name: str = 'localiser', cloud_topic: str = 'cloud'):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('hotfloc_probe', context=self.context)
        self.lock = threading.Lock()
        self.poses: list[tuple[float, PoseWithCovarianceStamped]] = []
        self.candidates: list[PoseArray] = []
        self.diagnostics: list[DiagnosticArray] = []
        pose_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        n = f'/{node_name}'
        self.node.create_subscription(PoseWithCovarianceStamped, f'{n}/pose',
                                      self._record(self.poses, stamp=True), pose_qos)
        self.node.create_subscription(PoseArray, f'{n}/candidates',
                                      self._record(self.candidates), 10)
        self.node.create_subscription(DiagnosticArray, '/diagnostics',
                                      self._record(self.diagnostics), 50)
        self.cloud_pub = self.node.create_publisher(
            PointCloud2, cloud_topic, QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.reload = self.node.create_client(Trigger, f'{n}/reload_map')
        self.relocalise = self.node.create_client(Trigger, f'{n}/relocalise')
        self.set_params = self.node.create_client(SetParameters, f'{n}/set_parameters')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # context shut down while spinning
                return

    def _record(self, store: list, stamp: bool = False):
        def cb(msg):
            with self.lock:
                store.append((time.monotonic(), msg) if stamp else msg)
        return cb

    def statuses(self, name_part: str = 'localisation') -> list:
        with self.lock:
            return [s for arr in self.diagnostics for s in arr.status if name_part in s.name]

    def wait_for(self, predicate, timeout: float, poll: float = 0.05) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(poll)
        return bool(predicate())

    def call(self, client, request, timeout: float = 60.0, attempt_s: float = 15.0):
        """Call a service; re-sends the (idempotent) request if a reply is lost in discovery."""
        end = time.monotonic() + timeout
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {client.srv_name} not available')
        while time.monotonic() < end:
            future = client.call_async(request)
            attempt_end = min(end, time.monotonic() + attempt_s)
            while not future.done() and time.monotonic() < attempt_end:
                time.sleep(0.02)
            if future.done():
                return future.result()
            client.remove_pending_request(future)
        raise TimeoutError(f'service {client.srv_name} did not answer in {timeout} s')

    def trigger(self, client, timeout: float = 60.0):
        return self.call(client, Trigger.Request(), timeout)

    def set_parameter(self, name: str, value, timeout: float = 30.0):
        """-> rcl_interfaces/SetParametersResult of one parameter."""
        req = SetParameters.Request(parameters=[Parameter(name=name, value=_param_value(value))])
        return self.call(self.set_params, req, timeout).results[0]

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=5.0)
