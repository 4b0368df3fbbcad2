"""Demonstration episodes: record the expert into a bag, load bags back as arrays, iterate a demo set.

An episode is a bag (the recorder's format) with
  /hirobot/camera/<cam>/image_raw  sensor_msgs/Image, 10 Hz
  /hirobot/joint_states            sensor_msgs/JointState, 50 Hz (the state vector, see world.py)
  /hirobot/expert_action           hirobot_msgs/ActionChunk with horizon 1, 50 Hz: the action executed
  /hirobot/command                 hirobot_msgs/Command at the start of each skill segment
  /hirobot/episode_status          hirobot_msgs/EpisodeStatus, 2 Hz
and in metadata.yaml custom_data: domain, seed, task (JSON spec), segments (JSON), success, progress.
"""

from __future__ import annotations

import json
import os
import pathlib
import zipfile
from dataclasses import dataclass

import numpy as np

from hirobot_common import topics
from hirobot_common.bag import BagReader, BagWriter

from .tasks import TaskSpec, make_task, score_world, tasks_for
from .world import CONTROL_HZ, World

T0_NS = 1_700_000_000 * 10**9   # episodes start at a fixed wall-clock origin
STEP_NS = 10**9 // CONTROL_HZ
IMAGE_EVERY = 5                 # 50 Hz control, 10 Hz cameras
STATUS_EVERY = 25
EXPERT_ACTION = "/hirobot/expert_action"
CACHE_VERSION = 2  # 2: compressed (_save_npz)


def episode_name(domain: str, seed: int) -> str:
    return f"{domain}_{seed:05d}"


def record_episode(domain: str, seed: int, out_dir: str | os.PathLike, task: str | None = None,
                   compression: str = "zstd", primitive_prob: float = 0.15, prelude=None,
                   shuffle_order: bool = False, ready_before_picks: bool = False, drive_noise: float = 0.0,
                   ready_before_drives: bool = False) -> dict:
    """Run the expert on (domain, seed, task) and write the episode bag. Returns its summary.
    ``shuffle_order``: the objects in a random order (seeded by ``seed``), not the plan's farthest first.
    ``ready_before_picks``: every pick starts from the start pose, as the low level's runner starts one
    (``run_task``), and with ``ready_before_drives`` every drive too. ``drive_noise``: the base's drives
    executed noisily, the clean commands recorded (DART; ``Expert``; seeded by ``seed``).

    ``prelude(world, spec) -> (plan step, cutting-board stack, note)`` runs first, unrecorded (e.g. a
    policy acting for a while, for DAgger-style recovery demos); the expert records from the state it
    leaves, resuming the plan at that step, and ``note`` goes into the metadata as ``prelude``."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image, JointState

    from hirobot_msgs.msg import ActionChunk, Command, EpisodeStatus

    from .expert import run_task

    world = World(domain, seed)
    names = tasks_for(world.layout)
    task = task or names[seed % len(names)]
    spec = make_task(world.layout, task)
    start, stack, note = prelude(world, spec) if prelude is not None else (0, [], "")
    path = pathlib.Path(out_dir) / episode_name(domain, seed)
    tmp = path.with_name(path.name + ".partial")
    writer = BagWriter(tmp, compression=compression, overwrite=True, file_name=f"{path.name}_0.mcap",
                       flush_period=float("inf"))
    qos = [{"history": "keep_last", "depth": 10, "reliability": "reliable", "durability": "volatile"}]
    for cam in world.layout.cameras:
        writer.add_topic(topics.camera(cam), "sensor_msgs/msg/Image", qos)
    for name, type_name in ((topics.JOINT_STATES, "sensor_msgs/msg/JointState"),
                            (EXPERT_ACTION, "hirobot_msgs/msg/ActionChunk"),
                            (topics.COMMAND, "hirobot_msgs/msg/Command"),
                            (topics.EPISODE_STATUS, "hirobot_msgs/msg/EpisodeStatus")):
        writer.add_topic(name, type_name, qos)
    joint_names = world.joint_names()
    state = {"step": 0, "label": None, "seq": 0}

    def stamp(msg_stamp, t_ns):
        msg_stamp.sec, msg_stamp.nanosec = divmod(t_ns, 10**9)

    def on_step(action, label):
        k = state["step"]
        t = T0_NS + k * STEP_NS
        if label != state["label"]:
            state["label"], state["seq"] = label, state["seq"] + 1
            cmd = Command(seq=state["seq"], skill=label,
                          trigger=Command.TRIGGER_PROMPT if state["seq"] == 1 else Command.TRIGGER_PERIODIC,
                          user_text=spec.goal if state["seq"] == 1 else "")
            stamp(cmd.stamp, t)
            writer.write(topics.COMMAND, serialize_message(cmd), t)
        if k % IMAGE_EVERY == 0:
            for cam in world.layout.cameras:
                img = world.render(cam)
                msg = Image(height=img.shape[0], width=img.shape[1], encoding="rgb8", step=img.shape[1] * 3,
                            data=img.tobytes())
                msg.header.frame_id = cam
                stamp(msg.header.stamp, t)
                writer.write(topics.camera(cam), serialize_message(msg), t)
        js = JointState(name=joint_names, position=world.state().astype(float).tolist())
        stamp(js.header.stamp, t)
        writer.write(topics.JOINT_STATES, serialize_message(js), t)
        act = ActionChunk(horizon=1, action_dim=len(action), control_period=1.0 / CONTROL_HZ,
                          data=np.asarray(action, np.float32).tolist(), command_seq=state["seq"], command=label)
        stamp(act.header.stamp, t)
        writer.write(EXPERT_ACTION, serialize_message(act), t)
        if k % STATUS_EVERY == 0:
            sc = score_world(spec, world)
            st = EpisodeStatus(domain=domain, seed=seed, task=task, goal=spec.goal, state=EpisodeStatus.STATE_RUNNING,
                               progress=sc.progress, violations=len(sc.violations), elapsed=world.time)
            stamp(st.header.stamp, t)
            writer.write(topics.EPISODE_STATUS, serialize_message(st), t)
        state["step"] += 1

    try:
        # its own stream, so the expert's motions draw the same numbers as in the plan's order
        order_rng = np.random.default_rng([seed, 1]) if shuffle_order else None
        expert = run_task(world, spec, rng=np.random.default_rng(seed), on_step=on_step, primitive_prob=primitive_prob,
                          start=start, stack=stack, order_rng=order_rng, ready_before_picks=ready_before_picks,
                          drive_noise=drive_noise, noise_rng=np.random.default_rng([seed, 2]),
                          ready_before_drives=ready_before_drives)
        result = score_world(spec, world)
        segments = [{"label": s.label, "start": s.start, "end": s.end} for s in expert.segments]
        summary = {"domain": domain, "seed": seed, "task": task, "success": result.success,
                   "progress": result.progress, "violations": len(result.violations), "steps": expert.steps,
                   "segments": len(segments)}
        writer.custom_data.update({"domain": domain, "seed": str(seed), "task": json.dumps(spec.to_dict()),
                                   "segments": json.dumps(segments), "success": str(result.success).lower(),
                                   "progress": f"{result.progress:.4f}", "steps": str(expert.steps)})
        if note:
            writer.custom_data["prelude"] = note
        if shuffle_order:
            writer.custom_data["shuffle_order"] = "true"
        if ready_before_picks:
            writer.custom_data["ready_before_picks"] = "true"
        if ready_before_drives:
            writer.custom_data["ready_before_drives"] = "true"
        if drive_noise:
            writer.custom_data["drive_noise"] = str(drive_noise)
    finally:
        writer.close()
        world.close()
    if path.exists():
        import shutil
        shutil.rmtree(path)
    os.replace(tmp, path)  # an episode folder exists only when complete: generation can resume
    return summary


@dataclass
class Episode:
    """One demonstration as arrays. T control steps, T_img = ceil(T / 5) camera frames."""
    name: str
    domain: str
    seed: int
    task: TaskSpec
    success: bool
    images: dict          # camera -> (T_img, H, W, 3) uint8
    image_steps: np.ndarray   # (T_img,) control step of each frame
    state: np.ndarray     # (T, S) float32
    action: np.ndarray    # (T, A) float32
    labels: list          # (T,) skill label of each step
    segments: list        # [{label, start, end}]

    @property
    def num_steps(self) -> int:
        return len(self.action)


def load_episode(path: str | os.PathLike) -> Episode:
    """Read an episode bag into arrays (straight from the MCAP; see DemoDataset for the cache)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image, JointState

    from hirobot_msgs.msg import ActionChunk

    path = pathlib.Path(path)
    reader = BagReader(path)
    meta = reader.custom_data()
    if "domain" not in meta:
        raise ValueError(f"{path} is a bag but not a hirobot demonstration episode (no domain in custom_data)")
    images: dict[str, list] = {}
    image_steps: dict[str, list] = {}
    states, actions, labels = [], [], []
    for m in reader.messages():
        step = (m.log_time_ns - T0_NS) // STEP_NS
        if m.topic.startswith("/hirobot/camera/"):
            img = deserialize_message(m.data, Image)
            cam = m.topic.split("/")[3]
            images.setdefault(cam, []).append(np.frombuffer(bytes(img.data), np.uint8).reshape(img.height, img.width, 3))
            image_steps.setdefault(cam, []).append(step)
        elif m.topic == topics.JOINT_STATES:
            states.append(np.asarray(deserialize_message(m.data, JointState).position, np.float32))
        elif m.topic == EXPERT_ACTION:
            a = deserialize_message(m.data, ActionChunk)
            actions.append(np.asarray(a.data, np.float32))
            labels.append(a.command)
    if reader.truncated:
        raise ValueError(f"episode {path} is truncated: {'; '.join(reader.errors)}")
    cams = sorted(images)
    return Episode(
        name=path.name, domain=meta["domain"], seed=int(meta["seed"]),
        task=TaskSpec.from_dict(json.loads(meta["task"])), success=meta.get("success") == "true",
        images={c: np.stack(images[c]) for c in cams}, image_steps=np.asarray(image_steps[cams[0]]),
        state=np.stack(states), action=np.stack(actions), labels=labels, segments=json.loads(meta["segments"]))


def _save_npz(path: pathlib.Path, **arrays: np.ndarray) -> None:
    """np.savez, deflated at level 1: a sandwich demo's frames shrink 152 -> 14 MB and read as fast as
    uncompressed (0.4 s against 0.3 s; from the MCAP 0.9 s), and write in 0.6 s where np.savez_compressed's
    default level takes 1.9 s (318 sandwich demos cached uncompressed filled 40 GB)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, array in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)


class DemoDataset:
    """A folder of episode bags. ``episode(i)`` loads one, through an .npz cache beside the bags
    (rebuilt when the bag changes), so training iterates without decoding MCAP again."""

    def __init__(self, root: str | os.PathLike, domain: str | None = None, successful_only: bool = True):
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"no demo folder at {self.root}: generate one with `hirobot demos generate`")
        self.paths = sorted(p for p in self.root.iterdir()
                            if p.is_dir() and not p.name.endswith(".partial") and (p / "metadata.yaml").is_file()
                            and (domain is None or p.name.startswith(domain + "_")))
        if successful_only:
            self.paths = [p for p in self.paths if BagReader(p).custom_data().get("success") == "true"]
        self.cache_dir = self.root / ".cache"

    def __len__(self) -> int:
        return len(self.paths)

    def episode(self, i: int) -> Episode:
        path = self.paths[i]
        mcap = next(path.glob("*.mcap"))
        key = f"{path.name}-{mcap.stat().st_mtime_ns}-{mcap.stat().st_size}-v{CACHE_VERSION}.npz"
        cached = self.cache_dir / key
        if cached.is_file():
            z = np.load(cached, allow_pickle=False)
            meta = json.loads(str(z["meta"]))
            return Episode(name=meta["name"], domain=meta["domain"], seed=meta["seed"],
                           task=TaskSpec.from_dict(meta["task"]), success=meta["success"],
                           images={c: z[f"img_{c}"] for c in meta["cameras"]}, image_steps=z["image_steps"],
                           state=z["state"], action=z["action"], labels=meta["labels"], segments=meta["segments"])
        ep = load_episode(path)
        self.cache_dir.mkdir(exist_ok=True)
        for old in self.cache_dir.glob(f"{path.name}-*.npz"):  # caches of an earlier version of this bag
            if old.name != key:
                old.unlink(missing_ok=True)
        meta = {"name": ep.name, "domain": ep.domain, "seed": ep.seed, "task": ep.task.to_dict(),
                "success": ep.success, "cameras": list(ep.images), "labels": ep.labels, "segments": ep.segments}
        # several processes (DDP ranks) may build the same cache at once: each writes its own file and
        # the last rename wins; both are identical
        tmp = self.cache_dir / f".{key}.{os.getpid()}.tmp.npz"
        _save_npz(tmp, meta=np.asarray(json.dumps(meta)), image_steps=ep.image_steps, state=ep.state, action=ep.action,
                  **{f"img_{c}": v for c, v in ep.images.items()})
        os.replace(tmp, cached)
        return ep

    def __iter__(self):
        for i in range(len(self)):
            yield self.episode(i)
