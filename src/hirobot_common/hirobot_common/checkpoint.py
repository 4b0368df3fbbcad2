"""Policy checkpoints: a folder with config.json (model type, config, meta) and model.safetensors (the
EMA weights, normalization included), like LeRobot's pretrained-policy folders. Loading checks every
part and says what is wrong. Shared by the low-level and the high-level policy."""

from __future__ import annotations

import hashlib
import json
import pathlib


class CheckpointError(ValueError):
    """A checkpoint folder is missing, incomplete or does not fit the model; str(error) says how."""


def save_checkpoint(model, path, model_type: str, meta: dict | None = None) -> pathlib.Path:
    """``model`` has ``cfg.to_dict()``; writes config.json and model.safetensors into ``path``."""
    from safetensors.torch import save_file

    path = pathlib.Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps({"type": model_type, "config": model.cfg.to_dict(),
                                                  "meta": meta or {}}, indent=2, default=list))
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(path / "model.safetensors"))
    return path


def weights_digest(path) -> str:
    """The first 16 hex digits of the sha256 of a checkpoint folder's model.safetensors: what results record,
    so a run is not resumed on other weights kept at the same path."""
    return hashlib.sha256((pathlib.Path(path) / "model.safetensors").read_bytes()).hexdigest()[:16]


def load_checkpoint(path, model_type: str, config_cls, model_cls, what: str, how_to_train: str):
    """(model in eval mode, meta). Raises CheckpointError with the reason."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = pathlib.Path(path)
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise CheckpointError(f"no {what} checkpoint at {path} (expected config.json and model.safetensors); "
                              f"train one with `{how_to_train}`")
    try:
        doc = json.loads((path / "config.json").read_text())
        if doc.get("type") != model_type:
            raise ValueError(f"type is {doc.get('type')!r}")
        cfg = config_cls.from_dict(doc["config"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}/config.json is not a {model_type} config: {exc}") from None
    model = model_cls(cfg)
    try:
        state = load_file(str(path / "model.safetensors"))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{path}/model.safetensors cannot be read: {exc}") from None
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a shape mismatch
        raise CheckpointError(f"{path} does not match its config: {str(exc)[:300]}") from None
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(f"{path} does not match its config: missing {result.missing_keys[:5]}, "
                              f"unexpected {result.unexpected_keys[:5]}")
    for name, tensor in state.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise CheckpointError(f"{path}: weight {name} holds NaN or inf")
    return model.eval(), doc.get("meta", {})


def warm_start(model, path, skip=(), adapt=None) -> list[str]:
    """Load a checkpoint's weights into ``model`` before training (``--init``): layers the checkpoint
    lacks keep their fresh init and are returned; weights the model has no place for are an error.
    Weights under the ``skip`` prefixes are not taken (those parts come from elsewhere); ``adapt``
    (state dict -> state dict) may reshape the rest first (a grown vocabulary)."""
    from safetensors.torch import load_file

    path = pathlib.Path(path)
    if not (path / "model.safetensors").is_file():
        raise CheckpointError(f"--init {path}: no model.safetensors there")
    state = {k: v for k, v in load_file(str(path / "model.safetensors")).items()
             if not any(k.startswith(p + ".") for p in skip)}
    if adapt is not None:
        state = adapt(state)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a shape mismatch
        raise CheckpointError(f"--init {path} does not fit this model: {str(exc)[:300]}") from None
    if unexpected:
        raise CheckpointError(f"--init {path}: weights this model has no place for: {unexpected}")
    return missing
