"""The robot bridge node: the simulated robot behind the interface a real robot driver implements.

Publishes
  /hirobot/camera/<cam>/image_raw  sensor_msgs/Image rgb8 224x224  (camera_rate, default 10 Hz, best effort)
  /hirobot/joint_states            sensor_msgs/JointState           (50 Hz; positions in the action layout;
                                   effort: each gripper's grip, 1 while it holds an object, as a
                                   real gripper's object detection reports it; other joints 0)
  /hirobot/episode_status          hirobot_msgs/EpisodeStatus       (status_rate, latched)
Subscribes
  /hirobot/action_chunk            hirobot_msgs/ActionChunk: executed at 50 Hz, row i due at
                                   header.stamp + i * control_period; a newer chunk takes over at the
                                   row due when it arrives; nothing to play for chunk_timeout: hold
Serves
  /hirobot/reset                   hirobot_msgs/srv/ResetEpisode (domain, seed, task)

Bad chunks (wrong dimension or size, NaN/inf, stale) are rejected and out-of-limit values clamped,
with the reason logged; the node keeps running.
"""

from __future__ import annotations

import re

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState

from hirobot_common import topics
from hirobot_common.ros_util import Throttle, safe_subscription, spin_node
from hirobot_msgs.msg import ActionChunk, EpisodeStatus
from hirobot_msgs.srv import ResetEpisode

from .execution import ChunkExecutor, ChunkRejected, validate_chunk
from .tasks import make_task, score_world, tasks_for
from .world import CONTROL_HZ, World


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class RobotBridge(Node):
    def __init__(self):
        super().__init__("robot_bridge")
        self.declare_parameter("domain", "table_bussing")
        self.declare_parameter("seed", 0)
        self.declare_parameter("task", "")
        self.declare_parameter("camera_rate", 10.0)
        self.declare_parameter("status_rate", 2.0)
        self.declare_parameter("chunk_timeout", 0.5)
        p = self.get_parameter
        self.executor_ = ChunkExecutor(timeout=float(p("chunk_timeout").value))
        self.world: World | None = None
        self.spec = None
        self.reset(p("domain").value, int(p("seed").value), p("task").value)
        sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.image_pubs = {}
        self.joint_pub = self.create_publisher(JointState, topics.JOINT_STATES,
                                               QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.status_pub = self.create_publisher(EpisodeStatus, topics.EPISODE_STATUS,
                                                QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.sensor_qos = sensor
        self._make_camera_publishers()
        safe_subscription(self, ActionChunk, topics.ACTION_CHUNK, self.on_chunk, 5)
        self.create_service(ResetEpisode, topics.RESET, self.on_reset)
        self.create_timer(1.0 / CONTROL_HZ, self.control_tick)
        self.create_timer(1.0 / float(p("camera_rate").value), self.publish_images)
        self.create_timer(1.0 / float(p("status_rate").value), self.publish_status)
        self._throttle = Throttle()

    # -- episodes -----------------------------------------------------------------------------
    def reset(self, domain: str, seed: int, task: str) -> str:
        world = World(domain, seed)  # raises ValueError for an unknown domain
        task = task or tasks_for(world.layout)[seed % len(tasks_for(world.layout))]
        spec = make_task(world.layout, task)
        if self.world is not None:
            self.world.close()
        self.world, self.spec, self.task = world, spec, task
        self.low, self.high = world.action_limits()
        self.executor_ = ChunkExecutor(timeout=self.executor_.timeout)
        summary = f"{domain} seed {seed}, task {task}: {spec.goal} ({', '.join(o.label for o in world.layout.objects)})"
        self.get_logger().info(f"episode: {summary}")
        return summary

    def _make_camera_publishers(self) -> None:
        for cam in self.world.layout.cameras:
            if cam not in self.image_pubs:
                self.image_pubs[cam] = self.create_publisher(Image, topics.camera(cam), self.sensor_qos)

    def on_reset(self, request, response):
        try:
            response.message = self.reset(request.domain or self.world.domain, int(request.seed), request.task)
            self._make_camera_publishers()
            response.success = True
        except (ValueError, KeyError) as exc:
            response.success, response.message = False, str(exc)
            self.get_logger().error(f"reset refused: {exc}")
        return response

    # -- chunks -------------------------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        if self._throttle.ready(key):
            self.get_logger().warning(text)

    def on_chunk(self, msg: ActionChunk) -> None:
        now = self.get_clock().now().nanoseconds * 1e-9
        try:
            actions, note = validate_chunk(msg.data, msg.horizon, msg.action_dim, self.world.action_dim,
                                           msg.control_period, self.low, self.high)
            start = self.executor_.submit(actions, _seconds(msg.header.stamp), msg.control_period, now)
        except ChunkRejected as exc:
            # one line per kind of problem every 2 s: a flood of bad chunks cannot flood the log
            self._warn("reject:" + re.sub(r"[-\d.]+", "#", str(exc)), f"rejected action chunk for '{msg.command}': {exc}")
            return
        if note:
            self._warn("clamp", f"chunk for '{msg.command}': {note}")
        if start:
            self.get_logger().debug(f"chunk starts at row {start}: earlier rows are past")

    def control_tick(self) -> None:
        now = self.get_clock().now().nanoseconds * 1e-9
        action, _ = self.executor_.action_at(now)
        self.world.step(action if action is not None else self.world.hold_action())
        js = JointState(name=self.world.joint_names(), position=self.world.state().astype(float).tolist(),
                        effort=self.world.joint_efforts().astype(float).tolist())
        js.header.stamp = self.get_clock().now().to_msg()
        self.joint_pub.publish(js)

    # -- sensors ------------------------------------------------------------------------------
    def publish_images(self) -> None:
        stamp = self.get_clock().now().to_msg()
        for cam, pub in self.image_pubs.items():
            if cam not in self.world.layout.cameras:
                continue
            img = self.world.render(cam)
            msg = Image(height=img.shape[0], width=img.shape[1], encoding="rgb8", step=img.shape[1] * 3, data=img.tobytes())
            msg.header.stamp, msg.header.frame_id = stamp, cam
            pub.publish(msg)

    def publish_status(self) -> None:
        sc = score_world(self.spec, self.world)
        st = EpisodeStatus(domain=self.world.domain, seed=self.world.seed, task=self.task, goal=self.spec.goal,
                           state=EpisodeStatus.STATE_SUCCEEDED if sc.success else EpisodeStatus.STATE_RUNNING,
                           progress=float(sc.progress), violations=len(sc.violations), elapsed=self.world.time)
        st.header.stamp = self.get_clock().now().to_msg()
        self.status_pub.publish(st)

    def close(self) -> None:
        if self.world is not None:
            self.world.close()


def main(args=None):
    return spin_node(RobotBridge, args)


if __name__ == "__main__":
    raise SystemExit(main())
