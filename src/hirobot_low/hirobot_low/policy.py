"""Running a trained low-level policy on live observations: images + joint state + command -> chunk.

Shared by the ROS node and the closed-loop evaluation, so both run exactly the same inference.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from .checkpoint import load_policy
from .data import image_tensor


GUIDE_TIME = 0.5  # flow time a guided chunk starts at (FlowVLA.predict_action_chunk); 0: every chunk fresh
# Commands sampled fresh at every replan all the same: the mobile base's drives, whose turn rate must fall
# as the heading nears the stop; a guided chunk carries the rate of the one under way on past it
# (measured in grocery: "go to the table" 0/20 guided, README)
FRESH_COMMANDS = ("go to ",)


class LowLevelRunner:
    """``guide_time``: replanning under the same command starts each chunk from the rest of the previous
    one (README, low level: measured, fresh chunks every 0.1 s dither and task progress fell to 0.09),
    except for commands that start with one of ``fresh_commands``."""

    def __init__(self, checkpoint: str, threads: int = 1, guide_time: float = GUIDE_TIME,
                 fresh_commands: tuple = FRESH_COMMANDS):
        if threads:
            torch.set_num_threads(threads)
        self.model, self.meta = load_policy(checkpoint)
        self.cfg = self.model.cfg
        self.guide_time = guide_time
        self.fresh_commands = tuple(fresh_commands)
        self._text: dict[str, torch.Tensor] = {}
        self._last: tuple[str, np.ndarray] | None = None  # command and actions of the latest chunk

    def text(self, command: str) -> torch.Tensor:
        if command not in self._text:
            from .text_encoder import shared_encoder
            self._text[command] = shared_encoder()([command])[0]
        return self._text[command]

    def chunk(self, images: dict, state: np.ndarray, command: str, noise: torch.Tensor | None = None,
              executed: int | None = None) -> tuple[np.ndarray, float]:
        """(H, action_dim) actions and the inference time in seconds. ``executed``: rows of the latest
        chunk the robot has run since it was made; given, under the same command, the new chunk is
        guided by that chunk's rest. Raises ValueError for bad input."""
        state = np.asarray(state, dtype=np.float32)[: self.cfg.state_dim]
        if state.shape != (self.cfg.state_dim,):
            raise ValueError(f"joint state has {state.size} values, the policy needs {self.cfg.state_dim}")
        if not np.isfinite(state).all():
            raise ValueError("joint state holds NaN or inf")
        t0 = time.perf_counter()
        batch = {"images": image_tensor(images, self.cfg.cameras, self.cfg.image_size),
                 "text": self.text(command)[None], "state": torch.from_numpy(state)[None]}
        guide = None
        if self.guide_time and executed is not None and self._last is not None and self._last[0] == command \
                and 0 <= executed < self.cfg.horizon and not command.startswith(self.fresh_commands):
            rest = self._last[1][executed:]
            guide = torch.from_numpy(np.concatenate([rest, np.repeat(rest[-1:], executed, axis=0)]))[None]
        actions = self.model.predict_action_chunk(batch, noise, guide, self.guide_time)[0].numpy()
        self._last = (command, actions)
        return actions, time.perf_counter() - t0
