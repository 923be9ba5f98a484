"""Rotations. Matrices at interfaces; 6D inside networks; conversions through roma.

6D convention (Zhou et al. 2019): the first two *columns* of the rotation matrix, stacked as
``[R[:, 0], R[:, 1]]`` (shape (..., 6)); decoding is Gram-Schmidt on those columns.
Axis-angle: a rotation vector (axis * angle in radians), (..., 3).
All functions accept any leading batch dims.
"""

from __future__ import annotations

import math

import roma
import torch
from jaxtyping import Float
from torch import Tensor

__all__ = [
    "axis_angle_to_matrix",
    "chordal_mean",
    "geodesic_distance",
    "matrix_to_axis_angle",
    "matrix_to_rotation_6d",
    "random_rotations",
    "rotation_6d_to_matrix",
    "wrap_angle",
]


def wrap_angle(a):
    """Angles (radians; numpy or torch, any shape) wrapped into [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def rotation_6d_to_matrix(d6: Float[Tensor, "... 6"]) -> Float[Tensor, "... 3 3"]:
    """6D (two columns) -> rotation matrix by Gram-Schmidt (differentiable)."""
    if d6.shape[-1] != 6:
        raise ValueError(f"6D rotations need a last dim of 6, got {tuple(d6.shape)}")
    cols = d6.reshape(*d6.shape[:-1], 2, 3).transpose(-1, -2)  # (..., 3, 2)
    return roma.special_gramschmidt(cols)


def matrix_to_rotation_6d(R: Float[Tensor, "... 3 3"]) -> Float[Tensor, "... 6"]:
    """Rotation matrix -> 6D: its first two columns, concatenated."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


def axis_angle_to_matrix(aa: Float[Tensor, "... 3"]) -> Float[Tensor, "... 3 3"]:
    return roma.rotvec_to_rotmat(aa)


def matrix_to_axis_angle(R: Float[Tensor, "... 3 3"]) -> Float[Tensor, "... 3"]:
    return roma.rotmat_to_rotvec(R)


def geodesic_distance(
    R1: Float[Tensor, "... 3 3"], R2: Float[Tensor, "... 3 3"]
) -> Float[Tensor, "..."]:
    """Angle (radians, in [0, pi]) of the relative rotation ``R1^T R2``."""
    return roma.rotmat_geodesic_distance(R1, R2)


def chordal_mean(
    R: Float[Tensor, "... K 3 3"], weights: Float[Tensor, "... K"] | None = None, *, dim: int = -3
) -> Float[Tensor, "... 3 3"]:
    """Chordal L2 mean of rotations along ``dim`` (the rotation closest in Frobenius norm to the
    (weighted) arithmetic mean of the matrices), via a special Procrustes projection."""
    if dim >= 0:
        dim = dim - R.ndim
    if dim > -3:
        raise ValueError("dim must index a batch dim of (..., 3, 3) matrices")
    if weights is None:
        M = R.mean(dim=dim)
    else:
        w = weights / weights.sum(dim=dim + 2, keepdim=True).clamp_min(1e-12)
        M = (R * w[..., None, None]).sum(dim=dim)
    return roma.special_procrustes(M)


def random_rotations(
    n: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32
) -> Float[Tensor, "n 3 3"]:
    """Rotations drawn uniformly from SO(3) (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return roma.unitquat_to_rotmat(q).to(dtype)
