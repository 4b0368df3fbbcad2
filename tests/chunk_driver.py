"""Drives a robot bridge with action chunks on a script and logs its joint states (for test_bridge.py).

Phases (seconds after the first joint state): 0.0 chunk A sweeps joint 1 up by 0.6 rad over 1 s;
0.5 chunk B (newer) sends joint 1 to -0.4; after B nothing valid comes (the bridge must hold);
3.0 malformed chunks (NaN, wrong dimension, wrong size). Prints one JSON line: samples and phases.
"""

import json
import sys
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from hirobot_common import topics
from hirobot_common.ros_util import ros_context
from hirobot_msgs.msg import ActionChunk


def main() -> int:
    with ros_context():
        node = rclpy.create_node("chunk_driver")
        samples, grips = [], set()  # grips: (names, efforts) as published, once each

        def on_state(m):
            samples.append((time.monotonic(), list(m.position)))
            grips.add((tuple(m.name), tuple(m.effort)))

        node.create_subscription(JointState, topics.JOINT_STATES, on_state,
                                 QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT))
        pub = node.create_publisher(ActionChunk, topics.ACTION_CHUNK, 5)
        deadline = time.monotonic() + 30
        while (not samples or pub.get_subscription_count() == 0) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not samples:
            print(json.dumps({"error": "no joint states"}))
            return 1
        t0 = time.monotonic()
        q0 = np.array(samples[-1][1][:7])
        phases = {}

        def send(rows, label, dim=None, data=None):
            msg = ActionChunk(horizon=len(rows), action_dim=dim or rows.shape[1], control_period=0.02, command=label)
            msg.header.stamp = node.get_clock().now().to_msg()
            msg.data = data if data is not None else rows.astype(np.float32).ravel().tolist()
            pub.publish(msg)
            phases[label] = time.monotonic() - t0

        sent = set()
        while time.monotonic() - t0 < 3.6:
            t = time.monotonic() - t0
            if "A" not in sent:
                rows = np.tile(q0, (50, 1))
                rows[:, 0] = q0[0] + np.linspace(0, 0.6, 50)
                send(rows, "A")
                sent.add("A")
            if t >= 0.5 and "B" not in sent:
                rows = np.tile(q0, (50, 1))
                rows[:, 0] = -0.4
                send(rows, "B")
                sent.add("B")
            if t >= 3.0 and "bad" not in sent:
                rows = np.tile(q0, (10, 1))
                rows[3, 2] = np.nan
                send(rows, "nan")
                send(np.zeros((10, 14)), "wrong_dim")
                send(np.tile(q0, (10, 1)), "wrong_size", data=[0.0] * 13)
                sent.add("bad")
            rclpy.spin_once(node, timeout_sec=0.005)
        print(json.dumps({"t0": t0, "phases": phases, "samples": [(t - t0, q) for t, q in samples if t >= t0 - 0.2],
                          "grips": sorted(grips)}))
        node.destroy_node()
    return 0


if __name__ == "__main__":
    sys.exit(main())
