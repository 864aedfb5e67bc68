"""QoS profiles of the localiser's topics (one place for the node and its scan input)."""

from __future__ import annotations

import collections
import threading

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

# ~/pose: reliable, transient local, depth 1 (as AMCL); other outputs reliable, depth 5.
POSE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                        reliability=ReliabilityPolicy.RELIABLE)


def cloud_qos(reliability: str) -> QoSProfile:
    """Sensor-data QoS (best effort, keep last 5) or the same depth, reliable."""
    if reliability == 'reliable':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                          reliability=ReliabilityPolicy.RELIABLE)
    return qos_profile_sensor_data


class DuplicateFilter:
    """Passes each cloud once when two subscriptions (best effort and reliable) deliver it:
    a message whose (stamp, frame, width, height) was among the last ``size`` passed is a
    duplicate. Thread-safe; ``duplicates`` counts what it dropped."""

    def __init__(self, size: int = 16) -> None:
        self._recent: collections.deque = collections.deque(maxlen=size)
        self._lock = threading.Lock()
        self.duplicates = 0

    def first(self, msg) -> bool:
        h = msg.header
        key = (int(h.stamp.sec), int(h.stamp.nanosec), h.frame_id, int(msg.width),
               int(msg.height))
        with self._lock:
            if key in self._recent:
                self.duplicates += 1
                return False
            self._recent.append(key)
            return True


def subscribe_clouds(node, msg_type, topic: str, callback, reliability: str,
                     callback_group=None) -> DuplicateFilter | None:
    """Subscribe ``callback`` to ``topic`` with the cloud QoS of ``reliability``.

    ``auto``: two subscriptions, best effort (matches every publisher) and reliable (matches
    reliable publishers, the rclpy default), each cloud passed on once (the returned
    DuplicateFilter counts the copies dropped). Large clouds need the reliable one: over
    best effort FastDDS delivered 6-9 of 50 clouds of 200k points (2.4 MB) at 10 Hz between
    two processes on one host, 50 of 50 reliably (docs/architecture.md "Where the code
    differs")."""
    if reliability != 'auto':
        node.create_subscription(msg_type, topic, callback, cloud_qos(reliability),
                                 callback_group=callback_group)
        return None
    dedupe = DuplicateFilter()

    def once(msg) -> None:
        if dedupe.first(msg):
            callback(msg)

    for mode in ('best_effort', 'reliable'):
        node.create_subscription(msg_type, topic, once, cloud_qos(mode),
                                 callback_group=callback_group)
    return dedupe
