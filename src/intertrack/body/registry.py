"""``load_body_model``: the one way to get a body model."""

from __future__ import annotations

import os

import torch

from intertrack.body.base import BodyModel

__all__ = ["BODY_MODELS", "load_body_model"]

BODY_MODELS = ("anny", "smpl", "smplh")


def load_body_model(
    name: str = "anny",
    *,
    topology: str | None = None,
    model_path: str | os.PathLike | None = None,
    gender: str = "neutral",
    dtype: torch.dtype = torch.float32,
) -> BodyModel:
    """A :class:`BodyModel` by name.

    - ``anny`` (default; no files needed): ``topology`` ``full`` (13,718 vertices, default) or
      ``tracking`` (1,229 vertices, the correspondence template).
    - ``smpl`` / ``smplh``: from files the user supplies (``model_path``, then
      ``$INTERTRACK_BODY_MODELS``, then the user cache); only the ``full`` topology.
    """
    if name == "anny":
        from intertrack.body.anny_model import AnnyBody

        return AnnyBody(topology or "full", dtype=dtype)
    if name in ("smpl", "smplh"):
        if topology not in (None, "full"):
            raise ValueError(f"{name} has only the 'full' topology, got {topology!r}")
        from intertrack.body.smpl_model import SmplBody

        return SmplBody(name, gender=gender, model_path=model_path, dtype=dtype)
    raise ValueError(f"unknown body model {name!r}; choose one of {', '.join(BODY_MODELS)}")
