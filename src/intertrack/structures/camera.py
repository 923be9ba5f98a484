"""Pinhole camera (OpenCV convention: x right, y down, z forward; K in pixels)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["Camera", "validate_intrinsics"]


def validate_intrinsics(K: object, *, where: str = "K") -> np.ndarray:
    """Return ``K`` as a float64 (3, 3) array or raise ``ValueError`` naming ``where``."""
    try:
        arr = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: intrinsics must be a 3x3 matrix of numbers ({e})") from None
    if arr.shape != (3, 3):
        raise ValueError(f"{where}: intrinsics must be 3x3, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: intrinsics contain NaN or inf")
    if arr[0, 0] <= 0 or arr[1, 1] <= 0:
        raise ValueError(f"{where}: focal lengths must be positive, got fx={arr[0, 0]}, fy={arr[1, 1]}")
    if not np.allclose(arr[2], [0, 0, 1]) or arr[1, 0] != 0:
        raise ValueError(f"{where}: intrinsics must be upper-triangular with last row [0, 0, 1], got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``K`` (3, 3) in pixels for an image of ``width`` x ``height``."""

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", validate_intrinsics(self.K))
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> Camera:
        f = 0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2)
        return cls(np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]), width, height)

    def scaled(self, factor: float) -> Camera:
        """The same camera for the image resized by ``factor``."""
        S = np.diag([factor, factor, 1.0])
        return Camera(S @ self.K, round(self.width * factor), round(self.height * factor))

    def K_tensor(self, like: Tensor | None = None) -> Tensor:
        K = torch.as_tensor(self.K)
        return K.to(like) if like is not None else K

    def project(self, points_cam: Float[Tensor, "... N 3"]) -> Float[Tensor, "... N 2"]:
        """Pixel coordinates (u right, v down) of camera-space points (z > 0)."""
        K = self.K_tensor(points_cam)
        uvw = points_cam @ K.T
        return uvw[..., :2] / uvw[..., 2:3].clamp_min(1e-9)

    def unproject(self, uv: Float[Tensor, "... N 2"], depth: Float[Tensor, "... N"]) -> Float[Tensor, "... N 3"]:
        K = self.K_tensor(uv)
        x = (uv[..., 0] - K[0, 2]) / K[0, 0]
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        return torch.stack([x * depth, y * depth, depth], dim=-1)
