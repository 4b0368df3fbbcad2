"""End-to-end topic latency between two processes over DDS: publish -> subscriber callback.

  source scripts/env.bash && python bench/bench_topic_latency.py

For a small message (an interjection, std_msgs/String) and a 224x224 RGB image, each sent at 20 Hz for
5 s, reliable QoS. The publisher stamps each message with time.time_ns(); the subscriber, another
process, subtracts it on arrival (one clock: same machine). Prints p50/p95/max in ms.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np


def publisher(kind: str, count: int, rate: float) -> None:
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from hirobot_common.ros_util import ros_context

    with ros_context():
        node = rclpy.create_node("latency_pub")
        cls = String if kind == "string" else Image
        pub = node.create_publisher(cls, "/bench/latency", 10)
        while pub.get_subscription_count() == 0:
            rclpy.spin_once(node, timeout_sec=0.01)
        time.sleep(0.5)
        frame = np.zeros(224 * 224 * 3, np.uint8).tobytes()
        for _ in range(count):
            t = time.time_ns()
            if kind == "string":
                pub.publish(String(data=f"{t} that is not trash"))
            else:
                msg = Image(height=224, width=224, encoding="rgb8", step=672, data=frame)
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 10**9)
                pub.publish(msg)
            time.sleep(1.0 / rate)
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
        node.destroy_node()


def subscriber(kind: str, count: int) -> None:
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from hirobot_common.ros_util import ros_context

    lat = []
    with ros_context():
        node = rclpy.create_node("latency_sub")

        def on_msg(msg):
            now = time.time_ns()
            sent = int(msg.data.split()[0]) if kind == "string" else msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            lat.append((now - sent) / 1e6)
        node.create_subscription(String if kind == "string" else Image, "/bench/latency", on_msg, 10)
        deadline = time.monotonic() + 60
        while len(lat) < count and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        node.destroy_node()
    print(json.dumps(lat))


def main() -> None:
    if len(sys.argv) > 1:
        role, kind, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
        publisher(kind, count, 20.0) if role == "pub" else subscriber(kind, count)
        return
    count = 100
    print(f"{'message':<22} {'n':>4} {'p50 ms':>7} {'p95 ms':>7} {'max ms':>7}")
    for kind, label in (("string", "std_msgs/String"), ("image", "Image 224x224 rgb8")):
        sub = subprocess.Popen([sys.executable, __file__, "sub", kind, str(count)], stdout=subprocess.PIPE, text=True)
        subprocess.run([sys.executable, __file__, "pub", kind, str(count)], check=True)
        lat = np.array(json.loads(sub.communicate(timeout=60)[0]))
        print(f"{label:<22} {len(lat):>4} {np.percentile(lat, 50):>7.2f} {np.percentile(lat, 95):>7.2f} {lat.max():>7.2f}")


if __name__ == "__main__":
    main()
