"""Pose prior for the temporal human optimisation.

A Gaussian on the body pose (axis-angle of every pose joint, flattened) fitted to samples of the
model's anatomical pose distribution (:mod:`intertrack.body.poses`: ranges of motion per joint),
with a variance floor (``floor_deg``) so that joints the distribution never moves (e.g. Anny's
twist bones) are held near rest but not frozen. The loss is the squared Mahalanobis distance / 2,
i.e. the negative log-likelihood up to a constant. We use this instead of a GMM on motion capture
because the licensed mocap priors (VPoser, the IP-Net GMM) are for SMPL only and our default body
is Anny; the same prior serves every body model.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from intertrack.body.base import BodyModel

__all__ = ["GaussianPosePrior"]


class GaussianPosePrior(nn.Module):
    """``prior(body_pose (B, P, 3)) -> (B,)`` squared Mahalanobis distance / 2."""

    def __init__(self, mean: Tensor, precision: Tensor):
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("precision", precision)

    @classmethod
    @torch.no_grad()
    def fit(cls, body: BodyModel, *, samples: int = 8000, floor_deg: float = 5.0, seed: int = 0) -> GaussianPosePrior:
        g = torch.Generator().manual_seed(seed)
        x = body.pose_sampler.sample(samples, body.num_pose_joints, generator=g).reshape(samples, -1).double()
        mean = x.mean(0)
        cov = torch.cov(x.T) + torch.eye(x.shape[1], dtype=x.dtype) * math.radians(floor_deg) ** 2
        return cls(mean.to(body.dtype), torch.linalg.inv(cov).to(body.dtype))

    def forward(self, body_pose: Tensor) -> Tensor:
        d = body_pose.reshape(body_pose.shape[0], -1) - self.mean
        return 0.5 * ((d @ self.precision) * d).sum(-1)
