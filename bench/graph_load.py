"""Publish synthetic traffic shaped like the running hirobot graph, for benchmarks.

  python graph_load.py --seconds 10 [--max-images]    (prints one JSON line of what it sent)

Default: the graph's full rates: three 224x224 RGB cameras at 10 Hz (sensor-data QoS), joint states
at 50 Hz, 50x16 action chunks at 10 Hz, commands at 1 Hz. With --max-images: one camera topic
published as fast as possible (reliable), to find the recorder's ceiling.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState

from hirobot_common import topics
from hirobot_common.ros_util import ros_context
from hirobot_msgs.msg import ActionChunk, Command


def image(i: int) -> Image:
    msg = Image(height=224, width=224, encoding="rgb8", step=224 * 3)
    msg.data = np.random.default_rng(i).integers(0, 255, 224 * 224 * 3, dtype=np.uint8).tobytes()
    return msg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--max-images", action="store_true")
    ap.add_argument("--subscribers", type=int, default=1, help="wait for this many subscribers on every topic")
    args = ap.parse_args()
    with ros_context():
        node = rclpy.create_node("graph_load")
        frames = [image(i) for i in range(8)]  # pre-built: we measure the recorder, not numpy
        if args.max_images:
            streams = [(node.create_publisher(Image, topics.camera("base"), QoSProfile(depth=100)), 0.0, lambda i: frames[i % 8])]
        else:
            streams = [(node.create_publisher(Image, topics.camera(c), qos_profile_sensor_data), 0.1, lambda i: frames[i % 8])
                       for c in ("base", "left_wrist", "right_wrist")]
            joint = JointState(name=[f"joint_{k}" for k in range(14)], position=[0.0] * 14, velocity=[0.0] * 14)
            chunk = ActionChunk(horizon=50, action_dim=16, control_period=0.02, data=[0.0] * 800, command="pick up the cup")
            streams += [
                (node.create_publisher(JointState, topics.JOINT_STATES, 10), 0.02, lambda i: joint),
                (node.create_publisher(ActionChunk, topics.ACTION_CHUNK, 10), 0.1, lambda i: chunk),
                (node.create_publisher(Command, topics.COMMAND, 10), 1.0, lambda i: Command(seq=i, skill="pick up the cup")),
            ]
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(p.get_subscription_count() < args.subscribers for p, _, _ in streams):
            rclpy.spin_once(node, timeout_sec=0.01)
        sent = {p.topic_name: 0 for p, _, _ in streams}
        nbytes = 0
        t0 = time.perf_counter()
        next_due = [t0] * len(streams)
        while time.perf_counter() - t0 < args.seconds:
            now = time.perf_counter()
            for k, (pub, period, make) in enumerate(streams):
                if now >= next_due[k]:
                    msg = make(sent[pub.topic_name])
                    pub.publish(msg)
                    sent[pub.topic_name] += 1
                    nbytes += len(msg.data) if isinstance(msg, Image) else 0
                    next_due[k] += period
            if not args.max_images:
                time.sleep(max(0.0, min(next_due) - time.perf_counter()))
        elapsed = time.perf_counter() - t0
        for pub, _, _ in streams:
            pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
        print(json.dumps({"sent": sent, "seconds": elapsed, "image_bytes": nbytes}), flush=True)
        node.destroy_node()


if __name__ == "__main__":
    main()
