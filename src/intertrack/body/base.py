"""The ``BodyModel`` interface every body model implements."""

from __future__ import annotations

import abc
from typing import Literal

import torch
from torch import Tensor, nn

from intertrack.body.joints import JOINT_NAMES
from intertrack.body.poses import PoseSampler
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle, random_rotations
from intertrack.structures.body import BodyOutput, BodyParams

__all__ = ["BodyModel"]


class BodyModel(nn.Module, abc.ABC):
    """A batched, differentiable body model in the canonical frame (Y up, +Z front, +X body-left).

    ``model(params)`` returns ``BodyOutput(vertices (B, V, 3), joints (B, 25, 3))`` for
    ``scale * M(pose, shape) + transl``; see :class:`~intertrack.structures.BodyParams`.
    """

    name: str
    topology: str
    joint_names: tuple[str, ...] = JOINT_NAMES
    pose_joint_names: tuple[str, ...]
    shape_names: tuple[str, ...]
    shape_bounds: tuple[float, float] | None = None  # valid range of every shape value, if bounded
    faces: Tensor  # (F, 3) long buffer

    def __init__(self) -> None:
        super().__init__()
        self._sampler: PoseSampler | None = None
        self._num_vertices = 0
        # follows .to(dtype/device): the model's float dtype and device
        self.register_buffer("_anchor", torch.zeros(0), persistent=False)

    # --- what a model implements -------------------------------------------------------------
    @abc.abstractmethod
    def _canonical(self, root_R: Tensor, pose_R: Tensor, shape: Tensor) -> tuple[Tensor, Tensor]:
        """Posed (vertices (B, V, 3), joints (B, 25, 3)) from root rotation (B, 3, 3), joint
        rotations (B, P, 3, 3) and shape (B, S), before scale and translation."""

    @abc.abstractmethod
    def mean_shape(self, batch_size: int) -> Tensor:
        """The model's average shape (B, S)."""

    @abc.abstractmethod
    def random_shape(self, batch_size: int, *, generator: torch.Generator | None) -> Tensor:
        """Plausible adult body shapes (B, S)."""

    def fit_bounds(self, population: Literal["adult", "any"] = "any") -> tuple[Tensor, Tensor] | None:
        """Per-value (lo (S,), hi (S,)) range a shape fit may use: ``any``, the model's valid range
        (``shape_bounds``; None when unbounded); ``adult``, the shapes of adults where the model's
        shape says how old the body is (Anny's age), else the same as ``any``."""
        if population not in ("adult", "any"):
            raise ValueError(f"population must be 'adult' or 'any', not {population!r}")
        if self.shape_bounds is None:
            return None
        n = len(self.shape_names)
        lo, hi = self.shape_bounds
        return torch.full((n,), float(lo), dtype=self.dtype), torch.full((n,), float(hi), dtype=self.dtype)

    @abc.abstractmethod
    def _pose_targets(self) -> dict[str, list[int]]:
        """For each range-of-motion entry in ``poses.RANGES``, the pose joints it drives."""

    @abc.abstractmethod
    def skinning_groups(self) -> tuple[Tensor, list[int]]:
        """Rigid parts for fitting: ``weights`` (V, 1 + P), how much each vertex counts in the rigid
        fit of the root (column 0) and of each pose joint (columns 1..P, ``pose_joint_names``
        order), and for each pose joint the column of its parent part (0 = the root)."""

    # --- shared -------------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return self._num_vertices

    @property
    def num_pose_joints(self) -> int:
        return len(self.pose_joint_names)

    @property
    def dtype(self) -> torch.dtype:
        return self._anchor.dtype

    @property
    def device(self) -> torch.device:
        return self._anchor.device

    def forward(self, params: BodyParams) -> BodyOutput:
        if params.body_pose.shape[1:] != (self.num_pose_joints, 3):
            raise ValueError(
                f"{self.name}: body_pose must be (B, {self.num_pose_joints}, 3), got {tuple(params.body_pose.shape)}"
            )
        if params.shape.shape[1] != len(self.shape_names):
            raise ValueError(f"{self.name}: shape must be (B, {len(self.shape_names)}), got {tuple(params.shape.shape)}")
        p = params.to(dtype=self.dtype, device=self.device)
        v, j = self._canonical(axis_angle_to_matrix(p.global_orient), axis_angle_to_matrix(p.body_pose), p.shape)
        s = p.scale[:, None, None]
        t = p.transl[:, None, :]
        return BodyOutput(s * v + t, s * j + t)

    def rest_params(self, batch_size: int = 1) -> BodyParams:
        """Zero pose, mean shape, identity placement."""
        z3 = torch.zeros(batch_size, 3, dtype=self.dtype, device=self.device)
        return BodyParams(
            global_orient=z3.clone(),
            body_pose=torch.zeros(batch_size, self.num_pose_joints, 3, dtype=self.dtype, device=self.device),
            shape=self.mean_shape(batch_size).to(self.dtype),
            transl=z3.clone(),
            scale=torch.ones(batch_size, dtype=self.dtype, device=self.device),
        )

    def standing_height(self, shape: Tensor, scale: Tensor | float = 1.0) -> Tensor:
        """Heights (metres, (B,)) of bodies of shapes ``shape`` (B, S) standing in the zero pose: the
        vertical extent of the mesh (soles to the top of the head), times ``scale`` ((B,) or one)."""
        p = self.rest_params(shape.shape[0])
        p.shape = shape.to(self.dtype)
        with torch.no_grad():
            y = self(p).vertices[..., 1]
        return (y.amax(1) - y.amin(1)) * torch.as_tensor(scale, dtype=self.dtype)

    def population_height(self, samples: int = 1000) -> tuple[float, float]:
        """The standing heights of the model's adults (``random_shape``, seeded with 0): their
        geometric mean (metres) and the standard deviation of their natural log. Computed once per
        model instance, 250 bodies at a time."""
        cached = getattr(self, "_population_height", None)
        if cached is not None and cached[0] == samples:
            return cached[1]
        g = torch.Generator().manual_seed(0)
        shapes = self.random_shape(samples, generator=g)
        logs = torch.cat([self.standing_height(shapes[a : a + 250]).double().log() for a in range(0, samples, 250)])
        stats = (float(logs.mean().exp()), float(logs.std()))
        self._population_height = (samples, stats)
        return stats

    def keypoint_weights(self) -> dict[str, Tensor] | None:
        """Named surface keypoints (COCO-WholeBody-style: ``nose``, ``left_eye``, ``left_ear``,
        ``left_shoulder`` ... ``left_big_toe``, ``left_heel``) as weights (V,) over this topology's
        vertices (each sums to 1), or None where the model has no keypoint regressor (the landmark
        map then uses the shared joints, :mod:`intertrack.body.landmarks`)."""
        return None

    def rest_joints(self) -> Tensor:
        with torch.no_grad():
            return self(self.rest_params(1)).joints[0]

    @property
    def pose_sampler(self) -> PoseSampler:
        """Anatomical pose helper on this model's rest skeleton (see :mod:`intertrack.body.poses`)."""
        if self._sampler is None:
            self._sampler = PoseSampler(self.rest_joints().cpu(), self.joint_names, self._pose_targets())
        return self._sampler

    def anatomical_pose(self, angles: dict[str, tuple[float, float, float]]) -> Tensor:
        """``body_pose`` (P, 3) from (flexion, abduction, twist) degrees per joint of ``poses.RANGES``."""
        return self.pose_sampler.pose(angles, self.num_pose_joints).to(self.dtype)

    def random_params(
        self,
        batch_size: int,
        *,
        generator: torch.Generator | None = None,
        orientation: Literal["upright", "any", "identity"] = "upright",
        random_shape: bool = True,
    ) -> BodyParams:
        """Plausible random bodies: poses drawn within anatomical ranges of motion
        (:mod:`intertrack.body.poses`), adult shapes from the model's shape distribution, and a
        root orientation that is upright with a random heading (``upright``), uniform over SO(3)
        (``any``) or the identity."""
        pose = self.pose_sampler.sample(batch_size, self.num_pose_joints, generator=generator)
        if orientation == "any":
            go = matrix_to_axis_angle(random_rotations(batch_size, generator=generator, dtype=torch.float64))
        elif orientation == "upright":
            yaw = (torch.rand(batch_size, generator=generator, dtype=torch.float64) * 2 - 1) * torch.pi
            tilt = torch.randn(batch_size, 3, generator=generator, dtype=torch.float64) * 0.05
            tilt[:, 1] = 0  # a few degrees off vertical, about a horizontal axis
            heading = torch.zeros(batch_size, 3, dtype=torch.float64)
            heading[:, 1] = yaw
            go = matrix_to_axis_angle(axis_angle_to_matrix(tilt) @ axis_angle_to_matrix(heading))
        elif orientation == "identity":
            go = torch.zeros(batch_size, 3, dtype=torch.float64)
        else:
            raise ValueError(f"orientation must be 'upright', 'any' or 'identity', got {orientation!r}")
        shape = self.random_shape(batch_size, generator=generator) if random_shape else self.mean_shape(batch_size)
        kw = {"dtype": self.dtype, "device": self.device}
        return BodyParams(
            global_orient=go.to(**kw),
            body_pose=pose.to(**kw),
            shape=shape.to(**kw),
            transl=torch.zeros(batch_size, 3, **kw),
            scale=torch.ones(batch_size, **kw),
        )

