"""PointNet++ set operations in pure torch: farthest point sampling, k-nearest grouping with a radius
cap, gathering and 3-NN inverse-distance interpolation (the CUDA extensions of PVCNN2/PVD, for CPU).

All functions take batched clouds ``(B, N, 3)`` and index tensors ``(B, M[, K])`` into them.
"""

from __future__ import annotations

import torch
from jaxtyping import Float, Int
from torch import Tensor

__all__ = ["farthest_point_sample", "gather", "group_knn", "three_nn_interpolate"]


def gather(x: Float[Tensor, "B C N"], idx: Int[Tensor, "B ..."]) -> Float[Tensor, "B C ..."]:
    """Features of the indexed points: ``out[b, :, ...] = x[b, :, idx[b, ...]]``."""
    b, c, _ = x.shape
    flat = idx.reshape(b, 1, -1).expand(-1, c, -1)
    return torch.gather(x, 2, flat).reshape(b, c, *idx.shape[1:])


@torch.no_grad()
def farthest_point_sample(points: Float[Tensor, "B N 3"], m: int, *, start: int = 0) -> Int[Tensor, "B M"]:
    """Indices of ``m`` points chosen greedily, each the farthest from those already chosen,
    beginning with point ``start``. ``m`` must not exceed N."""
    b, n, _ = points.shape
    if not 0 < m <= n:
        raise ValueError(f"cannot sample {m} of {n} points")
    idx = torch.empty(b, m, dtype=torch.long, device=points.device)
    dist = torch.full((b, n), float("inf"), dtype=points.dtype, device=points.device)
    cur = torch.full((b,), start, dtype=torch.long, device=points.device)
    ar = torch.arange(b, device=points.device)
    for i in range(m):
        idx[:, i] = cur
        d = (points - points[ar, cur][:, None]).square().sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(-1)
    return idx


@torch.no_grad()
def group_knn(
    centres: Float[Tensor, "B M 3"], points: Float[Tensor, "B N 3"], k: int, *, radius: float | None = None
) -> Int[Tensor, "B M K"]:
    """The ``k`` nearest points to each centre; with ``radius``, neighbours farther than it are
    replaced by the nearest one (ball query with a kNN fallback, so every group is full)."""
    k = min(k, points.shape[1])
    d = torch.cdist(centres, points)
    dk, idx = d.topk(k, dim=-1, largest=False)
    if radius is not None:
        idx = torch.where(dk <= radius, idx, idx[..., :1])
    return idx


def three_nn_interpolate(
    dst: Float[Tensor, "B N 3"], src: Float[Tensor, "B M 3"], feats: Float[Tensor, "B C M"], *, eps: float = 1e-8
) -> Float[Tensor, "B C N"]:
    """Features at ``dst`` interpolated from the 3 nearest ``src`` points with inverse-distance weights."""
    k = min(3, src.shape[1])
    with torch.no_grad():
        d, idx = torch.cdist(dst, src).topk(k, dim=-1, largest=False)
        w = 1.0 / (d + eps)
        w = w / w.sum(-1, keepdim=True)
    return (gather(feats, idx) * w[:, None]).sum(-1)
