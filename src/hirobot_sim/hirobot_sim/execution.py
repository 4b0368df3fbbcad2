"""Action-chunk execution, as a robot driver does it: pure logic, no ROS, no MuJoCo.

A chunk is H rows of D-dim actions; row i is due at ``stamp + i * period``. At each control tick the
executor plays the row due now. A newer chunk replaces the rest of the older one from the row due at
that moment (rows already in the past are skipped, never replayed). With no chunk covering the
present for ``timeout`` seconds, the robot holds position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class ChunkRejected(ValueError):
    """The chunk cannot be executed; str(error) says why."""


def validate_chunk(data, horizon: int, action_dim: int, expected_dim: int, period: float,
                   low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Check a chunk's shape and values. Returns (H x D float32 array, clamp note or None).

    Raises ChunkRejected for a wrong dimension, a size that does not match H x D, a bad period, or
    non-finite values; out-of-limit values are clamped and reported.
    """
    if action_dim != expected_dim:
        raise ChunkRejected(f"action_dim {action_dim} but this robot takes {expected_dim}-D actions")
    if horizon < 1:
        raise ChunkRejected(f"horizon must be >= 1, got {horizon}")
    if not (np.isfinite(period) and 0.0 < period <= 1.0):
        raise ChunkRejected(f"control_period {period} s is not in (0, 1]")
    arr = np.asarray(data, dtype=np.float32)
    if arr.size != horizon * action_dim:
        raise ChunkRejected(f"data has {arr.size} values, expected horizon x action_dim = {horizon * action_dim}")
    arr = arr.reshape(horizon, action_dim)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ChunkRejected(f"non-finite action value at row {bad[0]}, dim {bad[1]}")
    clipped = np.clip(arr, low, high)
    note = None
    if not np.array_equal(clipped, arr):
        worst = np.abs(clipped - arr).max()
        dims = sorted({int(d) for d in np.argwhere(clipped != arr)[:, 1]})
        note = f"clamped out-of-limit actions in dims {dims} (by up to {worst:.3f})"
    return clipped, note


@dataclass
class _Chunk:
    actions: np.ndarray   # (H, D)
    stamp: float          # seconds: when row 0 is due
    period: float


class ChunkExecutor:
    def __init__(self, timeout: float = 0.5):
        self.timeout = timeout
        self.chunk: _Chunk | None = None

    def submit(self, actions: np.ndarray, stamp: float, period: float, now: float) -> int:
        """Take a validated chunk. Returns the row it starts from (rows before it are in the past)."""
        if self.chunk is not None and stamp < self.chunk.stamp:
            raise ChunkRejected(f"chunk stamped {self.chunk.stamp - stamp:.3f} s before the one executing")
        start = max(0, int(np.floor((now - stamp) / period + 1e-9)))
        if start >= len(actions):
            raise ChunkRejected(f"chunk is stale: all {len(actions)} rows are in the past ({now - stamp:.3f} s old)")
        self.chunk = _Chunk(actions, stamp, period)
        return start

    def action_at(self, now: float) -> tuple[np.ndarray | None, str]:
        """The row due at ``now``, or (None, 'hold') when nothing covers it for longer than the timeout."""
        c = self.chunk
        if c is None:
            return None, "hold"
        i = int(np.floor((now - c.stamp) / c.period + 1e-9))
        if i < len(c.actions):
            i = max(i, 0)
            return c.actions[i], "chunk"
        end = c.stamp + len(c.actions) * c.period
        if now - end <= self.timeout:
            return c.actions[-1], "last row"  # keep the chunk's final target until a new one arrives
        return None, "hold"
