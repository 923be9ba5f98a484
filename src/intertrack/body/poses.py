"""Plausible random body poses from anatomical ranges of motion.

Each entry of :data:`RANGES` is a joint (or a chain, such as the whole spine) with three degrees of
freedom in degrees: flexion (the bone swings towards the body's front), abduction (the bone swings
away from the midline, or the trunk bends sideways) and twist (about the bone). Angles are drawn
from a normal distribution (``mean``, ``sd``) truncated to (``lo``, ``hi``).

The axes come from each model's rest skeleton, so one table serves every model whatever its rest
pose. The shoulder's abduction is the arm's absolute elevation from hanging straight down, so an
A-pose (Anny) and a T-pose (SMPL) give the same distribution of arm poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["RANGES", "Dof", "JointRange", "PoseSampler"]

FORWARD = (0.0, 0.0, 1.0)  # canonical frame: +Z is the body's front, +Y up, +X the body's left


@dataclass(frozen=True)
class Dof:
    mean: float = 0.0
    sd: float = 0.0
    lo: float = 0.0
    hi: float = 0.0


@dataclass(frozen=True)
class JointRange:
    """Range of motion of one joint; ``bone`` is (from, to) shared-joint names giving its direction."""

    bone: tuple[str, str]
    flex: Dof
    abd: Dof
    twist: Dof
    absolute_elevation: bool = False


def _sym(name: str, r: JointRange) -> dict[str, JointRange]:
    a, b = r.bone
    return {
        f"left_{name}": JointRange((f"left_{a}" if a != "spine3" else a, f"left_{b}"), r.flex, r.abd, r.twist, r.absolute_elevation),
        f"right_{name}": JointRange((f"right_{a}" if a != "spine3" else a, f"right_{b}"), r.flex, r.abd, r.twist, r.absolute_elevation),
    }


RANGES: dict[str, JointRange] = {
    "spine": JointRange(("pelvis", "neck"), Dof(8, 15, -25, 70), Dof(0, 7, -25, 25), Dof(0, 12, -40, 40)),
    "neck": JointRange(("neck", "head"), Dof(5, 12, -35, 45), Dof(0, 8, -30, 30), Dof(0, 18, -60, 60)),
    **_sym("collar", JointRange(("spine3", "shoulder"), Dof(0, 4, -12, 12), Dof(0, 5, -10, 20), Dof())),
    **_sym("shoulder", JointRange(("shoulder", "elbow"), Dof(15, 30, -45, 150), Dof(35, 20, 0, 150), Dof(0, 20, -70, 70), True)),
    **_sym("elbow", JointRange(("elbow", "wrist"), Dof(35, 35, 0, 145), Dof(), Dof(0, 30, -80, 80))),
    **_sym("wrist", JointRange(("wrist", "hand"), Dof(0, 20, -60, 60), Dof(0, 10, -20, 30), Dof())),
    **_sym("hip", JointRange(("hip", "knee"), Dof(12, 25, -25, 115), Dof(3, 6, -15, 40), Dof(0, 10, -35, 35))),
    **_sym("knee", JointRange(("knee", "ankle"), Dof(-15, 25, -140, 0), Dof(), Dof(0, 4, -10, 10))),
    **_sym("ankle", JointRange(("ankle", "foot"), Dof(0, 12, -35, 30), Dof(0, 6, -20, 20), Dof())),
}
"""Ranges of motion (degrees) of the joints that :class:`PoseSampler` moves."""


def _truncated_normal(d: Dof, n: int, generator: torch.Generator | None) -> Tensor:
    if d.sd == 0:
        return torch.full((n,), float(d.mean), dtype=torch.float64)
    lo, hi = (d.lo - d.mean) / d.sd, (d.hi - d.mean) / d.sd
    normal = torch.distributions.Normal(0.0, 1.0)
    cdf_lo, cdf_hi = normal.cdf(torch.tensor(lo)), normal.cdf(torch.tensor(hi))
    u = torch.rand(n, generator=generator, dtype=torch.float64)
    z = normal.icdf((cdf_lo + u * (cdf_hi - cdf_lo)).clamp(1e-9, 1 - 1e-9).float()).double()
    return (d.mean + d.sd * z).clamp(d.lo, d.hi)


def _side(name: str) -> float:
    return 1.0 if name.startswith("left_") else -1.0 if name.startswith("right_") else 0.0


class PoseSampler:
    """Draws joint rotations for a model.

    ``rest_joints``: the 25 shared joints at rest in the canonical frame (25, 3), ``targets``: for
    each entry of :data:`RANGES`, the model's pose-joint indices that share its rotation (a chain
    such as the spine splits it evenly).
    """

    def __init__(self, rest_joints: Tensor, joint_names: tuple[str, ...], targets: dict[str, list[int]]):
        unknown = set(targets) - set(RANGES)
        if unknown:
            raise ValueError(f"no range of motion for {sorted(unknown)}")
        self.targets = targets
        idx = {n: i for i, n in enumerate(joint_names)}
        self.dirs: dict[str, Tensor] = {}
        for name in targets:
            a, b = RANGES[name].bone
            d = (rest_joints[idx[b]] - rest_joints[idx[a]]).double()
            self.dirs[name] = d / d.norm()

    def rotations(self, name: str, flex: Tensor, abd: Tensor, twist: Tensor) -> Tensor:
        """Axis-angle (n, 3) of joint ``name`` for anatomical angles in degrees (each (n,))."""
        r = RANGES[name]
        d = self.dirs[name]
        fwd = torch.tensor(FORWARD, dtype=torch.float64)
        flex, abd, twist = (torch.deg2rad(torch.as_tensor(x, dtype=torch.float64)) for x in (flex, abd, twist))
        if r.absolute_elevation:  # abduction given as the elevation from hanging down (-Y)
            abd = abd - torch.arccos((-d[1]).clamp(-1, 1))
        side = _side(name)
        abd_axis = fwd * (side if side != 0 else 1.0)
        R_abd = axis_angle_to_matrix(abd[:, None] * abd_axis)
        R_twist = axis_angle_to_matrix(twist[:, None] * d)
        d1 = R_abd @ d  # the bone after abduction
        flex_axis = torch.linalg.cross(d1, fwd.expand_as(d1), dim=-1)
        norm = flex_axis.norm(dim=-1, keepdim=True)
        lateral = torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64).expand_as(flex_axis)
        flex_axis = torch.where(norm > 0.1, flex_axis / norm.clamp_min(1e-9), lateral)
        R_flex = axis_angle_to_matrix(flex[:, None] * flex_axis)
        return matrix_to_axis_angle(R_flex @ R_abd @ R_twist)

    def pose(self, angles: dict[str, tuple[float, float, float]], num_pose_joints: int) -> Tensor:
        """A body pose (num_pose_joints, 3) from anatomical angles in degrees per joint of
        :data:`RANGES` (missing joints: their mean, i.e. a relaxed stance; chains split evenly)."""
        out = torch.zeros(num_pose_joints, 3, dtype=torch.float64)
        for name, joint_ids in self.targets.items():
            r = RANGES[name]
            f, a, t = angles.get(name, (r.flex.mean, r.abd.mean, r.twist.mean))
            aa = self.rotations(name, torch.tensor([f]), torch.tensor([a]), torch.tensor([t]))[0]
            out[joint_ids] = aa / len(joint_ids)
        return out

    def sample(self, n: int, num_pose_joints: int, *, generator: torch.Generator | None = None) -> Tensor:
        """Axis-angle rotations (n, num_pose_joints, 3), float64."""
        out = torch.zeros(n, num_pose_joints, 3, dtype=torch.float64)
        for name, joint_ids in self.targets.items():
            r = RANGES[name]
            angles = [_truncated_normal(x, n, generator) for x in (r.flex, r.abd, r.twist)]
            aa = self.rotations(name, *angles) / len(joint_ids)
            out[:, joint_ids] = aa[:, None]
        return out
