"""Hand-written MJCF for the three domains, generated from a seeded layout.

Robots are kinematic shells (no collisions, gravity-compensated, position actuators): objects collide
with the table, containers and each other, and are grasped by attachment (see world.py). That keeps
the scripted expert reliable and the physics cheap, and leaves the hard part, choosing and reaching
the right object, to the policies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .catalog import CATALOG, COLORS, ObjectKind, kinds

DOMAINS = ("table_bussing", "sandwich", "grocery")
IMAGE_SIZE = 224
ARM_JOINTS = 6
# the move to the start pose before a pick (expert.Expert.to_ready; the low level's runner scripts the
# same): the expert's own go-home time, then a still moment; a joint farther than the tolerance (rad) is away
READY_SECONDS, READY_SETTLE_SECONDS, READY_TOLERANCE = 1.0, 0.2, 0.05


def min_jerk(n: int, dtype=np.float64) -> np.ndarray:
    """(n,) the minimum-jerk progress 0 -> 1 at steps 1..n: the expert's joint moves and the runner's
    scripted move to the start pose both use it, so a recorded move and a scripted one match."""
    tau = np.arange(1, n + 1, dtype=dtype) / n
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5


def ready_move(start: np.ndarray, goal: np.ndarray, control_hz: int) -> np.ndarray:
    """(n, D) the move to the start pose before a pick, in ``start``'s dtype: minimum-jerk steps from
    ``start`` to ``goal`` (both (D,)) over READY_SECONDS. The expert records it (Expert.to_ready) and the
    low level's runner scripts it, both from here, so a recorded move and a scripted one are the same rows."""
    s = min_jerk(max(1, round(READY_SECONDS * control_hz)), start.dtype)[:, None]
    return start + s * (goal - start)


def arm_joint_dims(arm: int) -> list[int]:
    """Where arm ``arm``'s joints sit in a joint state or action (World.state's layout: per arm its
    joints, then its gripper; the mobile base after the arms)."""
    return list(range(arm * (ARM_JOINTS + 1), arm * (ARM_JOINTS + 1) + ARM_JOINTS))


def state_layout(state_dim: int) -> tuple[int, bool]:
    """(arms, mobile base?) of a joint state of ``state_dim`` dims (World.state's layout)."""
    arms, rest = divmod(state_dim, ARM_JOINTS + 1)
    if rest not in (0, 3):
        raise ValueError(f"a joint state of {state_dim} dims is not {ARM_JOINTS + 1} per arm plus an optional base x, y, yaw")
    return arms, rest == 3


def base_dims(arms: int) -> list[int]:
    """Where the mobile base's x, y, yaw sit in a joint state with ``arms`` arms (World.state's layout)."""
    return list(range(arms * (ARM_JOINTS + 1), arms * (ARM_JOINTS + 1) + 3))


def to_base_frame(x, y, pose):
    """World x, y -> the frame of a mobile base standing at ``pose`` (x, y, yaw): x ahead, y to its left."""
    bx, by, yaw = pose
    dx, dy = x - bx, y - by
    return np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy


def from_base_frame(x, y, pose):
    """to_base_frame's inverse: x, y in the frame of a base at ``pose`` -> world x, y."""
    bx, by, yaw = pose
    return bx + np.cos(yaw) * x - np.sin(yaw) * y, by + np.sin(yaw) * x + np.cos(yaw) * y


def gripper_dims(arms: int) -> list[int]:
    """Where each of ``arms`` arms' gripper sits in a joint state or action (World.state's layout)."""
    return [a * (ARM_JOINTS + 1) + ARM_JOINTS for a in range(arms)]


@dataclass
class ObjectSpec:
    id: str              # body name, e.g. "obj3"
    kind: str            # catalog name
    color: str
    pos: tuple           # initial position (x, y, z)
    yaw: float = 0.0

    @property
    def kind_info(self) -> ObjectKind:
        return CATALOG[self.kind]

    @property
    def label(self) -> str:
        return f"{self.color} {self.kind}"


@dataclass
class ContainerSpec:
    id: str              # body name
    label: str           # "bussing box", "trash bin", "basket", "cutting board", "table"
    pos: tuple           # center of the floor, world frame (or base frame for the basket)
    half: tuple          # inner half extents (x, y) and wall height
    color: str
    free: bool = False   # a free body (the basket), not part of the static world


@dataclass
class Layout:
    domain: str
    seed: int
    arms: list           # arm prefixes, e.g. ["left_", "right_"]
    cameras: list        # camera names
    objects: list = field(default_factory=list)
    containers: list = field(default_factory=list)
    mobile: bool = False

    def object(self, obj_id: str) -> ObjectSpec:
        return next(o for o in self.objects if o.id == obj_id)

    def container(self, cid: str) -> ContainerSpec:
        return next(c for c in self.containers if c.id == cid)

    def containers_ids(self) -> set[str]:
        return {c.id for c in self.containers}


# --- layouts ------------------------------------------------------------------------------------
def _place(rng, n, xlim, ylim, min_dist, taken=()):
    points = list(taken)
    out = []
    for _ in range(n):
        for _ in range(500):
            p = (rng.uniform(*xlim), rng.uniform(*ylim))
            if all(np.hypot(p[0] - q[0], p[1] - q[1]) >= min_dist for q in points):
                points.append(p)
                out.append(p)
                break
        else:
            raise RuntimeError("could not place objects without overlap; widen the area")
    return out


def sample_layout(domain: str, seed: int) -> Layout:
    """A randomized scene: which objects, their colors and poses. Same (domain, seed), same scene."""
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; choose one of {', '.join(DOMAINS)}")
    rng = np.random.default_rng([DOMAINS.index(domain), seed])
    if domain == "table_bussing":
        lay = Layout(domain, seed, arms=[""], cameras=["shoulder", "wrist", "front"])
        lay.containers = [ContainerSpec("bussing_box", "bussing box", (0.18, 0.42, 0.0), (0.1, 0.08, 0.07), "blue"),
                          ContainerSpec("trash_bin", "trash bin", (0.18, -0.42, 0.0), (0.08, 0.08, 0.1), "black")]
        n_trash, n_dish = rng.integers(1, 4), rng.integers(1, 4)
        chosen = list(rng.choice(kinds(domain, "trash"), n_trash, replace=False)) + \
            list(rng.choice(kinds(domain, "dish") + kinds(domain, "utensil"), n_dish, replace=False))
        spots = _place(rng, len(chosen), (0.3, 0.55), (-0.25, 0.25), 0.11)
    elif domain == "sandwich":
        lay = Layout(domain, seed, arms=["left_", "right_"], cameras=["base", "left_wrist", "right_wrist"])
        lay.containers = [ContainerSpec("cutting_board", "cutting board", (0.42, 0.0, 0.0), (0.06, 0.06, 0.01), "brown")]
        ingredients = list(rng.choice(kinds(domain, "ingredient"), rng.integers(4, 7), replace=False))
        chosen = [CATALOG["bread"], CATALOG["bread"]] + ingredients
        left = _place(rng, (len(chosen) + 1) // 2, (0.28, 0.52), (0.14, 0.36), 0.11)
        right = _place(rng, len(chosen) // 2, (0.28, 0.52), (-0.36, -0.14), 0.11)
        spots = [p for pair in zip(left, right) for p in pair] + left[len(right):]
    else:
        lay = Layout(domain, seed, arms=["left_", "right_"], cameras=["base", "left_wrist", "right_wrist"], mobile=True)
        # the shelf is 1.2 m ahead of the start, the checkout table 0.9 m behind; the basket rides on the base
        lay.containers = [ContainerSpec("basket", "basket", (0.3, 0.0, 0.201), (0.1, 0.13, 0.07), "orange", free=True),
                          ContainerSpec("table", "table", (-0.95, 0.0, 0.3), (0.25, 0.3, 0.0), "beige")]
        n = rng.integers(4, 7)
        chosen = list(rng.choice(kinds(domain), n, replace=False))
        ys = np.linspace(-0.3, 0.3, n) + rng.uniform(-0.015, 0.015, n)
        spots = [(1.24 + rng.uniform(-0.02, 0.02), y) for y in rng.permutation(ys)]
    colors = [str(rng.choice(k.colors)) for k in chosen]
    for i, (k, c, p) in enumerate(zip(chosen, colors, spots)):
        z = (0.3 if domain == "grocery" else 0.0) + k.half_height + 0.001
        yaw = float(rng.uniform(-0.6, 0.6)) if k.shape == "box" else 0.0
        lay.objects.append(ObjectSpec(f"obj{i}", k.name, c, (float(p[0]), float(p[1]), z), yaw))
    return lay


# --- MJCF -----------------------------------------------------------------------------------------
def _rgba(color: str, alpha: float = 1.0) -> str:
    r, g, b = COLORS[color]
    return f"{r} {g} {b} {alpha}"


ROBOT = 'contype="0" conaffinity="0"'


def arm_xml(prefix: str, pos, yaw: float = 0.0, wrist_camera: str | None = None) -> str:
    """A 6-DoF arm (yaw, 3 pitch joints, roll, hand rotation) with a parallel gripper; reach ~0.7 m."""
    # beside the hand, looking along the approach direction, tilted toward the fingertips
    cam = (f'<camera name="{wrist_camera}" pos="0.045 0 0.0" xyaxes="0 1 0 0.95 0 0.3" fovy="80"/>'
           if wrist_camera else "")
    return f"""
    <body name="{prefix}base" pos="{pos[0]} {pos[1]} {pos[2]}" euler="0 0 {yaw}" gravcomp="1">
      <geom type="cylinder" size="0.06 0.05" pos="0 0 0.05" rgba="0.25 0.25 0.3 1" {ROBOT}/>
      <body name="{prefix}link1" pos="0 0 0.1" gravcomp="1">
        <joint name="{prefix}j1" axis="0 0 1" range="-3.1 3.1" damping="2"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.08" size="0.04" rgba="0.8 0.8 0.82 1" {ROBOT}/>
        <body name="{prefix}link2" pos="0 0 0.08" gravcomp="1">
          <joint name="{prefix}j2" axis="0 1 0" range="-2.2 1.6" damping="2"/>
          <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.035" rgba="0.8 0.8 0.82 1" {ROBOT}/>
          <body name="{prefix}link3" pos="0.3 0 0" gravcomp="1">
            <joint name="{prefix}j3" axis="0 1 0" range="-2.7 2.7" damping="2"/>
            <geom type="capsule" fromto="0 0 0 0.27 0 0" size="0.03" rgba="0.8 0.8 0.82 1" {ROBOT}/>
            <body name="{prefix}link4" pos="0.27 0 0" gravcomp="1">
              <joint name="{prefix}j4" axis="0 1 0" range="-2.7 2.7" damping="1"/>
              <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.025" rgba="0.3 0.3 0.35 1" {ROBOT}/>
              <body name="{prefix}link5" pos="0.05 0 0" gravcomp="1">
                <joint name="{prefix}j5" axis="1 0 0" range="-3.1 3.1" damping="1"/>
                <geom type="cylinder" fromto="0 0 0 0.03 0 0" size="0.022" rgba="0.3 0.3 0.35 1" {ROBOT}/>
                <body name="{prefix}hand" pos="0.03 0 0" euler="0 90 0" gravcomp="1">
                  <joint name="{prefix}j6" axis="0 0 1" range="-3.1 3.1" damping="1"/>
                  <geom type="box" size="0.02 0.05 0.015" rgba="0.2 0.2 0.25 1" {ROBOT}/>
                  <site name="{prefix}grip" pos="0 0 0.075" size="0.008" rgba="1 0 0 0"/>
                  {cam}
                  <body name="{prefix}finger_l" pos="0 0.005 0.05" gravcomp="1">
                    <joint name="{prefix}finger_l" type="slide" axis="0 1 0" range="0 0.04" damping="1"/>
                    <geom type="box" size="0.008 0.005 0.03" pos="0 0 0" rgba="0.15 0.15 0.15 1" {ROBOT}/>
                  </body>
                  <body name="{prefix}finger_r" pos="0 -0.005 0.05" gravcomp="1">
                    <joint name="{prefix}finger_r" type="slide" axis="0 -1 0" range="0 0.04" damping="1"/>
                    <geom type="box" size="0.008 0.005 0.03" pos="0 0 0" rgba="0.15 0.15 0.15 1" {ROBOT}/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def arm_actuators(prefix: str) -> str:
    joints = "".join(f'<position name="{prefix}a{i}" joint="{prefix}j{i}" kp="400" kv="30" ctrlrange="-3.1 3.1"/>'
                     for i in range(1, ARM_JOINTS + 1))
    return joints + f'<position name="{prefix}gripper" joint="{prefix}finger_l" kp="200" kv="5" ctrlrange="0 0.04"/>'


def _container_xml(c: ContainerSpec) -> str:
    hx, hy, hz = c.half
    t = 0.006
    if hz <= 0.01:  # a flat board or a table top
        return (f'<body name="{c.id}" pos="{c.pos[0]} {c.pos[1]} {c.pos[2]}">'
                f'<geom type="box" size="{hx} {hy} {max(hz, 0.005)}" pos="0 0 {max(hz, 0.005) - 0.005}" rgba="{_rgba(c.color)}"/></body>')
    walls = [(0, 0, t / 2, hx + t, hy + t, t / 2), (hx + t / 2, 0, hz / 2, t / 2, hy + t, hz / 2),
             (-hx - t / 2, 0, hz / 2, t / 2, hy + t, hz / 2), (0, hy + t / 2, hz / 2, hx, t / 2, hz / 2),
             (0, -hy - t / 2, hz / 2, hx, t / 2, hz / 2)]
    geoms = "".join(f'<geom type="box" pos="{x} {y} {z}" size="{a} {b} {h}" rgba="{_rgba(c.color)}" mass="0.2"/>'
                    for x, y, z, a, b, h in walls)
    joint = "<freejoint/>" if c.free else ""
    return f'<body name="{c.id}" pos="{c.pos[0]} {c.pos[1]} {c.pos[2]}">{joint}{geoms}</body>'


# Spoon, fork and chopsticks share one collision box (one grasp): what tells them apart is drawn
# on top, massless and without contacts, so the physics is that of the plain box.
_LOOKS = {  # (MJCF type, half-sizes, position in the body)
    "spoon": [("box", (0.04, 0.005, 0.006), (-0.02, 0, -0.002)), ("ellipsoid", (0.022, 0.016, 0.007), (0.035, 0, -0.001))],
    "fork": [("box", (0.035, 0.005, 0.006), (-0.025, 0, -0.002)), ("box", (0.005, 0.015, 0.006), (0.013, 0, -0.002)),
             *[("box", (0.022, 0.003, 0.006), (0.04, y, -0.002)) for y in (-0.012, 0.0, 0.012)]],
    "chopsticks": [("box", (0.07, 0.004, 0.007), (0, y, -0.001)) for y in (-0.008, 0.008)],
}


def _object_xml(o: ObjectSpec) -> str:
    k = o.kind_info
    size = " ".join(str(s) for s in k.size)
    looks = _LOOKS.get(k.name, [])
    # a kind with a drawn look hides its box (alpha 0) behind it
    alpha = 0.0 if looks else 1.0
    drawn = "".join(f'<geom type="{t}" size="{" ".join(map(str, sz))}" pos="{" ".join(map(str, pos))}" '
                    f'rgba="{_rgba(o.color)}" mass="0" contype="0" conaffinity="0"/>' for t, sz, pos in looks)
    return (f'<body name="{o.id}" pos="{o.pos[0]} {o.pos[1]} {o.pos[2]}" euler="0 0 {o.yaw}"><freejoint/>'
            f'<geom type="{k.shape}" size="{size}" rgba="{_rgba(o.color, alpha)}" mass="0.05" friction="1 0.01 0.001" '
            f'condim="4"/>{drawn}</body>')


@dataclass(frozen=True)
class FixedCamera:
    """A camera fixed in the robot's frame (the world for the table domains, the mobile base for
    grocery): MuJoCo's pos / xyaxes / fovy."""
    name: str
    pos: tuple
    xyaxes: tuple
    fovy: float


# cameras fixed relative to the robot, so a point in the robot frame has one pixel. Table bussing's
# shoulder camera looks past the arm, which hides objects at home; its front camera faces the robot
# across the table and sees every object unoccluded (both policies use it)
FIXED_CAMERAS = {
    "table_bussing": (FixedCamera("shoulder", (-0.35, 0.0, 0.75), (0, -1, 0, 0.75, 0, 0.66), 70.0),
                      FixedCamera("front", (0.85, 0.0, 0.7), (0, 1, 0, -0.7, 0, 0.55), 58.0)),
    "sandwich": (FixedCamera("base", (-0.2, 0.0, 0.8), (0, -1, 0, 0.8, 0, 0.6), 70.0),),
    "grocery": (FixedCamera("base", (-0.25, 0.0, 0.9), (0, -1, 0, 0.75, 0, 0.66), 75.0),),
}


def _camera_xml(cam: FixedCamera) -> str:
    return (f'<camera name="{cam.name}" pos="{" ".join(map(str, cam.pos))}" '
            f'xyaxes="{" ".join(map(str, cam.xyaxes))}" fovy="{cam.fovy:g}"/>')


def fixed_camera(domain: str, name: str) -> FixedCamera | None:
    return next((c for c in FIXED_CAMERAS[domain] if c.name == name), None)


def project_to_camera(cam: FixedCamera, xyz) -> np.ndarray | None:
    """Robot-frame point (3,) -> where it appears in a fixed camera, as (x, y) in [-1, 1] (x to the
    right, y down, image edges at +-1); None if it is behind the camera."""
    x_axis, y_axis = np.array(cam.xyaxes[:3], float), np.array(cam.xyaxes[3:], float)
    x_axis /= np.linalg.norm(x_axis)
    y_axis -= x_axis * (x_axis @ y_axis)
    y_axis /= np.linalg.norm(y_axis)
    return project_point(cam.pos, np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1), cam.fovy, xyz)


def project_point(cam_pos, cam_rot, fovy: float, xyz) -> np.ndarray | None:
    """A point (3,) -> its image position as in ``project_to_camera``, for a camera at ``cam_pos`` (3,)
    whose rotation ``cam_rot`` (3, 3) has MuJoCo's columns: image right, image up, backward."""
    rot = np.asarray(cam_rot, float)
    rel = np.asarray(xyz, float) - np.asarray(cam_pos, float)
    depth = -(rel @ rot[:, 2])  # MuJoCo cameras look along -z
    if depth <= 1e-6:
        return None
    scale = np.tan(np.radians(fovy) / 2) * depth
    return np.array([(rel @ rot[:, 0]) / scale, -(rel @ rot[:, 1]) / scale])


def scene_xml(lay: Layout) -> str:
    objects = "".join(_object_xml(o) for o in lay.objects)
    static = "".join(_container_xml(c) for c in lay.containers if not c.free)
    free = "".join(_container_xml(c) for c in lay.containers if c.free)
    if lay.domain == "table_bussing":
        robot = arm_xml("", (0, 0, 0), wrist_camera="wrist")
        actuators = arm_actuators("")
        cameras = "".join(_camera_xml(c) for c in FIXED_CAMERAS[lay.domain])
        extra = ""
    elif lay.domain == "sandwich":
        robot = arm_xml("left_", (0, 0.25, 0), wrist_camera="left_wrist") + arm_xml("right_", (0, -0.25, 0), wrist_camera="right_wrist")
        actuators = arm_actuators("left_") + arm_actuators("right_")
        cameras = _camera_xml(FIXED_CAMERAS[lay.domain][0])
        extra = ""
    else:
        arms = arm_xml("left_", (0.0, 0.22, 0.2), wrist_camera="left_wrist") + arm_xml("right_", (0.0, -0.22, 0.2), wrist_camera="right_wrist")
        robot = f"""
    <body name="mobile_base" pos="0 0 0" gravcomp="1">
      <joint name="base_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom type="box" size="0.25 0.3 0.1" pos="0 0 0.1" rgba="0.3 0.3 0.35 1" {ROBOT}/>
      {_camera_xml(FIXED_CAMERAS[lay.domain][0])}
      {arms}
    </body>"""
        actuators = arm_actuators("left_") + arm_actuators("right_")
        cameras = ""
        extra = ('<body name="shelf" pos="1.3 0 0">'
                 '<geom type="box" size="0.12 0.4 0.01" pos="0 0 0.29" rgba="0.6 0.45 0.3 1"/>'
                 '<geom type="box" size="0.02 0.4 0.4" pos="0.14 0 0.4" rgba="0.6 0.45 0.3 1"/>'
                 '<geom type="box" size="0.12 0.02 0.15" pos="0 0.4 0.15" rgba="0.6 0.45 0.3 1"/>'
                 '<geom type="box" size="0.12 0.02 0.15" pos="0 -0.4 0.15" rgba="0.6 0.45 0.3 1"/></body>'
                 '<body name="table_legs" pos="-0.95 0 0">'
                 # drawn as a block, standing on four legs: the basket rides 16 cm past the base's front,
                 # under the table top at the checkout stop, where a solid block would jam it when let go
                 '<geom type="box" size="0.24 0.29 0.145" pos="0 0 0.145" rgba="0.75 0.65 0.5 1" contype="0" conaffinity="0"/>'
                 + "".join(f'<geom type="box" size="0.02 0.02 0.145" pos="{x} {y} 0.145" rgba="0 0 0 0"/>'
                           for x in (-0.2, 0.2) for y in (-0.26, 0.26)) + '</body>')
    equalities = "".join(f'<joint joint1="{p}finger_r" joint2="{p}finger_l"/>' for p in lay.arms)
    return f"""<mujoco model="hirobot_{lay.domain}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{IMAGE_SIZE}" offheight="{IMAGE_SIZE}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/></visual>
  <worldbody>
    <light pos="0.3 0 2.5" dir="0 0 -1" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.82 0.8 0.76 1"/>
    {cameras}{robot}{static}{extra}{free}{objects}
  </worldbody>
  <equality>{equalities}</equality>
  <actuator>{actuators}</actuator>
</mujoco>"""
