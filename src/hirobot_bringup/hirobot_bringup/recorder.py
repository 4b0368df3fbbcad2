"""Bag recorder node: writes what ``ros2 bag record -s mcap`` writes (see hirobot_common.bag).

Parameters (``bag_recorder: ros__parameters:``):
  output (str)          bag folder; '' = bags/hirobot_<date>-<time>
  topics (str[])        topics to record; empty = every topic discovered (minus ``exclude``)
  exclude (str[])       topics never recorded in "all" mode
  compression (str)     MCAP chunk compression: none | zstd | lz4
  flush_period (float)  seconds between chunk flushes: what a SIGKILL can lose at most
  discovery_period (float) seconds between looks for new topics
"""

from __future__ import annotations

import datetime
import pathlib

import rclpy.logging
from rclpy.node import Node
from rclpy.qos import QoSProfile

from hirobot_common.bag import BagWriter
from hirobot_common.bag.qos import qos_to_dict, recording_qos
from hirobot_common.ros_util import declare_string_list, message_class, spin_node


def default_bag_name() -> str:
    return "bags/hirobot_" + datetime.datetime.now().strftime("%Y_%m_%d-%H_%M_%S")


class BagRecorder(Node):
    def __init__(self):
        super().__init__("bag_recorder")
        self.declare_parameter("output", "")
        self.declare_parameter("exclude", ["/rosout", "/parameter_events"])
        self.declare_parameter("compression", "none")
        self.declare_parameter("flush_period", 0.5)
        self.declare_parameter("discovery_period", 0.25)
        p = self.get_parameter
        self.wanted = set(declare_string_list(self, "topics"))
        self.exclude = {t for t in p("exclude").value if t}
        out = p("output").value or default_bag_name()
        self.writer = BagWriter(pathlib.Path(out), compression=p("compression").value,
                                flush_period=float(p("flush_period").value))
        self._subscriptions_by_topic: dict = {}
        self._warned: set[str] = set()
        self.get_logger().info(
            f"recording {'topics ' + ', '.join(sorted(self.wanted)) if self.wanted else 'all topics'} "
            f"to {self.writer.dir}")
        self.create_timer(float(p("discovery_period").value), self.discover)
        self.create_timer(0.1, self.writer.flush_if_due)
        self.discover()

    def discover(self) -> None:
        """Subscribe to new topics, and re-subscribe where publishers now need another QoS.

        A topic is subscribed as soon as any endpoint names it (a listener is enough), so a one-shot
        message like ``hirobot say`` is not missed while the recorder waits for its publisher.
        """
        for topic, types in self.get_topic_names_and_types():
            if self.wanted and topic not in self.wanted or not self.wanted and topic in self.exclude:
                continue
            offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
            qos = recording_qos(offered) if offered else recording_qos([QoSProfile(depth=10)])
            current = self._subscriptions_by_topic.get(topic)
            if current is not None and current.qos_profile == qos:
                continue
            type_name = types[0]
            try:
                msg_class = message_class(type_name)
            except LookupError as exc:
                if topic not in self._warned:
                    self._warned.add(topic)
                    self.get_logger().error(f"cannot record {topic}: {exc}")
                continue
            if current is not None:
                self.destroy_subscription(current)
            self._subscriptions_by_topic[topic] = self.create_subscription(
                msg_class, topic, self._writer_for(topic, type_name), qos, raw=True)
            if current is None:
                self.get_logger().info(f"recording {topic} [{type_name}]")

    def _writer_for(self, topic: str, type_name: str):
        def on_message(data: bytes, info: dict):
            if topic not in self.writer.topics:  # the first message: its publishers' QoS go in the bag
                offered = [qos_to_dict(i.qos_profile) for i in self.get_publishers_info_by_topic(topic)]
                self.writer.add_topic(topic, type_name, offered)
            # received_timestamp: when the middleware got the message, as rosbag2 logs it
            self.writer.write(topic, data, info["received_timestamp"], info["source_timestamp"])
        return on_message

    def close(self) -> None:
        self.writer.close()
        counts = ", ".join(f"{t['name']}: {t['count']}" for t in self.writer.topics.values())
        # the node's context may already be shut down (Ctrl-C): log without /rosout
        rclpy.logging.get_logger(self.get_name()).info(f"bag closed: {self.writer.dir} ({self.writer.message_count} messages; {counts})")


def main(args=None):
    return spin_node(BagRecorder, args)


if __name__ == "__main__":
    raise SystemExit(main())
