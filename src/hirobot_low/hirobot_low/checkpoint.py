"""Checkpoints: a folder with config.json and model.safetensors (the EMA weights, normalization
included), like LeRobot's pretrained-policy folders. Loading checks both and says what is wrong."""

from __future__ import annotations

import json
import pathlib

import torch

from .configuration_flow_vla import FlowVLAConfig
from .modeling_flow_vla import FlowVLA


class CheckpointError(ValueError):
    """A checkpoint folder is missing, incomplete or does not fit the model; str(error) says how."""


def save_checkpoint(model: FlowVLA, path: str | pathlib.Path, meta: dict | None = None) -> pathlib.Path:
    from safetensors.torch import save_file

    path = pathlib.Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps({"type": "flow_vla", "config": model.cfg.to_dict(),
                                                  "meta": meta or {}}, indent=2, default=list))
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(path / "model.safetensors"))
    return path


def load_policy(path: str | pathlib.Path) -> tuple[FlowVLA, dict]:
    """(model in eval mode, meta). Raises CheckpointError with the reason."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = pathlib.Path(path)
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise CheckpointError(f"no low-level checkpoint at {path} (expected config.json and model.safetensors); "
                              "train one with `python -m hirobot_low.train`")
    try:
        doc = json.loads((path / "config.json").read_text())
        cfg = FlowVLAConfig.from_dict(doc["config"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}/config.json is not a flow_vla config: {exc}") from None
    model = FlowVLA(cfg)
    try:
        state = load_file(str(path / "model.safetensors"))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{path}/model.safetensors cannot be read: {exc}") from None
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(f"{path} does not match its config: missing {result.missing_keys[:5]}, "
                              f"unexpected {result.unexpected_keys[:5]}")
    for name, tensor in state.items():
        if not torch.isfinite(tensor).all():
            raise CheckpointError(f"{path}: weight {name} holds NaN or inf")
    return model.eval(), doc.get("meta", {})
