"""Console node: a live transcript of the conversation and the robot's decisions.

Prints user prompts and interjections, the high level's commands and utterances, and episode status
changes, one line each. Malformed user text is reported, never fatal.
"""

from __future__ import annotations

from rclpy.node import Node
from std_msgs.msg import String

from hirobot_common import topics
from hirobot_common.ros_util import safe_subscription, spin_node
from hirobot_common.text import UserTextError, clean_user_text
from hirobot_msgs.msg import Command, EpisodeStatus, Utterance

TRIGGERS = {Command.TRIGGER_PERIODIC: "periodic", Command.TRIGGER_INTERJECTION: "interjection",
            Command.TRIGGER_PROMPT: "prompt"}


class Console(Node):
    def __init__(self):
        super().__init__("console")
        self.last_skill = None
        self.last_status = None
        safe_subscription(self, String, topics.PROMPT, lambda m: self.user("prompt", m), 10)
        safe_subscription(self, String, topics.INTERJECTION, lambda m: self.user("interjection", m), 10)
        safe_subscription(self, Command, topics.COMMAND, self.command, 10)
        safe_subscription(self, Utterance, topics.UTTERANCE, self.utterance, 10)
        safe_subscription(self, EpisodeStatus, topics.EPISODE_STATUS, self.status, 10)
        self.get_logger().info("listening: try  hirobot say \"clean up only the trash\"")

    def user(self, kind: str, msg: String) -> None:
        try:
            self.get_logger().info(f"USER ({kind}): {clean_user_text(msg.data)}")
        except UserTextError as exc:
            self.get_logger().warning(f"ignored a bad {kind}: {exc}")

    def command(self, msg: Command) -> None:
        # periodic re-plans that keep the same skill are not news
        if msg.skill != self.last_skill or msg.trigger != Command.TRIGGER_PERIODIC:
            trigger = TRIGGERS.get(msg.trigger, f"trigger {msg.trigger}")
            self.get_logger().info(f"COMMAND #{msg.seq} ({trigger}): {msg.skill}")
        self.last_skill = msg.skill

    def utterance(self, msg: Utterance) -> None:
        self.get_logger().info(f"ROBOT: {msg.text}")

    def status(self, msg: EpisodeStatus) -> None:
        key = (msg.domain, msg.seed, msg.state, round(msg.progress, 2), msg.violations)
        if key != self.last_status:
            self.last_status = key
            self.get_logger().info(
                f"EPISODE {msg.domain} seed {msg.seed} [{msg.task}]: progress {msg.progress:.2f}, "
                f"violations {msg.violations}")


def main(args=None):
    return spin_node(Console, args)


if __name__ == "__main__":
    raise SystemExit(main())
