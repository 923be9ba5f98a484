"""Corruptions that make exact surface samples look like a per-frame reconstruction (HDM output).

HDM's points are unordered, noisy, sometimes miss a part (an occluded limb or object side) and
always come in a fixed number, so a missing part's density shows up elsewhere. These functions
reproduce that on clean samples; CorrAE trains on them and the ``noisy-gt`` benchmark source
(:mod:`intertrack.recon.noisy_gt`) uses them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["PointCorruption", "corrupt_points"]


@dataclass(frozen=True)
class PointCorruption:
    """How to corrupt a point cloud; lengths are fractions of the cloud's radius (max distance
    from its mean), so the same setting means the same for a body and a small object."""

    noise: float = 0.01
    """Std of Gaussian noise per coordinate (1% of the radius is ~1 cm on a body)."""
    noise_max: float | None = None
    """If set, each cloud draws its noise std uniformly in [noise, noise_max]."""
    holes: int = 1
    """Most holes per cloud (each drawn with probability ``hole_prob``)."""
    hole_prob: float = 0.5
    """Probability of each hole."""
    hole_radius: tuple[float, float] = (0.1, 0.25)
    """Radius range of a hole (a ball around a random point of the cloud whose points are removed)."""
    outliers: float = 0.0
    """Fraction of points replaced by uniform samples in the cloud's bounding box."""

    def __post_init__(self) -> None:
        if self.noise < 0 or (self.noise_max is not None and self.noise_max < self.noise):
            raise ValueError("noise must be >= 0 and noise_max >= noise")
        if not 0 <= self.hole_prob <= 1 or not 0 <= self.outliers < 1:
            raise ValueError("hole_prob must be in [0, 1] and outliers in [0, 1)")
        if self.hole_radius[0] < 0 or self.hole_radius[1] < self.hole_radius[0]:
            raise ValueError("hole_radius must be (low, high) with 0 <= low <= high")


def corrupt_points(
    points: Float[Tensor, "B N 3"], cfg: PointCorruption, *, generator: torch.Generator | None = None
) -> Float[Tensor, "B N 3"]:
    """Corrupted copies of ``points`` with the same number of points (unordered: shuffled).

    Points removed by holes are replaced by copies of remaining points (then noised), as a
    reconstruction that always outputs N points would put them somewhere on the visible surface.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    b, n, _ = points.shape
    dt, dev = points.dtype, points.device

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=generator, dtype=dt).to(dev)

    centre = points.mean(1, keepdim=True)
    radius = (points - centre).norm(dim=-1).amax(1)[:, None, None]  # (B, 1, 1)
    keep = torch.ones(b, n, dtype=torch.bool, device=dev)
    for _ in range(cfg.holes):
        use = rand(b) < cfg.hole_prob
        seed_idx = (rand(b) * n).long().clamp_max(n - 1)
        seed_pt = points[torch.arange(b, device=dev), seed_idx][:, None]  # (B, 1, 3)
        r = (cfg.hole_radius[0] + (cfg.hole_radius[1] - cfg.hole_radius[0]) * rand(b))[:, None] * radius[:, 0]
        inside = (points - seed_pt).norm(dim=-1) < r
        keep &= ~(inside & use[:, None])
    # never remove everything: keep at least a quarter of the cloud
    few = keep.sum(1) < n // 4
    keep[few] = True
    # resample: every output point is a random kept point
    weights = keep.to(dt)
    idx = torch.multinomial(weights.cpu(), n, replacement=True, generator=generator).to(dev)
    out = torch.gather(points, 1, idx[..., None].expand(-1, -1, 3))
    sigma = torch.full((b, 1, 1), cfg.noise, dtype=dt, device=dev)
    if cfg.noise_max is not None:
        sigma = cfg.noise + (cfg.noise_max - cfg.noise) * rand(b, 1, 1)
    out = out + torch.randn(b, n, 3, generator=generator, dtype=dt).to(dev) * sigma * radius
    if cfg.outliers > 0:
        n_out = round(cfg.outliers * n)
        lo, hi = points.amin(1, keepdim=True), points.amax(1, keepdim=True)
        out[:, :n_out] = lo + (hi - lo) * rand(b, n_out, 3)
    perm = torch.argsort(rand(b, n), dim=1)
    return torch.gather(out, 1, perm[..., None].expand(-1, -1, 3))
