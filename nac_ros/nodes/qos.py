"""rclpy QoS profiles for the QoS kinds of ``nac_ros/bags/topics.py`` and their rosbag2 form."""
from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from nac_ros.bags.topics import TopicSpec


def profile(spec: TopicSpec) -> QoSProfile:
    """The profile publishers of ``spec`` use (subscribers use the same; it is compatible)."""
    if spec.qos == "sensor_data":
        return QoSProfile(
            history=qos_profile_sensor_data.history,
            depth=spec.depth,
            reliability=qos_profile_sensor_data.reliability,
            durability=qos_profile_sensor_data.durability,
        )
    durability = DurabilityPolicy.TRANSIENT_LOCAL if spec.qos == "latched" else DurabilityPolicy.VOLATILE
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


def _qos_time(duration) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    # rmw reports "unspecified/infinite" as huge values; rosbag2 writes them as 0.
    if sec >= 2**31 - 1:
        sec, nsec = 0, 0
    return QosTime(sec, nsec)


def to_rosbag_qos(qos: QoSProfile) -> Qos:
    """A publisher's offered QoS as rosbags writes it into ``metadata.yaml`` / MCAP metadata."""
    return Qos(
        history=QosHistory(int(qos.history)),
        depth=int(qos.depth),
        reliability=QosReliability(int(qos.reliability)),
        durability=QosDurability(int(qos.durability)),
        deadline=_qos_time(qos.deadline),
        lifespan=_qos_time(qos.lifespan),
        liveliness=QosLiveliness(int(qos.liveliness)),
        liveliness_lease_duration=_qos_time(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def subscription_profile(offered: list[QoSProfile], depth: int) -> QoSProfile:
    """A subscription compatible with every offered publisher profile (as ``ros2 bag record`` does):
    reliable only if all publishers are reliable, transient-local only if all are."""
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )
