"""Gaussian diffusion for point clouds: the linear-beta schedule of HDM/PC2 and a DDIM sampler.

Conventions (DDPM, Ho et al. 2020; DDIM, Song et al. 2021): ``alpha_bar[t] = prod_{s<=t} (1 - beta_s)``
for ``t = 0 .. T-1``; ``x_t = sqrt(alpha_bar[t]) x_0 + sqrt(1 - alpha_bar[t]) eps``; the network predicts
``eps``. HDM's schedule: T = 1000, betas linear from 1e-5 to 8e-3, on clouds scaled to radius ~3.5.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["NoiseSchedule", "ddim_timesteps"]


class NoiseSchedule:
    """Linear betas over ``num_steps`` training steps."""

    def __init__(self, num_steps: int = 1000, beta_start: float = 1e-5, beta_end: float = 8e-3):
        if num_steps < 2 or not 0 < beta_start <= beta_end < 1:
            raise ValueError(f"bad schedule: num_steps={num_steps}, betas {beta_start}..{beta_end}")
        self.num_steps = int(num_steps)
        self.betas = torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float64)
        self.alpha_bar = torch.cumprod(1 - self.betas, 0)

    def _ab(self, t: Tensor, like: Tensor) -> Tensor:
        """alpha_bar at integer steps ``t`` (``t < 0`` means the clean signal, alpha_bar = 1),
        shaped to broadcast against ``like`` (B, ...)."""
        t = torch.as_tensor(t, dtype=torch.long)
        ab = torch.where(t >= 0, self.alpha_bar[t.clamp_min(0)], torch.ones((), dtype=torch.float64))
        return ab.to(like.dtype).reshape(-1, *([1] * (like.ndim - 1))).to(like.device)

    def q_sample(self, x0: Float[Tensor, "B ..."], t: Tensor, eps: Float[Tensor, "B ..."]) -> Tensor:
        """``x_t`` from ``x_0`` and the noise ``eps`` at steps ``t`` (B,)."""
        ab = self._ab(t, x0)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps

    def predict_x0(self, x_t: Tensor, t: Tensor, eps: Tensor) -> Tensor:
        ab = self._ab(t, x_t)
        return (x_t - (1 - ab).sqrt() * eps) / ab.sqrt()

    def eps_from_x0(self, x_t: Tensor, t: Tensor, x0: Tensor) -> Tensor:
        """The noise that takes ``x0`` to ``x_t`` at steps ``t`` (the inverse of :meth:`predict_x0`)."""
        ab = self._ab(t, x_t)
        return (x_t - ab.sqrt() * x0) / (1 - ab).sqrt()

    def ddim_step(
        self, x_t: Tensor, eps: Tensor, t: Tensor, t_prev: Tensor, *, eta: float = 1.0, noise: Tensor | None = None
    ) -> Tensor:
        """One DDIM update from step ``t`` to ``t_prev`` (``-1`` = the end). ``eta = 0`` is the
        deterministic sampler; ``eta = 1`` has DDPM's variance (HDM's setting); ``noise`` is the
        standard normal draw used when ``eta > 0``."""
        ab, ab_prev = self._ab(t, x_t), self._ab(t_prev, x_t)
        x0 = (x_t - (1 - ab).sqrt() * eps) / ab.sqrt()
        sigma = eta * ((1 - ab_prev) / (1 - ab)).sqrt() * (1 - ab / ab_prev).clamp_min(0).sqrt()
        out = ab_prev.sqrt() * x0 + (1 - ab_prev - sigma**2).clamp_min(0).sqrt() * eps
        if eta > 0:
            if noise is None:
                raise ValueError("ddim_step with eta > 0 needs a noise tensor")
            out = out + sigma * noise
        return out


def ddim_timesteps(num_steps: int, *, start: int = 999) -> np.ndarray:
    """``num_steps`` integer steps from ``start`` down to 0, evenly spaced (the sampler visits
    ``t[0] -> t[1] -> ... -> t[-1] -> end``)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if start < 0:
        raise ValueError(f"start must be >= 0, got {start}")
    t = np.unique(np.linspace(0, start, min(num_steps, start + 1)).round().astype(np.int64))[::-1]
    return t.copy()
