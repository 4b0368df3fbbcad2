"""Running a trained low-level policy on live observations: images + joint state + command -> chunk.

Shared by the ROS node and the closed-loop evaluation, so both run exactly the same inference.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from .checkpoint import load_policy
from .data import image_tensor


class LowLevelRunner:
    def __init__(self, checkpoint: str, threads: int = 1):
        if threads:
            torch.set_num_threads(threads)
        self.model, self.meta = load_policy(checkpoint)
        self.cfg = self.model.cfg
        self._text: dict[str, torch.Tensor] = {}

    def text(self, command: str) -> torch.Tensor:
        if command not in self._text:
            from .text_encoder import shared_encoder
            self._text[command] = shared_encoder()([command])[0]
        return self._text[command]

    def chunk(self, images: dict, state: np.ndarray, command: str, noise: torch.Tensor | None = None,
              guide: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(H, action_dim) actions and the inference time in seconds. ``guide``: the rest of the chunk
        under way, (<= H, action_dim) (FlowVLA.predict_action_chunk). Raises ValueError for bad input."""
        state = np.asarray(state, dtype=np.float32)[: self.cfg.state_dim]
        if state.shape != (self.cfg.state_dim,):
            raise ValueError(f"joint state has {state.size} values, the policy needs {self.cfg.state_dim}")
        if not np.isfinite(state).all():
            raise ValueError("joint state holds NaN or inf")
        t0 = time.perf_counter()
        batch = {"images": image_tensor(images, self.cfg.cameras, self.cfg.image_size),
                 "text": self.text(command)[None], "state": torch.from_numpy(state)[None]}
        if guide is not None:
            guide = np.asarray(guide, np.float32)
            guide = np.concatenate([guide, np.repeat(guide[-1:], self.cfg.horizon - len(guide), axis=0)])
            guide = torch.from_numpy(guide[: self.cfg.horizon])[None]
        actions = self.model.predict_action_chunk(batch, noise, guide)[0].numpy()
        return actions, time.perf_counter() - t0
