"""QoS profiles of the localiser's topics (one place for the node and its scan input)."""

from __future__ import annotations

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
