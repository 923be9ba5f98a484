"""Body parameters and body-model outputs shared by every body model."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["BodyOutput", "BodyParams"]


class BodyOutput(NamedTuple):
    """``vertices`` (B, V, 3) and the 25 shared ``joints`` (B, 25, 3), in the same frame as the params."""

    vertices: Tensor
    joints: Tensor


@dataclass
class BodyParams:
    """Batched parameters of a body model (leading dim B).

    The posed body is ``scale * M(body_pose, shape, global_orient) + transl``, where ``M`` poses the
    model in its canonical frame (Y up, +Z forward, +X the body's left; root joint near the origin)
    and ``global_orient`` rotates about the root joint.

    - ``global_orient`` (B, 3): axis-angle of the root.
    - ``body_pose`` (B, P, 3): axis-angle of each posable joint w.r.t. its parent, expressed in
      axes aligned with the canonical frame at rest (SMPL's convention); ``P`` and the order are the
      model's ``pose_joint_names``.
    - ``shape`` (B, S): SMPL betas, or Anny phenotype values in [0, 1] (``shape_names``).
    - ``transl`` (B, 3) and ``scale`` (B,).
    """

    global_orient: Tensor
    body_pose: Tensor
    shape: Tensor
    transl: Tensor
    scale: Tensor

    def __post_init__(self) -> None:
        b = self.global_orient.shape[0]
        expect = {
            "global_orient": (b, 3),
            "transl": (b, 3),
            "scale": (b,),
        }
        for name, shp in expect.items():
            if tuple(getattr(self, name).shape) != shp:
                raise ValueError(f"BodyParams.{name} must have shape {shp}, got {tuple(getattr(self, name).shape)}")
        if self.body_pose.ndim != 3 or self.body_pose.shape[0] != b or self.body_pose.shape[2] != 3:
            raise ValueError(f"BodyParams.body_pose must be (B={b}, P, 3), got {tuple(self.body_pose.shape)}")
        if self.shape.ndim != 2 or self.shape.shape[0] != b:
            raise ValueError(f"BodyParams.shape must be (B={b}, S), got {tuple(self.shape.shape)}")

    @property
    def batch_size(self) -> int:
        return self.global_orient.shape[0]

    def to(self, *args, **kwargs) -> BodyParams:
        return replace(self, **{f.name: getattr(self, f.name).to(*args, **kwargs) for f in fields(self)})

    def detach(self) -> BodyParams:
        return replace(self, **{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def __getitem__(self, idx) -> BodyParams:
        if isinstance(idx, int):
            idx = slice(idx, idx + 1)
        return replace(self, **{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def cat(items: list[BodyParams]) -> BodyParams:
        return BodyParams(**{f.name: torch.cat([getattr(p, f.name) for p in items]) for f in fields(BodyParams)})

    def to_numpy(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Flat dict for ``np.savez`` (keys ``prefix + field``)."""
        return {prefix + f.name: getattr(self, f.name).detach().cpu().numpy() for f in fields(self)}

    @classmethod
    def from_numpy(cls, data, prefix: str = "", *, dtype: torch.dtype = torch.float32) -> BodyParams:
        missing = [prefix + f.name for f in fields(cls) if prefix + f.name not in data]
        if missing:
            raise KeyError(f"body params missing keys: {', '.join(missing)}")
        return cls(**{f.name: torch.as_tensor(np.asarray(data[prefix + f.name]), dtype=dtype) for f in fields(cls)})
