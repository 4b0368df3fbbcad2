"""Training samples for the low-level policy from demonstration episodes.

A sample is the observation at control step k of an episode (latest camera frames, joint state, the
skill label of step k) and the next H executed actions, padded by repeating the last one (and marked
invalid) past the episode's end.
"""

from __future__ import annotations

import collections
import sys

import cv2
import numpy as np
import torch

from hirobot_sim.scene import (arm_joint_dims, base_dims, fixed_camera, from_base_frame, gripper_dims, project_point,
                               project_to_camera, state_layout, to_base_frame)

from .configuration_flow_vla import FlowVLAConfig

IMAGE_EVERY = 5  # episodes hold camera frames at 10 Hz for 50 Hz control


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, 3, size, size) uint8."""
    out = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])
    return out.transpose(0, 3, 1, 2).copy()


def image_tensor(images: dict, cameras, size: int) -> torch.Tensor:
    """Live images {camera: (H, W, 3) uint8} -> (1, N_cam, 3, S, S) float in [0, 1]."""
    missing = [c for c in cameras if c not in images]
    if missing:
        raise KeyError(f"no image from camera(s) {', '.join(missing)}")
    frames = np.stack([resize_frames(images[c][None], size)[0] for c in cameras])
    return torch.from_numpy(frames).float().div_(255.0)[None]


def step_targets(ep, kinematics) -> np.ndarray:
    """(T, 3) world xyz each control step's skill is about, NaN where none: the object a pick names
    (where it lay at the start), the destination of a place. Only for the auxiliary losses and the
    goal's teacher forcing; primitives and "home" have none. Where one label names several objects
    (either slice of bread), a segment's is the one its gripper went to: of those, the nearest to a
    grip site (forward kinematics of the recorded state, ``kinematics`` a World of the domain) when the
    segment ends. A container that rides on the base (grocery's basket) is where the base carries it
    at each step: its layout position is in the base's frame."""
    from hirobot_sim.expert import plan
    from hirobot_sim.scene import sample_layout

    layout = sample_layout(ep.domain, ep.seed)
    seen: dict = {}
    on_base = set()  # labels whose destination rides on the base
    for step in plan(layout, ep.task):
        if step[1] == "pick" and step[2] != "basket":
            seen.setdefault(step[0], set()).add(layout.object(step[2]).pos)
        elif step[1] == "place" and step[2] != "basket":
            seen.setdefault(step[0], set()).add(layout.container(step[3]).pos)
            if layout.container(step[3]).free:
                on_base.add(step[0])
    out = np.full((ep.num_steps, 3), np.nan, np.float32)
    for seg in ep.segments:
        places = np.array(sorted(seen.get(seg["label"], ())), np.float32).reshape(-1, 3)
        if len(places) > 1:
            grips = kinematics.grip_positions(ep.state[seg["end"] - 1:seg["end"]])[0]   # (N_arms, 3)
            gaps = np.linalg.norm(places[:, None, :2] - grips[None, :, :2], axis=-1).min(1)
            places = places[np.argmin(gaps)][None]
        if not len(places):
            continue
        out[seg["start"]:seg["end"]] = places[0]
        if seg["label"] in on_base:
            pose = ep.state[seg["start"]:seg["end"], base_dims(len(layout.arms))].T   # (3, steps): x, y, yaw
            out[seg["start"]:seg["end"], 0], out[seg["start"]:seg["end"], 1] = from_base_frame(*places[0, :2], pose)
    return out


class ChunkSamples(torch.utils.data.Dataset):
    """Every control step of every episode as one sample; ``text_table`` maps texts to embeddings."""

    def __init__(self, episodes, cfg: FlowVLAConfig, text_table, words=None, words_share: float = 0.0, seed: int = 0):
        """``episodes``: any iterable (a generator keeps one full-size episode in memory at a time);
        ``text_table``: {text: embedding}, or a function that builds it from the sorted texts.
        ``words(ep)`` -> [(start step, end step, [user words])] (hirobot_high.data.flat_words): in
        ``words_share`` of the samples inside such a segment the command is one of those words instead
        of the skill label (the flat VLA trained with synthetic data)."""
        self.cfg = cfg
        self.keypoint_camera = None
        self.words_share, self.rng = words_share, np.random.default_rng(seed)
        self.images, self.states, self.actions, self.labels, self.targets, self.index = [], [], [], [], [], []
        self.seeds = []  # per episode: its layout
        self.words = []  # per episode: [(start, end, [texts])]
        self.wrist_poses = []  # per episode: [(positions (F, 3), rotations (F, 3, 3), fovy)] per wrist keypoint camera
        kinematics = None  # a World of the domain, for forward kinematics: the robot is the same in every layout
        for e, ep in enumerate(episodes):
            missing = [c for c in cfg.cameras if c not in ep.images]
            if missing:
                raise ValueError(f"episode {ep.name} has no camera(s) {missing}: wrong domain for this config?")
            if cfg.keypoint_camera and self.keypoint_camera is None:
                self.keypoint_camera = fixed_camera(ep.domain, cfg.keypoint_camera)
                if self.keypoint_camera is None:
                    raise ValueError(f"{cfg.keypoint_camera!r} is not a fixed camera of {ep.domain}")
            self.images.append(np.stack([resize_frames(ep.images[c], cfg.image_size) for c in cfg.cameras], axis=1))
            self.states.append(ep.state[:, : cfg.state_dim].astype(np.float32))
            self.actions.append(ep.action.astype(np.float32))
            self.labels.append(ep.labels)
            self.seeds.append(ep.seed)
            if kinematics is None:
                from hirobot_sim.world import World
                kinematics = World(ep.domain, ep.seed, render=False)
            self.targets.append(step_targets(ep, kinematics))
            self.words.append(words(ep) if words is not None else [])
            if cfg.wrist_keypoint_cameras:
                frame_states = ep.state[np.minimum(np.arange(len(self.images[-1])) * IMAGE_EVERY, ep.num_steps - 1)]
                self.wrist_poses.append([kinematics.camera_poses(frame_states, c) for c in cfg.wrist_keypoint_cameras])
            self.index += [(e, k) for k in range(ep.num_steps)]
            for seg in ep.segments:  # see FlowVLAConfig.segment_start_boost
                start = seg["start"]
                early = range(start, min(seg["end"], start + cfg.segment_start_steps))
                self.index += [(e, k) for k in early] * cfg.segment_start_boost
        texts = {lab for labels in self.labels for lab in labels} | {t for segs in self.words for *_, ts in segs for t in ts}
        self.text_table = text_table(sorted(texts)) if callable(text_table) else text_table

    def __len__(self) -> int:
        return len(self.index)

    def _chunk_targets(self, e: int) -> np.ndarray:
        """(K * H, A) the action chunks of episode e at every 5th step; relative dims as offsets a[k+h] - s[k]."""
        acts, st, rel = self.actions[e], self.states[e], list(self.cfg.relative_action_dims)
        ks = np.arange(0, len(acts), 5)
        idx = np.minimum(ks[:, None] + np.arange(self.cfg.horizon)[None], len(acts) - 1)  # (K, H)
        chunk = acts[idx].copy()                                                            # (K, H, A)
        chunk[..., rel] -= st[ks][:, None, rel]
        return chunk.reshape(-1, acts.shape[1])

    def statistics(self) -> dict:
        """Normalization of the model's targets: relative dims are chunk offsets a[k+h] - s[k]."""
        states = np.concatenate(self.states)
        targets = np.concatenate([self._chunk_targets(e) for e in range(len(self.actions))])
        return {"state_mean": states.mean(0), "state_std": states.std(0), "action_mean": targets.mean(0),
                "action_std": targets.std(0)}

    def outliers(self, action_mean, action_std, limit: float = 50.0) -> list[tuple[int, float]]:
        """(seed, how many standard deviations) of the episodes whose actions lie more than ``limit``
        standard deviations from the mean under this normalization: one such demo (a flipped wrist,
        ~500) dominated the flow loss of every batch it was in."""
        out = []
        for e in range(len(self.actions)):
            z = float(np.abs((self._chunk_targets(e) - action_mean) / np.maximum(action_std, 1e-6)).max())
            if z > limit:
                out.append((self.seeds[e], round(z)))
        return out

    def leave_out(self, seeds) -> int:
        """Draw no sample from the episodes of these layouts (``outliers``' seeds); returns how many
        samples that leaves out."""
        seeds, before = set(seeds), len(self.index)
        self.index = [(e, k) for e, k in self.index if self.seeds[e] not in seeds]
        return before - len(self.index)

    def command_text(self, e: int, k: int) -> str:
        """The command of step k: its skill label or, in ``words_share`` of the samples, user words."""
        if self.words_share and self.rng.random() < self.words_share:
            texts = next((ts for start, end, ts in self.words[e] if start <= k < end), None)
            if texts:
                return texts[self.rng.integers(len(texts))]
        return self.labels[e][k]

    def __getitem__(self, i: int) -> dict:
        e, k = self.index[i]
        acts = self.actions[e]
        end = min(k + self.cfg.horizon, len(acts))
        chunk = np.concatenate([acts[k:end], np.repeat(acts[end - 1:end], self.cfg.horizon - (end - k), axis=0)])
        valid = np.arange(self.cfg.horizon) < end - k
        frame = min(k // IMAGE_EVERY, len(self.images[e]) - 1)
        xyz = self.targets[e][k]
        xyz = None if np.isnan(xyz[0]) else xyz
        state = self.states[e][k]
        # a pick's object is only where it lay until the gripper closes on it
        grasping = self.labels[e][k].startswith("pick") and \
            bool((state[gripper_dims(state_layout(len(state))[0])] > 0.5).any())
        wrist = [project_point(pos[frame], rot[frame], fovy, xyz) if xyz is not None and not grasping else None
                 for pos, rot, fovy in self.wrist_poses[e]] if self.cfg.wrist_keypoint_cameras else None
        return {**target_fields(xyz, state, self.keypoint_camera, wrist),
                "images": torch.from_numpy(self.images[e][frame]).float().div_(255.0),
                "text": self.text_table[self.command_text(e, k)],
                "state": torch.from_numpy(state),
                "actions": torch.from_numpy(chunk),
                "action_valid": torch.from_numpy(valid)}


def in_policy_frame(xyz, state: np.ndarray) -> np.ndarray:
    """A world point (3,) in the frame the target head estimates in: a mobile base's own (its pose ends
    the joint state ``state``), the world's for fixed arms."""
    arms, base = state_layout(len(state))
    if not base:
        return np.asarray(xyz)
    return np.array([*to_base_frame(xyz[0], xyz[1], state[base_dims(arms)]), xyz[2]])


def target_fields(xyz, state: np.ndarray, keypoint_camera, wrist_pixels: list | None) -> dict:
    """The auxiliary losses' fields of a sample (FlowVLA's docstring) from the world point its command is
    about (None: none), the joint state, the keypoint camera and the point's pixel in each wrist
    keypoint camera (None: no wrist loss)."""
    out = {}
    if wrist_pixels is not None:
        ok = [p is not None and bool(np.all(np.abs(p) < 1.0)) for p in wrist_pixels]
        out = {"wrist_pixel": torch.tensor(np.array([p if v else np.zeros(2) for p, v in zip(wrist_pixels, ok)]),
                                           dtype=torch.float32),
               "wrist_pixel_valid": torch.tensor(ok)}
    if xyz is not None:
        xyz = in_policy_frame(xyz, state)
    pixel = project_to_camera(keypoint_camera, xyz) if xyz is not None and keypoint_camera else None
    pixel_ok = pixel is not None and bool(np.all(np.abs(pixel) < 1.0))
    return {"target_xyz": torch.tensor(xyz if xyz is not None else np.zeros(3), dtype=torch.float32),
            "target_valid": torch.tensor(xyz is not None),
            "target_pixel": torch.tensor(pixel if pixel_ok else np.zeros(2), dtype=torch.float32),
            "target_pixel_valid": torch.tensor(pixel_ok), **out}


NEAR_STOP_M, NEAR_STOP_RAD = 0.15, 0.3  # mobile base: the demo states grounding samples are posed in, near the shelf stop
GROUNDING_SEED = 200_000  # layouts of grounding-only samples on new layouts: never a demo's (0...) nor a held-out one's (1000...)


class PosedGroundingSamples(torch.utils.data.Dataset):
    """Grounding-only samples: a layout (the demos' own, or new ones) rendered with the arms posed as the demos had them at
    some other moment (grippers open), and the pick command of one of its objects. No actions (all
    invalid): only the target, keypoint and wrist keypoint losses learn from them. In the closed loop a
    command often comes with the arm where no demo began that skill, and there the target head was
    off by 5.6 cm median against 3.2 cm for the same moment with the arm moved home (README)."""

    def __init__(self, domain: str, seeds, states: np.ndarray, cfg: FlowVLAConfig, text_table, n: int, seed: int = 0,
                 ready_state: np.ndarray | None = None):
        """``seeds``: the layouts; ``states``: (N, S) joint states to pose the robot in (demo states; with
        a mobile base, those near the shelf stop, where its picks are); ``ready_state``: given, half the
        samples are posed there instead (where the runner starts a pick; a mobile base where a drive to
        the shelf ends); ``text_table`` as ChunkSamples'."""
        from hirobot_sim.expert import SHELF_STOP, arrival_pose, pick_label, pose_at
        from hirobot_sim.world import World

        rng = np.random.default_rng(seed)
        self.cfg = cfg
        self.keypoint_camera = fixed_camera(domain, cfg.keypoint_camera) if cfg.keypoint_camera else None
        self.images, self.states, self.labels, self.targets, self.wrist = [], [], [], [], []
        seeds = list(seeds)
        mobile = state_layout(states.shape[1])[1]
        if mobile:  # the items are picked at the shelf: elsewhere the command's item is seldom in view
            base = base_dims(state_layout(states.shape[1])[0])
            states = states[pose_at(states[:, base], SHELF_STOP, NEAR_STOP_M, NEAR_STOP_RAD)]
            if not len(states):
                raise ValueError("no demo state has the base near the shelf stop to pose the robot in")
        per_world = max(1, n // len(seeds))
        while len(self.images) < n:
            before = len(self.images)
            world = World(domain, int(rng.choice(seeds)))
            # a label names one object (not "one slice of bread", which names two)
            named = collections.Counter(pick_label(world.layout, o.id) for o in world.layout.objects)
            objects = [o for o in world.layout.objects if named[pick_label(world.layout, o.id)] == 1]
            for _ in range(min(per_world, n - len(self.images))):
                ready = ready_state is not None and rng.random() < 0.5
                state = (ready_state if ready else states[rng.integers(len(states))]).copy()
                state[gripper_dims(len(world.arms))] = 0.0
                if mobile and ready:  # where a drive to the shelf ends: anywhere within its tolerance
                    state[base_dims(len(world.arms))] = arrival_pose(SHELF_STOP, rng)
                if mobile:
                    world.set_base_pose(*state[base_dims(len(world.arms))])
                for k in range(len(world.arms)):
                    world.set_arm_configuration(k, state[arm_joint_dims(k)])
                obj = objects[rng.integers(len(objects))]
                xyz = np.asarray(world.position(obj.id), np.float32)
                self.images.append(np.stack([resize_frames(world.render(c)[None], cfg.image_size)[0] for c in cfg.cameras]))
                self.states.append(state.astype(np.float32))
                self.labels.append(pick_label(world.layout, obj.id))
                self.targets.append(xyz)
                poses = [world.camera_poses(state[None], c) for c in cfg.wrist_keypoint_cameras]
                self.wrist.append([project_point(pos[0], rot[0], fovy, xyz) for pos, rot, fovy in poses])
            world.close()
            if len(self.images) * 10 // n > before * 10 // n:  # each tenth: 24000 renders took 15 min
                print(f"grounding samples: {len(self.images)}/{n} rendered", file=sys.stderr, flush=True)
        self.text_table = text_table(sorted(set(self.labels))) if callable(text_table) else text_table

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict:
        h, a = self.cfg.horizon, self.cfg.action_dim
        return {**target_fields(self.targets[i], self.states[i], self.keypoint_camera,
                                self.wrist[i] if self.cfg.wrist_keypoint_cameras else None),
                "images": torch.from_numpy(self.images[i]).float().div_(255.0),
                "text": self.text_table[self.labels[i]],
                "state": torch.from_numpy(self.states[i]),
                "actions": torch.zeros(h, a),
                "action_valid": torch.zeros(h, dtype=torch.bool)}


class Mixed(torch.utils.data.Dataset):
    """``main`` with ``extra`` making up ``share`` of the samples drawn uniformly (``extra`` repeats)."""

    def __init__(self, main, extra, share: float):
        self.main, self.extra = main, extra
        self.n_extra = int(round(len(main) * share / (1.0 - share)))

    def __len__(self) -> int:
        return len(self.main) + self.n_extra

    def __getitem__(self, i: int) -> dict:
        return self.main[i] if i < len(self.main) else self.extra[(i - len(self.main)) % len(self.extra)]
