"""The scripted expert: inverse kinematics on the grip sites, atomic skills, and whole-task plans.

It uses privileged state (true object poses) and writes joint-target actions at 50 Hz, each step
labelled with the atomic skill it belongs to: the skill-segmented demonstrations the policies learn
from, and the oracle high level ("expert human") of the evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .scene import ARM_JOINTS, READY_SETTLE_SECONDS, READY_TOLERANCE, Layout, min_jerk, ready_move
from .tasks import TaskSpec
from .world import CONTROL_HZ, World

DOWN = np.array([0.0, 0.0, -1.0])
HOVER = 0.12          # height above an object before descending
HOME_OFFSET = np.array([0.28, 0.0, 0.32])   # home grip position in the arm base frame


class IKError(RuntimeError):
    pass


CANONICAL_SEED = np.array([0.0, -1.0, 2.0, 0.6, 0.0, 0.0])  # elbow up, wrist unrolled: where home is solved from
WRIST_ROLL = 4  # j5, about the forearm's x axis
# DART drive noise (Expert(drive_noise=)): its correlation time. Only the turn rate is perturbed: noise on
# the forward speed too (0.2 m/s per rad/s) left the base circling its goal, spinning 2.5 turns
DRIVE_NOISE_SECONDS = 0.5
HALF_TURN_MARGIN = 0.3  # rad: a turn's first heading error this close to +-pi is taken clockwise


def solve_ik(world: World, arm: int, target: np.ndarray, yaw: float | None = None,
             seed: np.ndarray | None = None, iters: int = 200) -> np.ndarray:
    """Joint angles that put arm ``arm``'s grip site at ``target`` pointing down (hand x along ``yaw``).

    Damped least squares on a scratch copy of the state, so the simulation is not touched. Pointing
    down needs no wrist roll, so a solution with the roll pinned at its limit is a flip (table bussing
    seed 369: 0 -> -3.1 on the way to a hover, and the whole demo done flipped, with actions 500 of the
    roll's standard deviations off every other demo's); it is solved again with the roll held at 0.
    (The hand's yaw, the last joint, does end at its limit in good solutions.)
    """
    q0 = np.array(seed if seed is not None else world.data.ctrl[world.arm_ctrl[arm]], dtype=np.float64)
    q = _damped_least_squares(world, arm, target, yaw, q0, iters)
    if _roll_flipped(world, arm, q):
        q0[WRIST_ROLL] = 0.0
        q = _damped_least_squares(world, arm, target, yaw, q0, iters, hold_roll=True)
    return q


def _joint_ids(world: World, arm: int) -> list[int]:
    return [world.model.joint(f"{world.arms[arm]}j{i}").id for i in range(1, ARM_JOINTS + 1)]


def _roll_flipped(world: World, arm: int, q: np.ndarray) -> bool:
    lo, hi = world.model.jnt_range[_joint_ids(world, arm)[WRIST_ROLL]]
    return not lo + 1e-6 < q[WRIST_ROLL] < hi - 1e-6


def _damped_least_squares(world: World, arm: int, target: np.ndarray, yaw: float | None, q: np.ndarray,
                          iters: int, hold_roll: bool = False) -> np.ndarray:
    m = world.model
    d = mujoco.MjData(m)
    d.qpos[:] = world.data.qpos
    adr = world.arm_qpos[arm]
    ids = _joint_ids(world, arm)
    dofs = m.jnt_dofadr[ids]
    lo, hi = m.jnt_range[ids].T
    q = q.copy()
    site = world.grip_site[arm]
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    x_goal = None if yaw is None else np.array([np.cos(yaw), np.sin(yaw), 0.0])
    for _ in range(iters):
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[site].reshape(3, 3)
        e_pos = target - d.site_xpos[site]
        e_rot = np.cross(R[:, 2], DOWN)
        if x_goal is not None:
            e_rot = e_rot + np.cross(R[:, 0], x_goal)
        if np.linalg.norm(e_pos) < 1e-3 and np.linalg.norm(e_rot) < 1e-2:
            return q
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        J = np.vstack([jacp[:, dofs], jacr[:, dofs]])
        if hold_roll:
            J[:, WRIST_ROLL] = 0.0
        e = np.concatenate([e_pos, 0.3 * e_rot])
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), e)
        q = np.clip(q + np.clip(dq, -0.3, 0.3), lo, hi)
    if np.linalg.norm(e_pos) > 0.01:
        raise IKError(f"arm {world.arms[arm] or 'arm'} cannot reach {np.round(target, 3)} (off by {np.linalg.norm(e_pos):.3f} m)")
    return q


def arm_base(world: World, arm: int) -> np.ndarray:
    return world.data.xpos[world.model.body(f"{world.arms[arm]}base").id].copy()


def home_target(world: World, arm: int) -> np.ndarray:
    base_id = world.model.body(f"{world.arms[arm]}base").id
    R = world.data.xmat[base_id].reshape(3, 3)
    return world.data.xpos[base_id] + R @ HOME_OFFSET


def home_configuration(world: World, arm: int) -> np.ndarray:
    mujoco.mj_kinematics(world.model, world.data)
    yaw = np.arctan2(*(world.data.xmat[world.model.body(f"{world.arms[arm]}base").id].reshape(3, 3)[[1, 0], 0]))
    return solve_ik(world, arm, home_target(world, arm), yaw=yaw, seed=CANONICAL_SEED)


@dataclass
class Segment:
    label: str
    start: int   # first control step (inclusive)
    end: int     # last control step (exclusive)


class Expert:
    """Drives a World through skills, recording (action, skill) per control step via ``on_step``."""

    def __init__(self, world: World, rng: np.random.Generator | None = None, on_step=None,
                 primitive_prob: float = 0.15, drive_noise: float = 0.0, noise_rng: np.random.Generator | None = None):
        """``drive_noise``: the base executes its drive commands with this much correlated turn-rate noise
        (std, rad/s) while the clean commands are recorded (DART): the demos then show the way back from a
        heading the base overshot."""
        self.w = world
        self.rng = rng or np.random.default_rng(0)
        self.on_step = on_step
        self.primitive_prob = primitive_prob
        if drive_noise < 0:
            raise ValueError(f"drive_noise must be 0 (off) or more, not {drive_noise}")
        self.drive_noise = drive_noise
        self.noise_rng = noise_rng or np.random.default_rng(1)
        self.segments: list[Segment] = []
        self.steps = 0
        self.label = ""
        self._ready: list | None = None  # ready_configuration, once solved

    # -- low-level motion -------------------------------------------------------------------
    def _emit(self, action: np.ndarray, executed: np.ndarray | None = None) -> None:
        """Record ``action`` and step the world with it, or with ``executed`` where that is given."""
        if self.on_step is not None:
            self.on_step(action, self.label)
        self.w.step(action if executed is None else executed)
        self.steps += 1

    def _current(self) -> np.ndarray:
        return self.w.hold_action()

    def move_arm(self, arm: int, q_goal: np.ndarray | None, seconds: float, grip: float | None = None) -> None:
        a0 = self._current()
        off = arm * (ARM_JOINTS + 1)
        q0 = a0[off:off + ARM_JOINTS].copy()
        n = max(1, int(round(seconds * CONTROL_HZ)))
        for s in min_jerk(n):
            a = a0.copy()
            if q_goal is not None:
                a[off:off + ARM_JOINTS] = q0 + s * (q_goal - q0)
            if grip is not None:
                a[off + ARM_JOINTS] = grip
            self._emit(a)

    def reach(self, arm: int, target, seconds: float, yaw: float | None = None, grip: float | None = None) -> None:
        self.move_arm(arm, solve_ik(self.w, arm, np.asarray(target, dtype=np.float64), yaw=yaw), seconds, grip)

    def wait(self, seconds: float) -> None:
        for _ in range(int(round(seconds * CONTROL_HZ))):
            self._emit(self._current())

    # -- skills ----------------------------------------------------------------------------
    def skill(self, label: str):
        expert = self

        class _Segment:
            def __enter__(self):
                expert.label = label
                self.start = expert.steps

            def __exit__(self, *exc):
                if exc[0] is None:
                    expert.segments.append(Segment(label, self.start, expert.steps))
                expert.label = ""
        return _Segment()

    def arm_for(self, pos) -> int:
        if len(self.w.arms) == 1:
            return 0
        bases = [arm_base(self.w, k) for k in range(len(self.w.arms))]
        return int(np.argmin([np.linalg.norm(np.asarray(pos)[:2] - b[:2]) for b in bases]))

    def _grasp_yaw(self, obj_id: str, arm: int) -> float:
        """Hand x along the object's long axis, the turn nearest the arm's current heading."""
        R = self.w.data.xmat[self.w.body[obj_id]].reshape(3, 3)
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        to_obj = self.w.position(obj_id)[:2] - arm_base(self.w, arm)[:2]
        heading = float(np.arctan2(to_obj[1], to_obj[0]))
        return min((yaw, yaw + np.pi, yaw - np.pi), key=lambda y: abs(np.angle(np.exp(1j * (y - heading)))))

    def pick(self, obj_id: str, label: str) -> bool:
        """Move above, descend, close, lift. True if the object is held at the end."""
        arm = self.arm_for(self.w.position(obj_id))
        with self.skill(label):
            p = self.w.position(obj_id).copy()
            yaw = self._grasp_yaw(obj_id, arm)
            self.reach(arm, p + [0, 0, HOVER], 0.9, yaw=yaw, grip=0.0)
            self.reach(arm, p + [0, 0, 0.005], 0.5, yaw=yaw)
            self.move_arm(arm, None, 0.3, grip=1.0)
            self.reach(arm, p + [0, 0, HOVER + 0.03], 0.5, yaw=yaw)
        return self.w.held[arm] == obj_id

    def place(self, obj_id: str, target, label: str, release_height: float = 0.05) -> None:
        arm = self.w.held.index(obj_id) if obj_id in self.w.held else self.arm_for(target)
        with self.skill(label):
            target = np.asarray(target, dtype=np.float64)
            # travel at the height of the higher end, then descend: the carried object does not sweep
            # through its neighbours on the way
            transit = max(self.w.grip_position(arm)[2], target[2] + release_height + 0.08)
            self.reach(arm, [target[0], target[1], transit], 0.8)
            self.reach(arm, target + [0, 0, release_height + 0.08], 0.2)
            self.reach(arm, target + [0, 0, release_height], 0.3)
            self.move_arm(arm, None, 0.25, grip=0.0)
            self.reach(arm, target + [0, 0, release_height + 0.1], 0.4)

    def ready_configuration(self) -> list[np.ndarray]:
        """Each arm's start pose (``home_configuration``: joint angles in the arm's own frame)."""
        if self._ready is None:
            self._ready = [home_configuration(self.w, k) for k in range(len(self.w.arms))]
        return self._ready

    def to_ready(self, label: str = "go back to home position") -> None:
        """Every arm to its start pose in one joint-space minimum-jerk move, grippers open, then a still
        moment: the move the low level's runner scripts before a pick (hirobot_low.policy), so that a
        pick recorded after it starts where the runner starts one."""
        a0 = self._current()
        goal = a0.copy()
        for k, q in enumerate(self.ready_configuration()):
            off = k * (ARM_JOINTS + 1)
            goal[off:off + ARM_JOINTS] = q
            a0[off + ARM_JOINTS] = goal[off + ARM_JOINTS] = 0.0
        with self.skill(label):
            for a in ready_move(a0, goal, CONTROL_HZ):
                self._emit(a)
            self.wait(READY_SETTLE_SECONDS)

    def away_from_ready(self) -> bool:
        """Whether any arm joint is farther than READY_TOLERANCE from its start pose."""
        return any(np.abs(self.w.data.qpos[self.w.arm_qpos[k]] - q).max() > READY_TOLERANCE
                   for k, q in enumerate(self.ready_configuration()))

    def go_home(self, label: str = "go back to home position") -> None:
        with self.skill(label):
            for k in range(len(self.w.arms)):
                self.move_arm(k, home_configuration_now(self.w, k), 1.0, grip=0.0)

    def primitive(self, arm: int) -> None:
        """Sometimes a small corrective motion, as the paper extracts from teleoperation."""
        if self.rng.random() >= self.primitive_prob:
            return
        side = {0: "", 1: "right "}.get(arm, "") if len(self.w.arms) == 1 else ("left " if arm == 0 else "right ")
        choice = self.rng.integers(4)
        grip = self.w.grip_position(arm)
        if choice == 0:
            label, delta = "go higher", [0, 0, 0.06]
        elif choice == 1:
            label, delta = "go lower", [0, 0, -0.04]
        elif choice == 2:
            label, delta = f"move the {side}arm to the left", [0, 0.05, 0]
        else:
            label, delta = f"move the {side}arm to the right", [0, -0.05, 0]
        if len(self.w.arms) == 1:
            label = label.replace("move the arm", "move the arm")
        try:
            q = solve_ik(self.w, arm, grip + np.asarray(delta))
        except IKError:
            return
        with self.skill(label):
            self.move_arm(arm, q, 0.8)

    # -- base ------------------------------------------------------------------------------
    def drive_to(self, goal_xy, goal_yaw: float, label: str) -> None:
        """Turn toward the goal, drive to it, turn to the final heading (nonholonomic base)."""
        noise = 0.0  # executed minus recorded turn rate: an Ornstein-Uhlenbeck process
        keep = np.exp(-1.0 / (CONTROL_HZ * DRIVE_NOISE_SECONDS))
        scale = self.drive_noise * np.sqrt(1 - keep ** 2)
        with self.skill(label):
            for phase in ("turn", "drive", "face"):
                turned = None  # the heading error a turn phase acted on last
                for _ in range(int(6 * CONTROL_HZ)):
                    x, y, yaw = self.w.base_pose()
                    d = np.asarray(goal_xy) - [x, y]
                    dist = np.linalg.norm(d)
                    heading = np.arctan2(d[1], d[0]) if phase != "face" else goal_yaw
                    if phase == "drive" and dist > 0.02:
                        heading = np.arctan2(d[1], d[0])
                    err = float(np.angle(np.exp(1j * (heading - yaw))))
                    if phase == "drive" and dist < 0.1:
                        # back up or go ahead without turning around at the very end
                        err = float(np.angle(np.exp(1j * (goal_yaw - yaw)))) if dist < 0.02 else err
                    if phase != "drive":
                        if turned is None and abs(err) > np.pi - HALF_TURN_MARGIN:
                            # a half turn goes clockwise, as it does from the clean start: which way the
                            # error wraps there is a hair's breadth, and drive noise must not flip it
                            err = -abs(err)
                        elif turned is not None and abs(err - turned) > np.pi:  # a turn goes on the way it started
                            err += 2 * np.pi * np.sign(turned - err)
                        turned = err
                    v = 0.0
                    if phase == "drive":
                        v = np.clip(2.0 * dist * np.cos(err), -0.5, 0.5)
                        if dist < 0.01:
                            break
                    elif abs(err) < 0.01:
                        break
                    a = self._current()
                    a[-2:] = [v, np.clip(3.0 * err, -1.5, 1.5)]
                    executed = None
                    if self.drive_noise:
                        noise = keep * noise + scale * self.noise_rng.standard_normal()
                        executed = a.copy()
                        executed[-1] += noise
                    self._emit(a, executed)
            self.wait(0.1)


def home_configuration_now(world: World, arm: int) -> np.ndarray:
    """Home joint angles for the arm where its base is now (the base may have moved)."""
    base_id = world.model.body(f"{world.arms[arm]}base").id
    yaw = float(np.arctan2(*(world.data.xmat[base_id].reshape(3, 3)[[1, 0], 0])))
    try:
        return solve_ik(world, arm, home_target(world, arm), yaw=yaw, seed=world.data.ctrl[world.arm_ctrl[arm]].copy())
    except IKError:  # from a contorted pose, start over from the canonical seed
        return solve_ik(world, arm, home_target(world, arm), yaw=yaw, seed=CANONICAL_SEED)


# --- whole tasks ---------------------------------------------------------------------------------
def pick_label(layout: Layout, obj_id: str) -> str:
    o = layout.object(obj_id)
    if layout.domain == "sandwich" and o.kind == "bread":
        return "pick up one slice of bread"
    return f"pick up the {o.kind}" if layout.domain != "table_bussing" else f"pick up the {o.color} {o.kind}"


def place_label(layout: Layout, obj_id: str, dest: str, first_bread: bool = True) -> str:
    o = layout.object(obj_id)
    if layout.domain == "table_bussing":
        return f"put the {o.kind} in the {'trash bin' if dest == 'trash_bin' else 'bussing box'}"
    if layout.domain == "sandwich":
        if o.kind == "bread":
            return "put the bread on the cutting board" if first_bread else "put the bread on top"
        return f"put the {o.kind} on the bread"
    return f"put the {o.kind} in the basket"


BASKET_SLOTS = [(-0.05, -0.07), (-0.05, 0.07), (0.05, -0.07), (0.05, 0.07), (0.0, 0.0), (-0.05, 0.0), (0.05, 0.0)]
SHELF_STOP = (0.74, 0.0, 0.0)     # base pose in front of the shelf
TABLE_STOP = (-0.47, 0.0, np.pi)  # base pose at the checkout table
BASKET_PICK, BASKET_PUT = "pick up the basket", "put the basket on the table"  # the grocery checkout
DRIVE_STOPS = {"go to the shelf": SHELF_STOP, "go to the table": TABLE_STOP}  # drive command -> where it ends
SKILL_STOPS = {BASKET_PICK: TABLE_STOP, BASKET_PUT: TABLE_STOP}  # skills done at one stop only -> that stop


STOP_TOLERANCE_M, STOP_TOLERANCE_RAD = 0.05, 0.1  # how near a stop a drive there is done


def base_at(world: World, stop, tolerance_m: float = STOP_TOLERANCE_M, tolerance_rad: float = STOP_TOLERANCE_RAD) -> bool:
    """Whether the mobile base stands at a stop pose (x, y, yaw): where a drive there is done."""
    return bool(pose_at(world.base_pose(), stop, tolerance_m, tolerance_rad))


def arrival_pose(stop, rng: np.random.Generator) -> np.ndarray:
    """A base pose (x, y, yaw) where a drive to ``stop`` may end: uniform within base_at's tolerance."""
    r, angle = STOP_TOLERANCE_M * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    return np.array([stop[0] + r * np.cos(angle), stop[1] + r * np.sin(angle),
                     stop[2] + rng.uniform(-STOP_TOLERANCE_RAD, STOP_TOLERANCE_RAD)], np.float32)


def pose_at(pose, stop, tolerance_m: float = STOP_TOLERANCE_M, tolerance_rad: float = STOP_TOLERANCE_RAD):
    """base_at for base poses (..., 3) as x, y, yaw (a recorded demo's state[..., -3:]): bool (...)."""
    pose = np.asarray(pose)
    return (np.hypot(pose[..., 0] - stop[0], pose[..., 1] - stop[1]) < tolerance_m) & \
        (np.abs(np.angle(np.exp(1j * (pose[..., 2] - stop[2])))) < tolerance_rad)


HOME_STEP = ("go back to home position", "home")


def plan(layout: Layout, spec: TaskSpec) -> list[tuple]:
    """The oracle's skill sequence for a task: [(label, kind, args...)], kinds pick/place/drive/home.
    Needs only the layout, so language generation can plan without a simulation."""
    steps = []
    if layout.domain == "grocery":
        steps.append(("go to the shelf", "drive", DRIVE_STOPS["go to the shelf"]))
    first_bread = True
    for obj_id, dest in spec.targets.items():
        if obj_id == "basket":
            steps.append(("go to the table", "drive", DRIVE_STOPS["go to the table"]))
            steps.append((BASKET_PICK, "pick", obj_id))
            steps.append((BASKET_PUT, "place", obj_id, dest))
            continue
        steps.append((pick_label(layout, obj_id), "pick", obj_id))
        steps.append((place_label(layout, obj_id, dest, first_bread), "place", obj_id, dest))
        if layout.object(obj_id).kind == "bread":
            first_bread = False
    steps.append(HOME_STEP)
    return steps


def shuffled_plan(steps: list, rng: np.random.Generator) -> list:
    """``plan``'s steps with each run of independent (pick, place) pairs in a random order; bread and the
    basket keep their places (a sandwich starts and ends with bread, the basket follows the shopping).
    Demos in the plan's order always take the farthest object first, while a high level may ask for any."""
    out, run = [], []

    def flush():
        for i in rng.permutation(len(run)):
            out.extend(run[i])
        run.clear()

    i = 0
    while i < len(steps):
        step = steps[i]
        if step[1] == "pick" and i + 1 < len(steps) and steps[i + 1][1] == "place" and step[2] != "basket" \
                and "bread" not in step[0]:
            run.append([step, steps[i + 1]])
            i += 2
            continue
        flush()
        out.append(step)
        i += 1
    flush()
    return out


def place_target(world: World, obj_id: str, dest: str, stack: list) -> tuple[np.ndarray, float]:
    """Where to release an object over its destination, and from what height above it."""
    c = world.layout.container(dest)
    center = world.position(dest).copy() if dest in world.body else np.array(c.pos, dtype=np.float64)
    if dest == "cutting_board":  # stack: bread, fillings, bread
        top = center[2] + 2 * c.half[2] + sum(2 * world.layout.object(o).kind_info.half_height for o in stack)
        return np.array([center[0], center[1], top + world.layout.object(obj_id).kind_info.half_height]), 0.02
    if obj_id == "basket":
        return center + [0.0, 0.0, 0.0], 0.03
    if dest == "basket":  # set each item down in its own spot, low, so tall items stay in
        slot = BASKET_SLOTS[sum(world.in_container(o.id, "basket") for o in world.layout.objects) % len(BASKET_SLOTS)]
        R = world.data.xmat[world.body["basket"]].reshape(3, 3)
        half = world.layout.object(obj_id).kind_info.half_height
        return center + R @ np.array([slot[0], slot[1], 0.0]) + [0.0, 0.0, half + 0.01], 0.0
    return center + [0.0, 0.0, c.half[2]], 0.04


def run_step(expert: Expert, step: tuple, spec: TaskSpec, stack: list) -> bool:
    """Execute one plan step; False if it failed (object not grasped, unreachable)."""
    label, kind = step[0], step[1]
    w = expert.w
    try:
        if kind == "drive":
            x, y, yaw = step[2]
            expert.drive_to((x, y), yaw, label)
        elif kind == "home":
            expert.go_home(label)
        elif kind == "pick":
            ok = expert.pick(step[2], label)
            if ok:
                expert.primitive(w.held.index(step[2]))
            return ok
        elif kind == "place":
            obj_id, dest = step[2], step[3]
            target, height = place_target(w, obj_id, dest, stack)
            expert.place(obj_id, target, label, height)
            if dest == "cutting_board":
                stack.append(obj_id)
    except IKError:
        return False
    return True


def run_task(world: World, spec: TaskSpec, rng=None, on_step=None, primitive_prob: float = 0.15,
             start: int = 0, stop: int | None = None, stack: list | None = None, order_rng=None,
             ready_before_picks: bool = False, drive_noise: float = 0.0, noise_rng=None,
             ready_before_drives: bool = False) -> Expert:
    """Run the oracle plan's steps ``start``..``stop`` (default: to the end) from whatever state the
    world is in, retrying a failed grasp once. ``stack``: what is on the cutting board (updated).
    ``order_rng``: the plan in a random order of its objects (``shuffled_plan``). ``ready_before_picks``:
    a pick (or its retry) that finds an arm away from the start pose is preceded by ``to_ready``, labelled
    "go back to home position", as the low level's runner does it; else only an episode's first pick
    starts there, and in sandwich that is always the left slice of bread. ``ready_before_drives``: a drive
    too (without it the drive back to the table starts wherever the last put left the arm, and a
    policy's drive after a missed pick from wherever that left it). ``drive_noise``, ``noise_rng``:
    the base's drives executed noisily (Expert). Returns the expert."""
    expert = Expert(world, rng, on_step, primitive_prob, drive_noise, noise_rng)
    stack = [] if stack is None else stack
    steps = plan(world.layout, spec)
    if order_rng is not None:
        steps = shuffled_plan(steps, order_rng)
    for step in steps[start:stop]:
        for _ in range(2 if step[1] == "pick" else 1):
            if (ready_before_picks and step[1] == "pick" or ready_before_drives and step[1] == "drive") \
                    and expert.away_from_ready():
                expert.to_ready()
            if run_step(expert, step, spec, stack):
                break
    return expert
