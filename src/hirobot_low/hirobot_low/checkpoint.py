"""Low-level checkpoints (see hirobot_common.checkpoint for the folder format)."""

from __future__ import annotations

from hirobot_common.checkpoint import CheckpointError, load_checkpoint
from hirobot_common.checkpoint import save_checkpoint as _save

from .configuration_flow_vla import FlowVLAConfig
from .modeling_flow_vla import FlowVLA

__all__ = ["CheckpointError", "load_policy", "save_checkpoint"]


def save_checkpoint(model: FlowVLA, path, meta: dict | None = None):
    return _save(model, path, "flow_vla", meta)


def load_policy(path) -> tuple[FlowVLA, dict]:
    """(model in eval mode, meta). Raises CheckpointError with the reason."""
    return load_checkpoint(path, "flow_vla", FlowVLAConfig, FlowVLA, "low-level", "python -m hirobot_low.train")
