"""The low-level node: cameras + joint state + the current Command -> ActionChunk at ``rate`` Hz.

Subscribes /hirobot/camera/<cam>/image_raw (the checkpoint's cameras), /hirobot/joint_states and
/hirobot/command; publishes /hirobot/action_chunk stamped with the time of the joint state it used.
A new command triggers an inference at once; under the same command each chunk is guided by the
rest of the previous one (parameter ``guide_time``, 0: off; ``fresh_commands``: never for these, the
base's drives; LowLevelRunner; ``ready_pose``: a pick or a drive that starts away from the demos' start
pose is preceded by a scripted move there, and "go back to home position" is that move; ``pick_retry_s``: a pick
acted on this long under one command starts over from there, 0: never). Missing cameras, odd
image sizes or encodings and NaN states are logged and skipped; the node keeps running. Logs chunk
latency p50/p95 every 10 s.
"""

from __future__ import annotations

import os
import pathlib
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState

from hirobot_common import topics
from hirobot_common.ros_util import Throttle, gripper_holding, safe_subscription, spin_node
from hirobot_msgs.msg import ActionChunk, Command

from .policy import FRESH_COMMANDS, GUIDE_TIME, PICK_RETRY_SECONDS, LowLevelRunner

CONTROL_PERIOD = 0.02  # the robot bridge executes chunks at 50 Hz


class LowLevelNode(Node):
    def __init__(self):
        super().__init__("low_level")
        self.declare_parameter("checkpoint", "checkpoints/low_table_bussing")
        self.declare_parameter("rate", 10.0)
        self.declare_parameter("threads", 1)
        self.declare_parameter("max_image_age", 0.5)
        self.declare_parameter("guide_time", GUIDE_TIME)
        self.declare_parameter("fresh_commands", list(FRESH_COMMANDS))  # command prefixes never guided
        self.declare_parameter("ready_pose", True)
        self.declare_parameter("pick_retry_s", PICK_RETRY_SECONDS)
        self.declare_parameter("base_hold", True)  # a mobile base stands still in arm skills
        p = self.get_parameter
        checkpoint = pathlib.Path(p("checkpoint").value)
        if not checkpoint.is_absolute() and not checkpoint.exists() and "HIROBOT_ROOT" in os.environ:
            checkpoint = pathlib.Path(os.environ["HIROBOT_ROOT"]) / checkpoint  # the checkpoints shipped in the repo
        self.runner = LowLevelRunner(str(checkpoint), threads=int(p("threads").value),
                                     guide_time=float(p("guide_time").value),
                                     fresh_commands=tuple(p("fresh_commands").value),
                                     ready_pose=bool(p("ready_pose").value),
                                     pick_retry_s=float(p("pick_retry_s").value),
                                     base_hold=bool(p("base_hold").value))
        self.max_image_age = float(p("max_image_age").value)
        self.images: dict[str, tuple[float, np.ndarray]] = {}
        self.state: tuple | None = None  # (stamp, positions, whether the gripper holds something or None)
        self.command: Command | None = None
        self.last_stamp: float | None = None  # joint-state time of the latest chunk: its row 0
        self.latencies: list[float] = []
        self._throttle = Throttle()
        sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        for cam in self.runner.cfg.cameras:
            safe_subscription(self, Image, topics.camera(cam), lambda m, c=cam: self.on_image(c, m), sensor)
        safe_subscription(self, JointState, topics.JOINT_STATES, self.on_state, sensor)
        safe_subscription(self, Command, topics.COMMAND, self.on_command, 10)
        self.pub = self.create_publisher(ActionChunk, topics.ACTION_CHUNK, 5)
        self.create_timer(1.0 / float(p("rate").value), self.infer)
        self.create_timer(10.0, self.report)
        self.get_logger().info(f"low level ready: {checkpoint} ({', '.join(self.runner.cfg.cameras)})")

    def warn(self, key: str, text: str) -> None:
        if self._throttle.ready(key):
            self.get_logger().warning(text)

    def on_image(self, cam: str, msg: Image) -> None:
        if msg.encoding not in ("rgb8", "bgr8") or msg.height * msg.width * 3 != len(msg.data):
            self.warn(f"img{cam}", f"ignored a {msg.width}x{msg.height} {msg.encoding} image from {cam}: need rgb8/bgr8")
            return
        img = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)
        self.images[cam] = (time.monotonic(), img[..., ::-1] if msg.encoding == "bgr8" else img)

    def on_state(self, msg: JointState) -> None:
        self.state = (msg.header.stamp, np.asarray(msg.position, np.float32), gripper_holding(msg.name, msg.effort))

    def on_command(self, msg: Command) -> None:
        changed = self.command is None or msg.skill != self.command.skill
        self.command = msg
        if changed:
            self.infer()  # a new command is acted on now, not at the next tick

    def infer(self) -> None:
        if self.command is None or not self.command.skill:
            return
        if self.state is None:
            self.warn("state", f"no joint state on {topics.JOINT_STATES} yet: no chunk")
            return
        now = time.monotonic()
        stale = [c for c in self.runner.cfg.cameras if c not in self.images or now - self.images[c][0] > self.max_image_age]
        if stale:
            self.warn("cam", f"no recent image from {', '.join(stale)}: no chunk")
            return
        stamp, state, holding = self.state
        t = stamp.sec + stamp.nanosec * 1e-9
        # the rows of the latest chunk the robot has played since: the new chunk continues from there
        executed = None if self.last_stamp is None or t < self.last_stamp else round((t - self.last_stamp) / CONTROL_PERIOD)
        retries = self.runner.retries
        try:
            actions, seconds = self.runner.chunk({c: self.images[c][1] for c in self.runner.cfg.cameras}, state,
                                                 self.command.skill, executed=executed, holding=holding)
        except (ValueError, KeyError) as exc:
            self.warn("input", f"no chunk: {exc}")
            return
        if self.runner.retries > retries:
            self.get_logger().info(f"'{self.command.skill}' has not held in {self.runner.execution['pick_retry_s']:g} s: "
                                   "starting it over from the ready pose")
        if not np.isfinite(actions).all():
            self.warn("nan", "the policy produced NaN actions: chunk dropped")
            return
        msg = ActionChunk(horizon=actions.shape[0], action_dim=actions.shape[1], control_period=CONTROL_PERIOD,
                          data=actions.astype(np.float32).ravel().tolist(), command_seq=self.command.seq,
                          command=self.command.skill)
        msg.header.stamp = stamp
        self.pub.publish(msg)
        self.last_stamp = t
        self.latencies.append(seconds)

    def report(self) -> None:
        if self.latencies:
            lat = np.array(self.latencies) * 1000
            self.get_logger().info(f"{len(lat)} chunks in 10 s, latency p50 {np.percentile(lat, 50):.1f} ms, "
                                   f"p95 {np.percentile(lat, 95):.1f} ms")
            self.latencies = []


def main(args=None):
    return spin_node(LowLevelNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
