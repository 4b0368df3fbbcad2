"""QoS profiles as rosbag2 v9 stores them (YAML maps with lower-case policy names)."""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

INFINITE = {"sec": 9223372036, "nsec": 854775807}  # how rosbag2 writes an infinite duration


def _duration(d) -> dict:
    ns = d.nanoseconds if hasattr(d, "nanoseconds") else int(d)
    if ns <= 0 or ns >= 9223372036854775807:
        return dict(INFINITE)
    return {"sec": ns // 10**9, "nsec": ns % 10**9}


def qos_to_dict(qos: QoSProfile) -> dict:
    """One QoS profile (publisher's, as discovered) in rosbag2's metadata form."""
    return {
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": _duration(qos.deadline),
        "lifespan": _duration(qos.lifespan),
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": _duration(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def _policy(enum, value, default):
    if isinstance(value, int):
        try:
            return enum(value)
        except ValueError:
            return default
    return enum.__members__.get(str(value).upper(), default)


def _seconds(d: dict | None) -> Duration:
    if not d or (d.get("sec"), d.get("nsec")) == (INFINITE["sec"], INFINITE["nsec"]):
        return Duration()  # rclpy: 0 means "use the default" = infinite
    return Duration(seconds=int(d.get("sec", 0)), nanoseconds=int(d.get("nsec", 0)))


def qos_from_dict(d: dict, depth: int | None = None) -> QoSProfile:
    """A QoS profile to play back with, from one stored profile (v8 ints or v9 names)."""
    reliability = _policy(ReliabilityPolicy, d.get("reliability"), ReliabilityPolicy.RELIABLE)
    durability = _policy(DurabilityPolicy, d.get("durability"), DurabilityPolicy.VOLATILE)
    if reliability not in (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT):
        reliability = ReliabilityPolicy.RELIABLE
    if durability not in (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL):
        durability = DurabilityPolicy.VOLATILE
    stored_depth = int(d.get("depth") or 0)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth if depth is not None else max(stored_depth, 10),
        reliability=reliability,
        durability=durability,
        deadline=_seconds(d.get("deadline")),
        lifespan=_seconds(d.get("lifespan")),
        liveliness=_policy(LivelinessPolicy, d.get("liveliness"), LivelinessPolicy.AUTOMATIC)
        if d.get("liveliness") not in (None, "unknown", 4) else LivelinessPolicy.AUTOMATIC,
    )


def recording_qos(offered: list[QoSProfile], depth: int = 1000) -> QoSProfile:
    """The subscription QoS that matches every offered publisher QoS, as rosbag2 adapts it.

    Reliable only if every publisher is reliable (a reliable reader does not match a best-effort
    writer); transient-local only if every publisher is, so latched data is not missed. A deep queue
    so bursts (camera frames) are not dropped while the writer is busy.
    """
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )
