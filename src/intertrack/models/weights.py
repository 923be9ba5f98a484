"""Trained weights: fp16 safetensors with a JSON header (architecture config + provenance),
committed under ``intertrack/weights/`` with a model card next to each file."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from torch import nn

from intertrack.data.files import _umask, atomic_path

__all__ = ["WEIGHTS_DIR", "file_id", "load_state", "packaged_weights", "resume_checkpoint", "save_state", "weights_id"]

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


def packaged_weights(name: str) -> Path:
    path = WEIGHTS_DIR / f"{name}.safetensors"
    if not path.exists():
        raise FileNotFoundError(
            f"packaged weights {path.name} not found in {WEIGHTS_DIR}; train them (see the model cards there) "
            "or pass a path to your own checkpoint"
        )
    return path


def save_state(path: str | os.PathLike, model: nn.Module, metadata: dict) -> Path:
    """Weights as fp16 safetensors; ``metadata`` (JSON-serialisable) goes into the header."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().to(torch.float16 if v.is_floating_point() else v.dtype).contiguous().cpu()
               for k, v in model.state_dict().items()}  # fmt: skip
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"intertrack": json.dumps(metadata)})
        os.chmod(tmp, 0o666 & ~_umask())  # safetensors re-creates the file with mode 0600
    return path


def load_state(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """(float32 state dict, metadata) from a file written by :func:`save_state`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"weights file {path} not found")
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads((f.metadata() or {}).get("intertrack", "{}"))
        state = {k: f.get_tensor(k) for k in f.keys()}
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}, meta


def file_id(path: str | os.PathLike) -> str:
    """Resolved path, size and mtime of a file: a stage that reads it is recomputed when it changes."""
    p = Path(path)
    st = p.stat()
    return f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}"


def weights_id(path: str | os.PathLike | None, packaged: str, what: str) -> str:
    """:func:`file_id` of a weights file (default: the packaged ``packaged``); a clear error naming
    ``what`` when it is missing."""
    p = Path(path) if path else packaged_weights(packaged)
    if not p.is_file():
        raise FileNotFoundError(f"{what} weights {p} not found")
    return file_id(p)


def resume_checkpoint(path: str | os.PathLike, model: nn.Module, optimizer: torch.optim.Optimizer) -> int:
    """Load a training checkpoint (``{"model", "optimizer", "step"}``, written by the training
    commands) into ``model`` and ``optimizer`` when ``path`` exists; returns its step (0 if none)."""
    import logging

    path = Path(path)
    if not path.exists():
        return 0
    state = torch.load(path, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    step = int(state["step"])
    logging.getLogger(__name__).info("resuming %s at step %d", path, step)
    return step

