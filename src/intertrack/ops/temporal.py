"""Finite differences along time."""

from __future__ import annotations

from torch import Tensor

__all__ = ["acceleration", "velocity"]


def velocity(x: Tensor, *, dim: int = 0) -> Tensor:
    """First difference ``x[t+1] - x[t]`` along ``dim`` (length T-1)."""
    if x.shape[dim] < 2:
        raise ValueError(f"velocity needs at least 2 steps along dim {dim}, got {x.shape[dim]}")
    return x.narrow(dim, 1, x.shape[dim] - 1) - x.narrow(dim, 0, x.shape[dim] - 1)


def acceleration(x: Tensor, *, dim: int = 0) -> Tensor:
    """Second difference ``x[t+1] - 2 x[t] + x[t-1]`` along ``dim`` (length T-2)."""
    n = x.shape[dim]
    if n < 3:
        raise ValueError(f"acceleration needs at least 3 steps along dim {dim}, got {n}")
    return x.narrow(dim, 2, n - 2) - 2 * x.narrow(dim, 1, n - 2) + x.narrow(dim, 0, n - 2)
