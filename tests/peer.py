"""A ROS peer process for tests and benchmarks: publishes known messages or logs what it receives.

  python peer.py publish --topics chatter,camera,chunk --count 50 --rate 20 [--best-effort-camera]
  python peer.py listen --topic /test/chatter --type std_msgs/msg/String --out received.jsonl

Published messages are a pure function of (topic, index), see ``make_message``, so a test can
compare what a bag or a subscriber got with what must have been sent.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import struct
import sys
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from hirobot_common.ros_util import message_class, ros_context
from hirobot_msgs.msg import ActionChunk
from sensor_msgs.msg import Image
from std_msgs.msg import String

TOPICS = {
    "chatter": ("/test/chatter", "std_msgs/msg/String"),
    "camera": ("/test/camera", "sensor_msgs/msg/Image"),
    "chunk": ("/test/chunk", "hirobot_msgs/msg/ActionChunk"),
}
IMAGE_SIZE = 224


def make_message(kind: str, i: int):
    if kind == "chatter":
        return String(data=f"message {i}")
    if kind == "camera":
        msg = Image(height=IMAGE_SIZE, width=IMAGE_SIZE, encoding="rgb8", step=IMAGE_SIZE * 3)
        msg.header.frame_id = f"frame {i}"
        msg.data = np.full(IMAGE_SIZE * IMAGE_SIZE * 3, i % 256, dtype=np.uint8).tobytes()
        return msg
    if kind == "chunk":
        h, d = 50, 7
        return ActionChunk(horizon=h, action_dim=d, control_period=0.02, command_seq=i,
                           command=f"pick up the cup {i}",
                           data=(np.arange(h * d, dtype=np.float32) + i).tolist())
    raise ValueError(kind)


def _feed(h, value) -> None:
    if hasattr(value, "get_fields_and_field_types"):
        for name, field_type in value.get_fields_and_field_types().items():
            h.update(name.encode())
            if field_type == "float":  # a float32 field holds a double until it has been serialized
                h.update(struct.pack("<f", getattr(value, name)))
            else:
                _feed(h, getattr(value, name))
    elif isinstance(value, (bytes, bytearray, np.ndarray)) or type(value).__name__ == "array":
        h.update(np.asarray(value).tobytes() if not isinstance(value, (bytes, bytearray)) else bytes(value))
    elif isinstance(value, (list, tuple)):
        for item in value:
            _feed(h, item)
    else:
        h.update(repr(value).encode())


def digest(msg) -> str:
    """A hash of a message's field values. Serialized bytes will not do: CDR alignment padding is
    not initialized by rclpy, so the same message serializes to different bytes."""
    h = hashlib.sha256()
    _feed(h, msg)
    return h.hexdigest()


def digest_cdr(data: bytes, type_name: str) -> str:
    return digest(deserialize_message(bytes(data), message_class(type_name)))


def publish(args) -> int:
    kinds = args.topics.split(",")
    with ros_context():
        node = rclpy.create_node("test_publisher")
        pubs = {}
        for k in kinds:
            topic, type_name = TOPICS[k]
            qos = QoSProfile(depth=100)
            if k == "camera" and args.best_effort_camera:
                qos.reliability = ReliabilityPolicy.BEST_EFFORT
            pubs[k] = node.create_publisher(message_class(type_name), topic, qos)
        # wait for the expected number of subscribers on every topic, so nothing is lost to discovery
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline and any(p.get_subscription_count() < args.subscribers for p in pubs.values()):
            rclpy.spin_once(node, timeout_sec=0.01)
        print("READY", flush=True)
        t0 = time.perf_counter()
        for i in range(args.count):
            for k in kinds:
                pubs[k].publish(make_message(k, i))
            print(f"SENT {i} {time.time_ns()}", flush=True)
            delay = t0 + (i + 1) / args.rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        for p in pubs.values():
            p.wait_for_all_acked(rclpy.duration.Duration(seconds=3))
        node.destroy_node()
    return 0


def cdr_string(payload: bytes) -> bytes:
    """A std_msgs/String in CDR whose bytes are ``payload`` as is (valid UTF-8 or not)."""
    body = payload + b"\x00"
    return b"\x00\x01\x00\x00" + len(body).to_bytes(4, "little") + body


def publish_raw(args) -> int:
    """Publish hand-made CDR payloads (possibly malformed) on a std_msgs/String topic."""
    with ros_context():
        node = rclpy.create_node("test_raw_publisher")
        pub = node.create_publisher(String, args.topic, 10)
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline and pub.get_subscription_count() < args.subscribers:
            rclpy.spin_once(node, timeout_sec=0.01)
        time.sleep(0.3)
        for item in args.payloads:
            if item.startswith("repeat:"):  # repeat:<count>:<char>
                _, count, char = item.split(":", 2)
                data = cdr_string(char.encode() * int(count))
            elif item.startswith("rawhex:"):  # a whole CDR buffer, not just the string bytes
                data = bytes.fromhex(item[len("rawhex:"):])
            else:
                data = cdr_string(bytes.fromhex(item))
            pub.publish(data)
            time.sleep(0.05)
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=3))
        node.destroy_node()
    return 0


def command(args) -> int:
    """Publish one hirobot_msgs/Command (what the high level sends)."""
    from hirobot_msgs.msg import Command

    with ros_context():
        node = rclpy.create_node("test_high_level")
        pub = node.create_publisher(Command, "/hirobot/command", 10)
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline and pub.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.01)
        pub.publish(Command(seq=args.seq, skill=args.skill))
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=3))
        node.destroy_node()
    return 0


def joint_state(args) -> int:
    """Publish sensor_msgs/JointState with the given positions ('nan' allowed) at 50 Hz."""
    from sensor_msgs.msg import JointState

    with ros_context():
        node = rclpy.create_node("test_joint_states")
        pub = node.create_publisher(JointState, "/hirobot/joint_states", 10)
        positions = [float(v) for v in args.positions.split(",")]
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            pub.publish(JointState(position=positions))
            time.sleep(0.02)
        node.destroy_node()
    return 0


def utterance(args) -> int:
    """Publish hirobot_msgs/Utterance messages (what the high level says), ``--pause`` s apart."""
    from hirobot_msgs.msg import Utterance

    with ros_context():
        node = rclpy.create_node("test_speaker")
        pub = node.create_publisher(Utterance, "/hirobot/utterance", 10)
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline and pub.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.01)
        time.sleep(0.3)
        for i, text in enumerate(args.texts):
            pub.publish(Utterance(text=text, command_seq=i + 1))
            time.sleep(args.pause)
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=3))
        node.destroy_node()
    return 0


def publish_audio(args) -> int:
    """Publish WAV files (16 kHz mono) as 0.1 s hirobot_msgs/AudioChunk blocks, ``--gap`` s of quiet
    between them, ``--speed`` times faster than real time; logs when each file ended to --log."""
    import wave

    from hirobot_msgs.msg import AudioChunk

    with ros_context():
        node = rclpy.create_node("test_audio")
        pub = node.create_publisher(AudioChunk, "/hirobot/audio/in", 100)
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline and pub.get_subscription_count() < 1:
            rclpy.spin_once(node, timeout_sec=0.01)
        time.sleep(0.5)
        log = open(args.log, "w", buffering=1) if args.log else None
        rng = np.random.default_rng(0)
        for path in args.wavs:
            with wave.open(path) as w:
                rate = w.getframerate()
                x = np.frombuffer(w.readframes(w.getnframes()), np.int16)
            quiet = (rng.normal(0, args.floor, int(rate * args.gap))).astype(np.int16)
            x = np.concatenate([x, quiet])
            block = rate // 10
            for i in range(0, len(x), block):
                pub.publish(AudioChunk(sample_rate=rate, channels=1, samples=x[i:i + block].tolist()))
                time.sleep(0.1 / args.speed)
            if log:
                log.write(json.dumps({"wav": path, "t": time.time_ns()}) + "\n")
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
        node.destroy_node()
    return 0


def busy_node(args) -> int:
    """spin_node() on a node whose timer spends nearly all its time publishing, as the low level's
    inference does, so a Ctrl-C lands in the middle of a callback."""
    from rclpy.node import Node
    from std_msgs.msg import String

    from hirobot_common.ros_util import spin_node

    class Busy(Node):
        def __init__(self):
            super().__init__("test_busy")
            self.pub = self.create_publisher(String, "/test/busy", 10)
            self.create_timer(0.01, self.burst)
            print("READY", flush=True)

        def burst(self) -> None:
            end = time.monotonic() + 0.05
            while time.monotonic() < end:
                self.pub.publish(String(data="x" * 1000))

    return spin_node(Busy)


def listen(args) -> int:
    with ros_context():
        node = rclpy.create_node("test_listener")
        cls = message_class(args.type)
        out = open(args.out, "w", buffering=1)

        def on_raw(data: bytes):
            t = time.time_ns()
            msg = deserialize_message(bytes(data), cls)
            row = {"t": t, "sha": digest(msg), "n": len(data)}
            if args.type == "hirobot_msgs/msg/Command":
                row.update(skill=msg.skill, trigger=msg.trigger, seq=msg.seq, user_text=msg.user_text,
                           utterance=msg.utterance)
            elif args.type == "std_msgs/msg/String":
                row.update(text=msg.data)
            elif args.type == "hirobot_msgs/msg/Utterance":
                row.update(text=msg.text, command_seq=msg.command_seq)
            elif args.type == "hirobot_msgs/msg/ActionChunk":
                row.update(horizon=msg.horizon, action_dim=msg.action_dim, size=len(msg.data), command=msg.command,
                           finite=bool(np.isfinite(np.asarray(msg.data)).all()), data=list(msg.data),
                           stamp=msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
            out.write(json.dumps(row) + "\n")
        qos = QoSProfile(depth=1000)
        if args.best_effort:
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        node.create_subscription(cls, args.topic, on_raw, qos, raw=True)
        # a publisher that is already up: wait until discovery has matched it, or its next message is lost
        deadline = time.monotonic() + 20
        while node.count_publishers(args.topic) < args.publishers and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        print("READY", flush=True)
        try:
            rclpy.spin(node)
        except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
            pass
        out.close()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="mode", required=True)
    p = sub.add_parser("publish")
    p.add_argument("--topics", default="chatter")
    p.add_argument("--count", type=int, default=10)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--subscribers", type=int, default=1, help="wait for this many subscribers per topic")
    p.add_argument("--wait", type=float, default=10.0)
    p.add_argument("--best-effort-camera", action="store_true")
    p.set_defaults(func=publish)
    p = sub.add_parser("publish-raw")
    p.add_argument("--topic", required=True)
    p.add_argument("--wait", type=float, default=10.0)
    p.add_argument("payloads", nargs="+", help="hex of the string bytes | repeat:N:c | rawhex:<whole CDR>")
    p.add_argument("--subscribers", type=int, default=1)
    p.set_defaults(func=publish_raw)
    p = sub.add_parser("command")
    p.add_argument("--skill", required=True)
    p.add_argument("--seq", type=int, default=1)
    p.add_argument("--wait", type=float, default=10.0)
    p.set_defaults(func=command)
    p = sub.add_parser("utterance")
    p.add_argument("texts", nargs="+")
    p.add_argument("--pause", type=float, default=0.5)
    p.add_argument("--wait", type=float, default=10.0)
    p.set_defaults(func=utterance)
    p = sub.add_parser("publish-audio")
    p.add_argument("wavs", nargs="+")
    p.add_argument("--gap", type=float, default=0.8)
    p.add_argument("--floor", type=float, default=30.0, help="std of the quiet between files (int16 units)")
    p.add_argument("--speed", type=float, default=4.0)
    p.add_argument("--wait", type=float, default=10.0)
    p.add_argument("--log")
    p.set_defaults(func=publish_audio)
    p = sub.add_parser("joint-state")
    p.add_argument("--positions", required=True, help="comma-separated, e.g. 0,0,nan")
    p.add_argument("--seconds", type=float, default=5.0)
    p.set_defaults(func=joint_state)
    p = sub.add_parser("busy-node")
    p.set_defaults(func=busy_node)
    p = sub.add_parser("listen")
    p.add_argument("--topic", required=True)
    p.add_argument("--type", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--best-effort", action="store_true")
    p.add_argument("--publishers", type=int, default=0, help="wait for this many publishers before READY")
    p.set_defaults(func=listen)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
