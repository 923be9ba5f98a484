"""Random subsets of per-frame point sets, without replacement: numpy (:func:`random_subset`) and
torch (:func:`random_subset_torch`) for the stages that hold their points in either."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["random_subset", "random_subset_torch"]


def random_subset(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(T, min(N, n), 3): a random subset of each frame's points (T, N, 3), without replacement."""
    if points.shape[1] <= n:
        return points
    idx = np.stack([rng.choice(points.shape[1], n, replace=False) for _ in range(points.shape[0])])
    return np.take_along_axis(points, idx[..., None], axis=1)


def random_subset_torch(points: Tensor, n: int, generator: torch.Generator) -> Tensor:
    """(T, min(N, n), 3): :func:`random_subset` for a tensor, drawn from a torch ``generator``."""
    if points.shape[1] <= n:
        return points
    idx = torch.stack([torch.randperm(points.shape[1], generator=generator)[:n] for _ in range(points.shape[0])])
    return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))
