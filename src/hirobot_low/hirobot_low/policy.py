"""Running a trained low-level policy on live observations: images + joint state + command -> chunk.

Shared by the ROS node and the closed-loop evaluation, so both run exactly the same inference.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from hirobot_sim.scene import READY_SETTLE_SECONDS, READY_TOLERANCE, ready_move, state_layout

from .checkpoint import load_policy
from .data import image_tensor


GUIDE_TIME = 0.5  # flow time a guided chunk starts at (FlowVLA.predict_action_chunk); 0: every chunk fresh
# Commands sampled fresh at every replan all the same: the mobile base's drives, whose turn rate must fall
# as the heading nears the stop; a guided chunk carries the rate of the one under way on past it
# (measured in grocery: "go to the table" 0/20 guided, README)
FRESH_COMMANDS = ("go to ",)
# Every demo starts its first pick from one pose (the checkpoint's ``ready_state``) and every later one from
# wherever the put before it ended; on 100 held-out seeds the policy took 68% of first picks and 14% of the
# others, and with the arm put back in that pose before each pick 25 of 32 later ones (README). So a
# pick that starts away from it is preceded by a scripted joint-space move there, and "go back to home
# position" is that move: the learned policy acts only from where its demos acted. A mobile base's drives
# too (their demos: ``demos generate --ready-before-drives``): a grocery drive back to the table after a
# missed pick started from wherever that left the arms, and reached the table in 14 of 52 such episodes
# against 6 of 7 after a put; from the ready pose, 60 of 60 (oracle commands, 60 held-out seeds, README).
PICK_COMMANDS = ("pick up ",)
READY_COMMANDS = (*PICK_COMMANDS, "go to ")
HOME_COMMAND = "go back to home position"
# A pick the policy has acted on this long under one command has missed (a grasp takes it 2-3 s, and the
# high level then asks for the put): it starts over, from the ready pose again, as the skill evaluation
# retries a missed pick. Kept, a missed pick mostly went on to the episode's end (closed loop, oracle
# high level, 80 bussing episodes: 37 of the 46 picks kept 12 s or more; retried, TP 0.51 -> 0.69, README).
PICK_RETRY_SECONDS = 5.0
CONTROL_HZ = 50
# Arm skills, during which a mobile base stands in every demo. The flow's residual on the base's
# velocities is not zero (grocery, picks at the shelf: turn rate 0.04 rad/s median, up to 0.35), and over
# a 5 s pick it turned the base up to 0.33 rad, carrying the item 16 cm across the gripper's path: under
# these commands the runner holds the base still (README).
BASE_HOLD_COMMANDS = (*PICK_COMMANDS, "put ", HOME_COMMAND)


def execution(meta: dict, ready_pose: bool = True, pick_retry_s: float = PICK_RETRY_SECONDS,
              base_hold: bool = True) -> dict:
    """What a runner on a checkpoint with this ``meta`` (its config.json's) does beside its learned
    policy, as evaluation results record it: {"ready_pose": bool, "pick_retry_s": seconds, 0 never}, and
    for a mobile base held still in arm skills, "base_hold": True, and for one whose drives start from
    the ready pose too, "ready_before_drives": True (each recorded only where used: results from before
    it read the same). All but base_hold need the checkpoint's ``ready_state``."""
    if pick_retry_s < 0:
        raise ValueError(f"pick_retry_s must be 0 (never) or more, not {pick_retry_s}")
    ready = bool(ready_pose) and meta.get("ready_state") is not None
    mobile = meta.get("ready_state") is not None and state_layout(len(meta["ready_state"]))[1]
    return {"ready_pose": ready, "pick_retry_s": float(pick_retry_s) if ready else 0.0,
            **({"base_hold": True} if base_hold and mobile else {}),
            **({"ready_before_drives": True} if ready and mobile else {})}


def recorded_execution(row: dict) -> dict:
    """``execution``'s dict as a results row records it: a field the row lacks was off when it ran."""
    return {"ready_pose": row.get("ready_pose", False), "pick_retry_s": row.get("pick_retry_s", 0.0),
            **({"base_hold": True} if row.get("base_hold") else {}),
            **({"ready_before_drives": True} if row.get("ready_before_drives") else {})}


class LowLevelRunner:
    """``guide_time``: replanning under the same command starts each chunk from the rest of the previous
    one (README, low level: measured, fresh chunks every 0.1 s dither and task progress fell to 0.09),
    except for commands that start with one of ``fresh_commands``. ``ready_pose``: picks start from the
    pose the demos' first picks start from (``READY_COMMANDS``: drives too), reached by a scripted move; off, or for a
    checkpoint without a ``ready_state``, every command is the learned policy's. ``pick_retry_s``: a pick
    the policy has acted on this long without the command changing starts over from the ready pose
    (needs it; 0: never). ``base_hold``: a mobile base's velocities are 0 under ``BASE_HOLD_COMMANDS``."""

    def __init__(self, checkpoint: str, threads: int = 1, guide_time: float = GUIDE_TIME,
                 fresh_commands: tuple = FRESH_COMMANDS, ready_pose: bool = True,
                 pick_retry_s: float = PICK_RETRY_SECONDS, base_hold: bool = True):
        if threads:
            torch.set_num_threads(threads)
        self.model, self.meta = load_policy(checkpoint)
        self.cfg = self.model.cfg
        self.guide_time = guide_time
        self.fresh_commands = tuple(fresh_commands)
        self._text: dict[str, torch.Tensor] = {}
        self._last: tuple[str, np.ndarray] | None = None  # command and actions of the latest chunk
        self.execution = execution(self.meta, ready_pose, pick_retry_s, base_hold)
        self.ready = np.asarray(self.meta["ready_state"], dtype=np.float32)[: self.cfg.state_dim] \
            if self.execution["ready_pose"] else None
        self._move: list | None = None  # the scripted move under way: [command, its rows (T, action_dim), rows done]
        self._acted = 0  # control rows the policy itself has acted on under the current command
        self.retries = 0  # picks started over so far (pick_retry_s), for the node's log

    def text(self, command: str) -> torch.Tensor:
        if command not in self._text:
            from .text_encoder import shared_encoder
            self._text[command] = shared_encoder()([command])[0]
        return self._text[command]

    def batch(self, images: dict, state: np.ndarray, command: str) -> dict:
        """The model's input batch of one observation: images {camera: (H, W, 3) uint8}, the
        (state_dim,) float32 joint state and the command."""
        return {"images": image_tensor(images, self.cfg.cameras, self.cfg.image_size),
                "text": self.text(command)[None], "state": torch.from_numpy(state)[None]}

    def chunk(self, images: dict, state: np.ndarray, command: str, noise: torch.Tensor | None = None,
              executed: int | None = None, holding: bool | None = None,
              goal: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(H, action_dim) actions and the inference time in seconds. ``executed``: rows of the latest
        chunk the robot has run since it was made; given, under the same command, the new chunk is
        guided by that chunk's rest. ``holding``: whether the gripper holds an object (its object
        detection; None: not known); a pick that holds is not started over, whatever the time.
        ``goal``: (3,) point the expert is conditioned on in place of its target head's estimate, in
        m in the frame the head estimates in (a diagnostic: evaluate --true-goal).
        Raises ValueError for bad input."""
        state = np.asarray(state, dtype=np.float32)[: self.cfg.state_dim]
        if state.shape != (self.cfg.state_dim,):
            raise ValueError(f"joint state has {state.size} values, the policy needs {self.cfg.state_dim}")
        if not np.isfinite(state).all():
            raise ValueError("joint state holds NaN or inf")
        t0 = time.perf_counter()
        new_command = executed is None or self._last is None or self._last[0] != command
        if self.ready is not None:
            if not new_command and self._move is None:
                self._acted += executed
            retry_s = self.execution["pick_retry_s"]
            # the high level may be slow to ask for the put: a grasp that holds is not a miss (started
            # over, the move's open grippers dropped it: closed loop, README)
            retry = retry_s > 0 and not holding and command.startswith(PICK_COMMANDS) \
                and self._acted >= retry_s * CONTROL_HZ
            if new_command or retry:
                self._acted = 0
            if retry:
                executed = None  # the new try is not guided by the missed one
                self.retries += 1
            moved, arrived = self._scripted(state, command, new_command or retry, executed)
            if moved is not None:
                self._last = (command, moved)
                return moved, time.perf_counter() - t0
            if arrived:
                executed = None  # the pick itself starts fresh, not guided by the scripted hold
        batch = self.batch(images, state, command)
        if goal is not None:
            batch["goal_xyz"] = torch.as_tensor(goal, dtype=torch.float32).reshape(1, 3)
        guide = None
        if self.guide_time and executed is not None and self._last is not None and self._last[0] == command \
                and 0 <= executed < self.cfg.horizon and not command.startswith(self.fresh_commands):
            rest = self._last[1][executed:]
            guide = torch.from_numpy(np.concatenate([rest, np.repeat(rest[-1:], executed, axis=0)]))[None]
        actions = self.model.predict_action_chunk(batch, noise, guide, self.guide_time)[0].numpy()
        if self.execution.get("base_hold") and command.startswith(BASE_HOLD_COMMANDS):
            actions[:, -2:] = 0.0  # the base's forward speed and turn rate, last in the action (World.step)
        self._last = (command, actions)
        return actions, time.perf_counter() - t0

    def _joint_dims(self) -> list[int]:
        """The action's arm joint dims (its relative ones; grippers and base velocities are not)."""
        return sorted(self.cfg.relative_action_dims)

    def _scripted(self, state: np.ndarray, command: str, new_command: bool, executed: int | None):
        """(the next chunk of the scripted move to the ready pose or None when the policy acts, whether the
        move has just ended)."""
        joints = self._joint_dims()
        if new_command:
            away = np.abs(state[joints] - self.ready[joints]).max() > READY_TOLERANCE
            wants = command == HOME_COMMAND or (command.startswith(READY_COMMANDS) and away)
            self._move = [command, self._ready_path(state, joints), 0] if wants else None
        elif self._move is not None and executed is not None:
            self._move[2] += executed
        if self._move is None:
            return None, False
        rows = self._move[1][self._move[2]:]
        if len(rows) == 0:
            if command != HOME_COMMAND:  # arrived: the pick is the policy's from here
                self._move = None
                return None, True
            rows = self._move[1][-1:]  # home holds the pose
        pad = np.repeat(rows[-1:], max(0, self.cfg.horizon - len(rows)), axis=0)
        return np.concatenate([rows, pad])[: self.cfg.horizon], False

    def _ready_path(self, state: np.ndarray, joints: list[int]) -> np.ndarray:
        """(T, action_dim) absolute actions: a minimum-jerk joint move from ``state`` to the ready pose with
        the grippers open, then a still moment; other action dims (base velocities) 0."""
        start = np.zeros(self.cfg.action_dim, dtype=np.float32)  # grippers open, base still
        goal = start.copy()
        start[joints], goal[joints] = state[joints], self.ready[joints]
        settle = np.repeat(goal[None], int(READY_SETTLE_SECONDS * CONTROL_HZ), axis=0)
        return np.concatenate([ready_move(start, goal, CONTROL_HZ), settle])
