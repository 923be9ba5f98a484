"""Random subsets of per-frame point sets (numpy; the stages' fixed target subsets)."""

from __future__ import annotations

import numpy as np

__all__ = ["random_subset"]


def random_subset(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(T, min(N, n), 3): a random subset of each frame's points (T, N, 3), without replacement."""
    if points.shape[1] <= n:
        return points
    idx = np.stack([rng.choice(points.shape[1], n, replace=False) for _ in range(points.shape[0])])
    return np.take_along_axis(points, idx[..., None], axis=1)
