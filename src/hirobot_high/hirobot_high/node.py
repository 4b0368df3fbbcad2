"""The high-level node: overview camera + the user's words -> Command (and Utterance) for the low level.

Subscribes /hirobot/camera/<overview>/image_raw, /hirobot/joint_states (for a checkpoint that takes the
robot's state: is something in the gripper, where is the base), /hirobot/prompt and
/hirobot/interjection (std_msgs/String). Reruns every ``period`` seconds and at once when the user
says something; if an inference is running then, the next one starts as soon as it ends, with the
newest conversation (requests do not queue up). Publishes /hirobot/command as soon as the command is decoded, then the robot's words on
/hirobot/utterance (the low level never sees them). The conversation (the user's words, the robot's
answers, the commands issued) is the model's memory; a new prompt starts a new one.

Unusable user text (empty, over-long, not UTF-8) is answered with a clarification and does not
change the command. ``method: zero_shot`` runs the zero-shot language-model baseline instead.
"""

from __future__ import annotations

import os
import pathlib
import threading
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from hirobot_common import topics
from hirobot_common.ros_util import Throttle, gripper_holding, safe_subscription, spin_node
from hirobot_common.text import UserTextError, clean_user_text
from hirobot_msgs.msg import Command, Utterance

from .configuration_hi_vlm import OVERVIEW_CAMERA
from .pgen import CLARIFY


class HighLevelNode(Node):
    def __init__(self):
        super().__init__("high_level")
        self.declare_parameter("domain", "table_bussing")
        self.declare_parameter("checkpoint", "checkpoints/high")
        self.declare_parameter("method", "vlm")          # vlm | zero_shot
        self.declare_parameter("period", 1.0)
        self.declare_parameter("threads", 1)
        self.declare_parameter("max_image_age", 1.0)
        self.declare_parameter("affordances", True)  # commands only for what the grounding head sees
        self.declare_parameter("affordance_threshold", 0.5)  # how sure the head must be that an object is there
        self.declare_parameter("constrain_utterances", True)  # say only p_gen's replies (False: free text)
        self.declare_parameter("utterance_beams", 4)  # beam width of that search for the likeliest reply
        # a new pick goes to the object the demos take first among those the VLM scores within this many
        # nats of its own; negative: the checkpoint's choice (meta demo_order_margins), 0: off
        self.declare_parameter("demo_order_margin", -1.0)
        # a put still under way when the user spoke goes after their words, where p_gen has it
        self.declare_parameter("put_under_way_last", True)
        self.declare_parameter("keep_word", True)  # no pick that the robot's own words rule out
        self.declare_parameter("grip_gate", True)  # the gripper holds something: no pick; nothing: no put
        self.declare_parameter("drive_gate", True)  # a drive under way: no pick or put until the base is at its stop
        self.declare_parameter("place_gate", True)  # no basket skill away from the checkout table
        # the look at the shelf on arrival (look.py): "auto" = checkpoints/look_<domain> where the domain has one, "" = off
        self.declare_parameter("look_checkpoint", "auto")
        # a first home with picks afforded needs this many nats over the likeliest; negative: the checkpoint's
        self.declare_parameter("home_margin", -1.0)
        # the demo-order choice also weighs picks the user's words push down at most this many nats more
        # than the VLM's own, against the plain task's words; negative: the checkpoint's choice
        self.declare_parameter("words_margin", -1.0)
        p = self.get_parameter

        def checkpoints_choice(name: str) -> float | None:  # a negative margin: the checkpoint meta's
            return None if float(p(name).value) < 0 else float(p(name).value)

        self.domain = str(p("domain").value)
        if self.domain not in OVERVIEW_CAMERA:
            raise ValueError(f"unknown domain {self.domain!r}; known: {', '.join(OVERVIEW_CAMERA)}")
        method = str(p("method").value)
        if method == "zero_shot":
            from .baselines import ZeroShotHighLevel
            from .data import domain_skills
            self.policy = ZeroShotHighLevel(domain_skills(self.domain), threads=int(p("threads").value))
        elif method == "vlm":
            from .policy import HighLevelRunner
            from .look import LOOKS

            def resolved(path: str) -> str:  # relative: to the working directory, else to HIROBOT_ROOT
                path = pathlib.Path(path)
                if not path.is_absolute() and not path.exists() and "HIROBOT_ROOT" in os.environ:
                    path = pathlib.Path(os.environ["HIROBOT_ROOT"]) / path
                return str(path)

            look = str(p("look_checkpoint").value)
            if look == "auto":
                look = f"checkpoints/look_{self.domain}" if self.domain in LOOKS else ""
            self.policy = HighLevelRunner(resolved(p("checkpoint").value), self.domain, threads=int(p("threads").value),
                                          affordances=bool(p("affordances").value),
                                          affordance_threshold=float(p("affordance_threshold").value),
                                          constrain_utterances=bool(p("constrain_utterances").value),
                                          utterance_beams=int(p("utterance_beams").value),
                                          demo_order_margin=checkpoints_choice("demo_order_margin"),
                                          put_last=bool(p("put_under_way_last").value),
                                          keep_word=bool(p("keep_word").value),
                                          grip_gate=bool(p("grip_gate").value),
                                          drive_gate=bool(p("drive_gate").value),
                                          place_gate=bool(p("place_gate").value),
                                          home_margin=checkpoints_choice("home_margin"),
                                          words_margin=checkpoints_choice("words_margin"),
                                          look=resolved(look) if look else None)
        else:
            raise ValueError(f"unknown method {method!r}: vlm or zero_shot")
        self.period = float(p("period").value)
        self.max_image_age = float(p("max_image_age").value)
        self.camera = OVERVIEW_CAMERA[self.domain]
        self.image: tuple[float, object, np.ndarray] | None = None   # (received, stamp, rgb)
        self.joints: tuple[float, np.ndarray, bool | None] | None = None  # (received, positions, gripper holds)
        self.turns: list[list[str]] = []
        self.pending: tuple[int, str] | None = None                   # the trigger not yet acted on
        self.seq = 0
        self.last_skill = ""
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.stop = threading.Event()
        self._throttle = Throttle()
        safe_subscription(self, Image, topics.camera(self.camera), self.on_image,
                          QoSProfile(depth=2, reliability=ReliabilityPolicy.BEST_EFFORT))
        safe_subscription(self, JointState, topics.JOINT_STATES, self.on_joints,
                          QoSProfile(depth=2, reliability=ReliabilityPolicy.BEST_EFFORT))
        for topic, trigger in ((topics.PROMPT, Command.TRIGGER_PROMPT), (topics.INTERJECTION, Command.TRIGGER_INTERJECTION)):
            safe_subscription(self, String, topic, lambda m, t=trigger: self.on_user(m, t), 10,
                              on_malformed=lambda exc: self.say(CLARIFY, self.seq))
        self.command_pub = self.create_publisher(Command, topics.COMMAND, 10)
        self.utterance_pub = self.create_publisher(Utterance, topics.UTTERANCE, 10)
        self.worker = threading.Thread(target=self.run, daemon=True)
        self.worker.start()
        self.get_logger().info(f"high level ready: {method} on {self.domain}, camera {self.camera}, "
                               f"every {self.period:.1f} s and on every user message")

    # -- inputs ------------------------------------------------------------------------------
    def on_image(self, msg: Image) -> None:
        if msg.encoding not in ("rgb8", "bgr8") or msg.height * msg.width * 3 != len(msg.data) or not msg.height:
            if self._throttle.ready("img"):
                self.get_logger().warning(f"ignored a {msg.width}x{msg.height} {msg.encoding} image: need rgb8/bgr8")
            return
        img = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)
        self.image = (time.monotonic(), msg.header.stamp, img[..., ::-1] if msg.encoding == "bgr8" else img)

    def on_joints(self, msg: JointState) -> None:
        position = np.asarray(msg.position, np.float32)
        if not np.isfinite(position).all():
            if self._throttle.ready("joints"):
                self.get_logger().warning("ignored a joint state with NaN/inf positions: deciding without the state")
            self.joints = None
            return
        self.joints = (time.monotonic(), position, gripper_holding(msg.name, msg.effort))

    def on_user(self, msg: String, trigger: int) -> None:
        try:
            text = clean_user_text(msg.data)
        except UserTextError as exc:
            self.get_logger().warning(f"unusable user text ({exc}): asking again")
            self.say(CLARIFY, self.seq)
            return
        self.get_logger().info(f"user: {text}")
        with self.lock:
            if trigger == Command.TRIGGER_PROMPT:
                self.turns = []  # a new task: a new conversation
            self.turns.append(["user", text])
            self.pending = (trigger, text)
        self.wake.set()

    # -- the decision loop (a worker thread: the executor keeps receiving while it thinks) ---
    def run(self) -> None:
        while not self.stop.is_set():
            self.wake.wait(timeout=self.period)
            self.wake.clear()
            if self.stop.is_set():
                return
            try:
                self.decide_once()
            except Exception as exc:  # noqa: BLE001 - one failed inference must not end the loop
                if self._throttle.ready("infer"):
                    self.get_logger().error(f"inference failed: {type(exc).__name__}: {exc}")

    def decide_once(self) -> None:
        with self.lock:
            if not self.turns:
                return  # no task yet
            turns = [list(t) for t in self.turns]
            trigger, user_text = self.pending or (Command.TRIGGER_PERIODIC, "")
            self.pending = None
        if self.image is None or time.monotonic() - self.image[0] > self.max_image_age:
            if self._throttle.ready("cam"):
                self.get_logger().warning(f"no recent image from {self.camera}: not deciding")
            with self.lock:
                self.pending = self.pending or ((trigger, user_text) if user_text else None)
            return
        _, stamp, image = self.image
        joints = self.joints
        fresh = joints is not None and time.monotonic() - joints[0] <= self.max_image_age
        state, holding = (joints[1], joints[2]) if fresh else (None, None)

        def publish(skill: str) -> None:  # as soon as the command is final, before the speech
            self.seq += 1
            cmd = Command(seq=self.seq, skill=skill, trigger=trigger, user_text=user_text)
            cmd.stamp = stamp
            self.command_pub.publish(cmd)

        decision = self.policy.decide(image, turns, on_command=publish, state=state, holding=holding)
        # the robot answers user words once; a periodic rerun only updates the command (the model may
        # still emit an answer there, e.g. "Ok, continuing." again: it is not said twice)
        if trigger == Command.TRIGGER_PERIODIC:
            decision.utterance = ""
        with self.lock:
            if decision.utterance:
                self.turns.append(["robot", decision.utterance])
            if decision.command != self.last_skill:
                self.turns.append(["command", decision.command])
            self.last_skill = decision.command
        if decision.utterance:
            self.say(decision.utterance, self.seq)
        if trigger != Command.TRIGGER_PERIODIC or decision.command != getattr(self, "_logged", ""):
            self._logged = decision.command
            self.get_logger().info(f"command {self.seq}: {decision.command!r}"
                                   + (f", says {decision.utterance!r}" if decision.utterance else "")
                                   + f" ({decision.total_s * 1000:.0f} ms)")

    def say(self, text: str, seq: int) -> None:
        msg = Utterance(text=text, command_seq=seq)
        msg.stamp = self.get_clock().now().to_msg()
        self.utterance_pub.publish(msg)

    def close(self) -> None:
        self.stop.set()
        self.wake.set()
        self.worker.join(timeout=5.0)


def main(args=None):
    return spin_node(HighLevelNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
