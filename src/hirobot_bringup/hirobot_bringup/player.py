"""Bag player node: republishes a bag's messages with their original timing.

Parameters (``bag_player: ros__parameters:``):
  bag (str)             bag folder (or one .mcap file)
  rate (float)          playback speed factor (2.0 = twice as fast)
  loop (bool)           start again at the end
  topics (str[])        only these topics; empty = all
  start_offset (float)  skip the first seconds of the bag
  wait_for_subscribers (float) seconds to wait, before playing, for every topic to have a subscriber
"""

from __future__ import annotations

import time

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node

from hirobot_common.bag import BagError, BagReader
from hirobot_common.bag.qos import qos_from_dict
from hirobot_common.ros_util import declare_string_list, message_class, ros_context


SPIN_S = 0.002  # the last 2 ms before a message is due are busy-waited
MATCH_SETTLE_S = 0.5  # after every topic has a subscriber, before the first message


class BagPlayer(Node):
    def __init__(self, **overrides):
        super().__init__("bag_player")
        self.declare_parameter("bag", overrides.get("bag", ""))
        self.declare_parameter("rate", float(overrides.get("rate", 1.0)))
        self.declare_parameter("loop", bool(overrides.get("loop", False)))
        topics = overrides.get("topics") or declare_string_list(self, "topics")
        self.declare_parameter("start_offset", float(overrides.get("start_offset", 0.0)))
        self.declare_parameter("wait_for_subscribers", float(overrides.get("wait_for_subscribers", 1.0)))
        p = self.get_parameter
        self.rate = float(p("rate").value)
        if self.rate <= 0:
            raise ValueError(f"rate must be > 0, got {self.rate}")
        self.loop = bool(p("loop").value)
        self.start_offset = float(p("start_offset").value)
        self.wait = float(p("wait_for_subscribers").value)
        if not p("bag").value:
            raise ValueError("no bag given: set the 'bag' parameter")
        self.reader = BagReader(p("bag").value)
        stored = self.reader.topics()
        unknown = [t for t in topics if t not in stored]
        if unknown:
            raise ValueError(f"topic(s) not in the bag: {', '.join(unknown)}; it has {', '.join(sorted(stored))}")
        self.topics = [t for t in stored if not topics or t in topics]
        self.publishers_by_topic = {}
        for name in self.topics:
            info = stored[name]
            try:
                msg_class = message_class(info.type)
            except (LookupError, ValueError) as exc:
                self.get_logger().error(f"skipping {name}: {exc}")
                continue
            qos = qos_from_dict(info.qos[0] if info.qos else {})
            self.publishers_by_topic[name] = self.create_publisher(msg_class, name, qos)
        if self.reader.truncated:
            self.get_logger().warning(
                f"bag is truncated (crashed recorder?): playing what is readable; "
                f"'hirobot bag reindex {self.reader.path}' repairs it. {'; '.join(self.reader.errors)}")

    def wait_for_subscribers(self) -> None:
        """Wait (up to ``wait_for_subscribers`` s) until every topic has a subscriber, then a moment
        more: the publisher side matches before the subscriber side does, and samples sent in between
        arrive late, in a burst, which would spoil the timing of the first messages."""
        deadline = time.monotonic() + self.wait
        while time.monotonic() < deadline and not all(
                pub.get_subscription_count() > 0 for pub in self.publishers_by_topic.values()):
            rclpy.spin_once(self, timeout_sec=0.02)
        if self.wait > 0 and all(pub.get_subscription_count() > 0 for pub in self.publishers_by_topic.values()):
            settle = time.monotonic() + MATCH_SETTLE_S
            while time.monotonic() < settle:
                rclpy.spin_once(self, timeout_sec=0.02)

    def play_once(self) -> int:
        """Publish the bag once, paced by its log times. Returns the number of messages published."""
        published = 0
        first_ns = origin_ns = None
        t0 = 0.0
        offset_ns = int(self.start_offset * 1e9)
        for msg in self.reader.messages(topics=list(self.publishers_by_topic)):
            if first_ns is None:
                first_ns = msg.log_time_ns
            if msg.log_time_ns - first_ns < offset_ns:
                continue
            if origin_ns is None:  # the first message played sets the clock
                t0, origin_ns = time.perf_counter(), msg.log_time_ns
            due = t0 + (msg.log_time_ns - origin_ns) / 1e9 / self.rate
            delay = due - time.perf_counter()
            if delay > SPIN_S:
                time.sleep(delay - SPIN_S)  # sleep most of the way; sleep alone overshoots under load
            while time.perf_counter() < due:
                pass
            self.publishers_by_topic[msg.topic].publish(msg.data)
            published += 1
        return published

    def play(self) -> int:
        self.wait_for_subscribers()
        total = 0
        while rclpy.ok():
            total += self.play_once()
            if not self.loop:
                break
        return total


def main(args=None):
    with ros_context(args):
        try:
            player = BagPlayer()
        except (ValueError, BagError) as exc:
            print(f"[error] {exc}", flush=True)
            return 2
        try:
            n = player.play()
            player.get_logger().info(f"played {n} messages")
            # let reliable subscribers fetch the last messages before the publishers go away
            for pub in player.publishers_by_topic.values():
                pub.wait_for_all_acked(Duration(seconds=2))
        except KeyboardInterrupt:
            pass
        finally:
            player.destroy_node()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
