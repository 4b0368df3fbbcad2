"""The simulated robot: MuJoCo stepping at 500 Hz under 50 Hz actions, cameras, and grasp by attachment.

Action layout per domain (what a real driver would accept, see bridge.py):
  table_bussing  7: 6 arm joint targets (rad) + gripper (0 open .. 1 closed)
  sandwich      14: left arm 6 + left gripper, right arm 6 + right gripper
  grocery       16: the sandwich layout + base forward velocity (m/s) + base turn rate (rad/s)
State (joint positions) has the same layout without the base velocities: 7, 14, 14 (+3 base pose for grocery).
"""

from __future__ import annotations

import numpy as np
import mujoco

from .scene import ARM_JOINTS, IMAGE_SIZE, Layout, arm_joint_dims, base_dims, sample_layout, scene_xml

CONTROL_HZ = 50
PHYSICS_SUBSTEPS = 10          # 0.002 s timestep
GRIPPER_OPEN = 0.04            # finger opening (m) at gripper command 0
GRASP_RADIUS = 0.045           # how close the grip site must be to an object's center to take it
BASE_LIMITS = (0.5, 1.5)       # max |forward velocity| (m/s), max |turn rate| (rad/s)
# A held object moves with the hand through anything, so a hand that presses it down into a table leaves
# it there: let go, it jams or falls through (the grocery basket pushed 4 cm into the checkout table,
# docs/experiments.md). Resting contacts sink about a millimetre; a released object sunk deeper than this
# into a surface below it (table, shelf, floor) is raised out onto it.
JAMMED_M = 0.005
ACTION_DIM = {"table_bussing": 7, "sandwich": 14, "grocery": 16}


class World:
    """One episode's MuJoCo world. ``step(action)`` advances one control period (20 ms)."""

    def __init__(self, domain: str, seed: int, render: bool = True, image_size: int = IMAGE_SIZE):
        self.layout: Layout = sample_layout(domain, seed)
        self.domain, self.seed = domain, seed
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.layout))
        self.data = mujoco.MjData(self.model)
        self.arms = self.layout.arms
        self.action_dim = ACTION_DIM[domain]
        m = self.model
        self.arm_qpos = [np.array([m.jnt_qposadr[m.joint(f"{p}j{i}").id] for i in range(1, ARM_JOINTS + 1)]) for p in self.arms]
        self.finger_qpos = [m.jnt_qposadr[m.joint(f"{p}finger_l").id] for p in self.arms]
        self.arm_ctrl = [np.array([m.actuator(f"{p}a{i}").id for i in range(1, ARM_JOINTS + 1)]) for p in self.arms]
        self.grip_ctrl = [m.actuator(f"{p}gripper").id for p in self.arms]
        self.grip_site = [m.site(f"{p}grip").id for p in self.arms]
        self.hand_body = [m.body(f"{p}hand").id for p in self.arms]
        self.base_qpos = m.jnt_qposadr[m.joint("base_x").id] if self.layout.mobile else None
        self.free_ids = [o.id for o in self.layout.objects] + [c.id for c in self.layout.containers if c.free]
        self.body = {name: m.body(name).id for name in self.free_ids}
        self.qadr = {name: m.jnt_qposadr[m.body_jntadr[self.body[name]]] for name in self.free_ids}
        self.vadr = {name: m.jnt_dofadr[m.body_jntadr[self.body[name]]] for name in self.free_ids}
        self.attached: dict[str, tuple[int, np.ndarray, np.ndarray]] = {}  # obj -> (parent body, rel pos, rel quat)
        self.held: list[str | None] = [None] * len(self.arms)
        self.gripper_cmd = np.zeros(len(self.arms))
        self.time = 0.0
        self.renderer = mujoco.Renderer(m, image_size, image_size) if render else None
        self.reset_robot()

    # -- state -------------------------------------------------------------------------------
    def reset_robot(self) -> None:
        from .expert import home_configuration  # IK lives with the expert

        for k in range(len(self.arms)):
            self.set_arm_configuration(k, home_configuration(self, k))
            self.data.qpos[self.finger_qpos[k]] = GRIPPER_OPEN
            self.data.ctrl[self.grip_ctrl[k]] = GRIPPER_OPEN
        if self.layout.mobile:
            self._attach("basket", self.model.body("mobile_base").id)
        mujoco.mj_forward(self.model, self.data)
        self.settle(0.2)
        self.time = 0.0
        self.initial_positions = {o.id: self.position(o.id).copy() for o in self.layout.objects}

    def grasping(self) -> np.ndarray:
        """(arms,) 1.0 where the gripper holds an object, else 0.0: a real gripper's object detection
        (closed, and stopped by something). The sim's fingers pass through objects, so their position
        alone cannot tell a grasp that holds from one that missed."""
        return np.array([h is not None for h in self.held], np.float32)

    def joint_efforts(self) -> np.ndarray:
        """Efforts in ``joint_names``' order, as a driver reports them: each gripper's grip (1 while it
        holds an object, ``grasping``), 0 for the other joints (position-controlled; not modelled)."""
        efforts = []
        for grip in self.grasping():
            efforts += [0.0] * ARM_JOINTS + [float(grip)]
        if self.layout.mobile:
            efforts += [0.0] * 3
        return np.array(efforts, np.float32)

    def joint_names(self) -> list[str]:
        names = []
        for p in self.arms:
            names += [f"{p}j{i}" for i in range(1, ARM_JOINTS + 1)] + [f"{p}gripper"]
        if self.layout.mobile:
            names += ["base_x", "base_y", "base_yaw"]
        return names

    def state(self) -> np.ndarray:
        """Joint positions in the action layout (gripper as 0 open .. 1 closed), then base x, y, yaw."""
        parts = []
        for k in range(len(self.arms)):
            parts += [self.data.qpos[self.arm_qpos[k]], [1.0 - self.data.qpos[self.finger_qpos[k]] / GRIPPER_OPEN]]
        if self.layout.mobile:
            parts.append(self.data.qpos[self.base_qpos:self.base_qpos + 3])
        return np.concatenate(parts).astype(np.float32)

    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = [], []
        for p in self.arms:
            rng = self.model.jnt_range[[self.model.joint(f"{p}j{i}").id for i in range(1, ARM_JOINTS + 1)]]
            lo += list(rng[:, 0]) + [0.0]
            hi += list(rng[:, 1]) + [1.0]
        if self.layout.mobile:
            lo += [-BASE_LIMITS[0], -BASE_LIMITS[1]]
            hi += [BASE_LIMITS[0], BASE_LIMITS[1]]
        return np.array(lo, np.float32), np.array(hi, np.float32)

    def hold_action(self) -> np.ndarray:
        """The action that keeps the robot where it is commanded now (used when no chunk arrives)."""
        parts = []
        for k in range(len(self.arms)):
            parts += [self.data.ctrl[self.arm_ctrl[k]], [self.gripper_cmd[k]]]
        if self.layout.mobile:
            parts.append([0.0, 0.0])
        return np.concatenate(parts).astype(np.float32)

    def position(self, name: str) -> np.ndarray:
        return self.data.xpos[self.body[name]] if name in self.body else self.data.xpos[self.model.body(name).id]

    def _posed(self, states: np.ndarray):
        """Poses the robot at each joint state (T, S) in ``state``'s layout by forward kinematics, one per
        iteration; the world's own state is restored after."""
        qpos = self.data.qpos.copy()
        try:
            for s in np.asarray(states, float):
                for k in range(len(self.arms)):
                    self.data.qpos[self.arm_qpos[k]] = s[arm_joint_dims(k)]
                if self.layout.mobile:
                    self.data.qpos[self.base_qpos:self.base_qpos + 3] = s[base_dims(len(self.arms))]
                self._camera_kinematics()
                yield
        finally:
            self.data.qpos[:] = qpos
            self._camera_kinematics()

    def camera_poses(self, states: np.ndarray, camera: str) -> tuple[np.ndarray, np.ndarray, float]:
        """Where a camera was at each joint state (T, S) (a wrist camera moves with its arm): positions
        (T, 3), rotations (T, 3, 3) with MuJoCo's columns (image right, image up, backward), and its fovy."""
        cam = self.model.camera(camera).id
        pos, rot = np.empty((len(states), 3)), np.empty((len(states), 3, 3))
        for t, _ in enumerate(self._posed(states)):
            pos[t], rot[t] = self.data.cam_xpos[cam], self.data.cam_xmat[cam].reshape(3, 3)
        return pos, rot, float(self.model.cam_fovy[cam])

    def grip_positions(self, states: np.ndarray) -> np.ndarray:
        """Where each arm's grip site was at each joint state (T, S): (T, N_arms, 3)."""
        out = np.empty((len(states), len(self.arms), 3))
        for t, _ in enumerate(self._posed(states)):
            out[t] = [self.data.site_xpos[self.grip_site[k]] for k in range(len(self.arms))]
        return out

    def _camera_kinematics(self) -> None:
        """Body and camera poses from qpos: cameras are posed by mj_camlight, not mj_kinematics."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def grip_position(self, arm: int) -> np.ndarray:
        return self.data.site_xpos[self.grip_site[arm]].copy()

    def base_pose(self) -> np.ndarray:
        return self.data.qpos[self.base_qpos:self.base_qpos + 3].copy() if self.layout.mobile else np.zeros(3)

    # -- posing (synthetic scenes: hirobot_high.vision_pretrain) ------------------------------
    def set_base_pose(self, x: float, y: float, yaw: float) -> None:
        """Put the mobile base (and what rides on it) at a pose without driving there."""
        self.data.qpos[self.base_qpos:self.base_qpos + 3] = (x, y, yaw)
        mujoco.mj_forward(self.model, self.data)  # cameras too
        self._enforce_attachments()

    def set_object_position(self, name: str, pos, ride_on: str | None = None) -> None:
        """Teleport a free body to ``pos`` (at rest); ``ride_on``: a free body it then moves with (the basket)."""
        adr, vadr = self.qadr[name], self.vadr[name]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qvel[vadr:vadr + 6] = 0.0
        self.attached.pop(name, None)
        if ride_on is not None:
            self._attach(name, self.body[ride_on])
        mujoco.mj_forward(self.model, self.data)  # cameras too

    def set_arm_configuration(self, arm: int, q: np.ndarray) -> None:
        """Joint positions of one arm (and the same position targets, so it stays there)."""
        self.data.qpos[self.arm_qpos[arm]] = q
        self.data.ctrl[self.arm_ctrl[arm]] = q
        mujoco.mj_forward(self.model, self.data)  # cameras too

    def close_gripper(self, arm: int, closed: float = 0.9) -> None:
        """Pose an arm's fingers ``closed`` (0 open .. 1 shut), and hold them there."""
        for finger in ("finger_l", "finger_r"):
            self.data.qpos[self.model.jnt_qposadr[self.model.joint(f"{self.arms[arm]}{finger}").id]] = (1 - closed) * GRIPPER_OPEN
        self.data.ctrl[self.grip_ctrl[arm]] = (1 - closed) * GRIPPER_OPEN
        mujoco.mj_forward(self.model, self.data)

    def hold(self, arm: int, name: str) -> None:
        """Pose a free object in an arm's closed gripper, moving with the hand from now on: the world
        as right after a grasp."""
        self.close_gripper(arm)
        self.set_object_position(name, self.grip_position(arm))
        self._attach(name, self.hand_body[arm])
        self.held[arm] = name

    def settle(self, seconds: float = 0.2) -> None:
        """Let the physics run with the robot holding still (objects come to rest)."""
        for _ in range(int(seconds / self.model.opt.timestep)):
            self._physics_step()

    # -- stepping ----------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """Apply one (already validated) action for one control period."""
        a = np.asarray(action, dtype=np.float64)
        for k in range(len(self.arms)):
            off = k * (ARM_JOINTS + 1)
            self.data.ctrl[self.arm_ctrl[k]] = a[off:off + ARM_JOINTS]
            self.gripper_cmd[k] = float(np.clip(a[off + ARM_JOINTS], 0.0, 1.0))
            self.data.ctrl[self.grip_ctrl[k]] = GRIPPER_OPEN * (1.0 - self.gripper_cmd[k])
        base_vel = a[-2:] if self.layout.mobile else None
        for _ in range(PHYSICS_SUBSTEPS):
            if base_vel is not None:
                self._drive(base_vel, self.model.opt.timestep)
            self._physics_step()
        self._update_grasps()
        self.time += 1.0 / CONTROL_HZ

    def _drive(self, vel: np.ndarray, dt: float) -> None:
        """Kinematic nonholonomic base: forward velocity along its heading and a turn rate."""
        q = self.data.qpos
        x, y, yaw = q[self.base_qpos:self.base_qpos + 3]
        q[self.base_qpos:self.base_qpos + 3] = (x + vel[0] * np.cos(yaw) * dt, y + vel[0] * np.sin(yaw) * dt, yaw + vel[1] * dt)
        self.data.qvel[self.model.jnt_dofadr[self.model.joint("base_x").id]:][:3] = 0.0

    def _physics_step(self) -> None:
        mujoco.mj_step(self.model, self.data)
        if self.attached:
            self._enforce_attachments()

    def _enforce_attachments(self) -> None:
        # parents first: the basket follows the base before the items in it follow the basket
        for name in sorted(self.attached, key=lambda n: n not in self.layout.containers_ids()):
            parent, rel_pos, rel_quat = self.attached[name]
            ppos, pquat = self.data.xpos[parent], self.data.xquat[parent]
            pos = ppos + _rotate(pquat, rel_pos)
            quat = np.empty(4)
            mujoco.mju_mulQuat(quat, pquat, rel_quat)
            adr, vadr = self.qadr[name], self.vadr[name]
            self.data.qpos[adr:adr + 3] = pos
            self.data.qpos[adr + 3:adr + 7] = quat
            self.data.qvel[vadr:vadr + 6] = 0.0
        mujoco.mj_kinematics(self.model, self.data)

    def _attach(self, name: str, parent_body: int) -> None:
        mujoco.mj_kinematics(self.model, self.data)
        ppos, pquat = self.data.xpos[parent_body], self.data.xquat[parent_body]
        inv = np.empty(4)
        mujoco.mju_negQuat(inv, pquat)
        rel_pos = _rotate(inv, self.data.xpos[self.body[name]] - ppos)
        rel_quat = np.empty(4)
        mujoco.mju_mulQuat(rel_quat, inv, self.data.xquat[self.body[name]])
        self.attached[name] = (parent_body, rel_pos, rel_quat)

    def _update_grasps(self) -> None:
        for k in range(len(self.arms)):
            closing = self.gripper_cmd[k] > 0.5
            if self.held[k] is not None and not closing:
                self.attached.pop(self.held[k], None)
                self._raise_out_of_static(self.held[k])
                self.held[k] = None
            elif self.held[k] is None and closing:
                target = self._graspable(k)
                if target is not None:
                    self.attached.pop(target, None)  # taking it out of the basket
                    self._attach(target, self.hand_body[k])
                    self.held[k] = target
        if self.layout.mobile:  # items that came to rest in the basket ride along with it
            for o in self.layout.objects:
                if o.id not in self.attached and self.in_container(o.id, "basket") and \
                        np.linalg.norm(self.data.qvel[self.vadr[o.id]:self.vadr[o.id] + 3]) < 0.05:
                    self._attach(o.id, self.body["basket"])

    def _static_penetration(self, name: str) -> float:
        """How deep (m) a free body sinks into the static world (tables, shelf, floor) at its pose now,
        along a vertical contact normal: pressed down into a surface (a wall pressed sideways the
        solver pushes back out by itself)."""
        m, d = self.model, self.data
        mujoco.mj_fwdPosition(m, d)
        bodies = m.geom_bodyid[d.contact.geom[:d.ncon]]  # (contacts, 2)
        mine = (bodies == self.body[name]).any(axis=1) & (m.body_weldid[bodies] == 0).any(axis=1) \
            & (np.abs(d.contact.frame[:d.ncon, 2]) > 0.7)
        return float(-d.contact.dist[:d.ncon][mine].min()) if mine.any() else 0.0

    def _raise_out_of_static(self, name: str, step: float = 0.005, most: float = 0.15) -> None:
        """Where the hand pressed an object into the static world, the object rests on it as the surface
        would have stopped it: raised in ``step``s (at most ``most``) until it sinks at most JAMMED_M."""
        adr = self.qadr[name]
        for _ in range(int(most / step)):
            if self._static_penetration(name) <= JAMMED_M:
                break
            self.data.qpos[adr + 2] += step
        self.data.qvel[self.vadr[name]:self.vadr[name] + 6] = 0.0

    def _graspable(self, arm: int) -> str | None:
        grip = self.grip_position(arm)
        held = set(self.held)
        best, best_d = None, GRASP_RADIUS
        for name in self.free_ids:
            if name in held:
                continue
            d = np.linalg.norm(self.position(name) - grip)
            if d < best_d:
                best, best_d = name, d
        return best

    # -- queries -----------------------------------------------------------------------------
    def in_container(self, obj_id: str, container_id: str) -> bool:
        c = self.layout.container(container_id)
        p = self.position(obj_id)
        center = self.position(container_id) if container_id in self.body else np.array(c.pos)
        local = p - center
        if c.free:  # the basket turns with whatever carries it
            local = self.data.xmat[self.body[container_id]].reshape(3, 3).T @ local
        hx, hy, hz = c.half
        top = 0.15 if hz <= 0.01 else hz + 0.06  # boards and tables hold stacks; boxes up to their rim
        return abs(local[0]) <= hx + 0.01 and abs(local[1]) <= hy + 0.01 and -0.01 <= local[2] <= top \
            and not (hz > 0.01 and self._resting_above(obj_id, container_id, center[2] + hz - 0.01))

    def _resting_above(self, obj_id: str, container_id: str, height: float) -> bool:
        """Whether an object rests on the static world (a table, the shelf; not the container itself) at
        ``height`` or above: a box holds what is below its rim, and the grocery basket pushed under the
        shelf's lip has the shelf's items over its floor and within its rim's reach, on the shelf all
        the same."""
        m, d = self.model, self.data
        geoms, points = d.contact.geom[:d.ncon], d.contact.pos[:d.ncon]
        bodies = m.geom_bodyid[geoms]  # (contacts, 2)
        # touched from below (a table's underside above a tall item in the basket does not hold it)
        mine = (bodies == self.body[obj_id]).any(axis=1) & (points[:, 2] >= height) \
            & (points[:, 2] < self.position(obj_id)[2] - 0.002)
        others = bodies[mine][bodies[mine] != self.body[obj_id]]
        return bool(((m.body_weldid[others] == 0) & (others != m.body(container_id).id)).any())

    def render(self, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of one camera."""
        self.renderer.update_scene(self.data, camera)
        return self.renderer.render().copy()

    def images(self, cameras=None) -> dict[str, np.ndarray]:
        """{camera: image} of ``cameras`` (default: all of the layout's)."""
        return {c: self.render(c) for c in (self.layout.cameras if cameras is None else cameras)}

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def _rotate(quat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    mujoco.mju_rotVecQuat(out, np.asarray(vec, dtype=np.float64), quat)
    return out
