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
import sys
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message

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


def digest(msg) -> str:
    return hashlib.sha256(serialize_message(msg)).hexdigest()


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


def listen(args) -> int:
    with ros_context():
        node = rclpy.create_node("test_listener")
        cls = message_class(args.type)
        out = open(args.out, "w", buffering=1)

        def on_raw(data: bytes):
            out.write(json.dumps({"t": time.time_ns(), "sha": hashlib.sha256(data).hexdigest(), "n": len(data)}) + "\n")
        qos = QoSProfile(depth=1000)
        if args.best_effort:
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        node.create_subscription(cls, args.topic, on_raw, qos, raw=True)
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
    p = sub.add_parser("listen")
    p.add_argument("--topic", required=True)
    p.add_argument("--type", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--best-effort", action="store_true")
    p.set_defaults(func=listen)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
