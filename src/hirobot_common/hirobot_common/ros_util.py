"""Small rclpy helpers every hirobot node uses: type lookup, crash-proof subscriptions, main()."""

from __future__ import annotations

import contextlib
import importlib
import time
from typing import Callable, Type

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message


def normalize_type_name(type_name: str) -> str:
    """'std_msgs/String' or 'std_msgs/msg/String' -> 'std_msgs/msg/String'."""
    parts = type_name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS interface type name: {type_name!r} (expected pkg/msg/Type)")
    return "/".join(parts)


def message_class(type_name: str) -> Type:
    """Import the Python class of a ROS message or service type by name."""
    pkg, kind, name = normalize_type_name(type_name).split("/")
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise LookupError(
            f"message type {type_name!r} is not available here: is package {pkg!r} built and sourced?"
        ) from None


def declare_string_list(node: Node, name: str) -> list[str]:
    """Declare a string-array parameter that may be left unset (YAML cannot type an empty list) and
    return its value, [] when unset."""
    from rclpy.exceptions import ParameterUninitializedException
    from rclpy.parameter import Parameter

    node.declare_parameter(name, Parameter.Type.STRING_ARRAY)
    try:
        return [v for v in node.get_parameter(name).value or [] if v]
    except ParameterUninitializedException:
        return []


class Throttle:
    """Lets one log line per key through every ``period`` seconds, so a flood of bad input cannot
    flood the log while different problems are still each reported."""

    def __init__(self, period: float = 2.0):
        self.period = period
        self._last: dict[str, float] = {}

    def ready(self, key: str = "") -> bool:
        now = time.monotonic()
        if now - self._last.get(key, -float("inf")) >= self.period:
            self._last[key] = now
            return True
        return False


def gripper_holding(names, efforts) -> bool | None:
    """Whether a gripper holds something, from a JointState's names and efforts (the robot bridge reports
    each gripper's grip as its effort, 1 while it holds an object); None where the driver reports no
    gripper efforts (then nothing is decided by it)."""
    grips = [float(e) for n, e in zip(names, efforts) if str(n).endswith("gripper")]
    if not grips or len(efforts) != len(names) or not all(e == e for e in grips):  # e == e: not NaN
        return None
    return max(grips) > 0.5


def safe_subscription(node: Node, msg_class: Type, topic: str, callback: Callable, qos: QoSProfile | int,
                      on_malformed: Callable | None = None):
    """Subscribe so that no single message can kill the node.

    rclpy deserializes inside the executor, where a bad message (say a std_msgs/String that is not
    UTF-8) raises out of ``spin`` and ends the process. We take the raw bytes, deserialize ourselves,
    and log and drop what fails (``on_malformed(exc)`` is told, e.g. to ask the user again), as well
    as anything the callback itself raises.
    """
    throttle = Throttle()

    def on_raw(data: bytes):
        try:
            msg = deserialize_message(data, msg_class)
        except Exception as exc:  # noqa: BLE001 - any decoding failure means: drop this message
            if throttle.ready():
                node.get_logger().error(f"dropped a malformed message on {topic} ({len(data)} bytes): {exc}")
            if on_malformed is not None:
                on_malformed(exc)
            return
        try:
            callback(msg)
        except Exception as exc:  # noqa: BLE001 - the node outlives one bad message
            if throttle.ready():
                node.get_logger().error(f"error handling a message on {topic}: {type(exc).__name__}: {exc}")

    return node.create_subscription(msg_class, topic, on_raw, qos, raw=True)


@contextlib.contextmanager
def ros_context(args=None):
    """rclpy.init() ... rclpy.shutdown() as a context manager (Jazzy's init() does not return one)."""
    rclpy.init(args=args)
    try:
        yield
    finally:
        if rclpy.ok():
            rclpy.shutdown()


def spin_node(node_factory: Callable[[], Node], args=None) -> int:
    """The body of every node's main(): init, spin until Ctrl-C or shutdown, clean up."""
    with ros_context(args):
        try:
            node = node_factory()
        except (ValueError, LookupError, FileNotFoundError) as exc:  # bad parameters or files (checkpoints): say why
            print(f"[error] {exc}", flush=True)
            return 2
        try:
            rclpy.spin(node)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            if rclpy.ok():
                raise
            # Ctrl-C shut the context down under a running callback, whose publish then failed: a clean stop
        finally:
            close = getattr(node, "close", None)
            if close:
                close()
            node.destroy_node()
    return 0
