"""PointNet++ set operations in pure torch: farthest point sampling, k-nearest grouping with a radius
cap, gathering and 3-NN inverse-distance interpolation (the CUDA extensions of PVCNN2/PVD, for CPU).

All functions take batched clouds ``(B, N, 3)`` and index tensors ``(B, M[, K])`` into them.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from intertrack.ops.knn import knn

__all__ = ["farthest_point_sample", "gather", "group_knn", "sparse_weighted_sum", "three_nn_interpolate", "use_sparse"]


def gather(x: Float[Tensor, "B C N"], idx: Int[Tensor, "B ..."]) -> Float[Tensor, "B C ..."]:
    """Features of the indexed points: ``out[b, :, ...] = x[b, :, idx[b, ...]]``."""
    b, c, _ = x.shape
    flat = idx.reshape(b, 1, -1).expand(-1, c, -1)
    return torch.gather(x, 2, flat).reshape(b, c, *idx.shape[1:])


def use_sparse(values: Tensor, weights: Tensor) -> bool:
    """Whether :func:`sparse_weighted_sum` serves: values on a CPU in float32/64, weights (or what
    they are made from) that need no gradient (the sparse product differentiates in the values only)."""
    return values.device.type == "cpu" and values.dtype in (torch.float32, torch.float64) and not weights.requires_grad


def sparse_weighted_sum(values: Float[Tensor, "B M C"], idx: Int[Tensor, "B N K"], weights: Float[Tensor, "B N K"]) -> Float[Tensor, "B N C"]:
    """``out[b, n] = sum_k weights[b, n, k] * values[b, idx[b, n, k]]`` as one sparse (B N x B M)
    CSR matrix times the values: one pass forward and the transposed product backward, where K
    gathers and their scatters cost 2-8x more on a CPU (trilinear devoxelization, 3-NN
    interpolation; ``benchmarks/bench_pointops.py``). Differentiable in ``values``."""
    b, m, c = values.shape
    n, k = idx.shape[1:]
    cols = idx + torch.arange(b, device=idx.device)[:, None, None] * m
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        rows = torch.arange(0, b * n * k + 1, k, device=idx.device)
        S = torch.sparse_csr_tensor(rows, cols.reshape(-1), weights.reshape(-1).to(values.dtype), (b * n, b * m))
    return torch.sparse.mm(S, values.reshape(b * m, c)).reshape(b, n, c)


@torch.no_grad()
def farthest_point_sample(points: Float[Tensor, "B N 3"], m: int, *, start: int = 0) -> Int[Tensor, "B M"]:
    """Indices of ``m`` points chosen greedily, each the farthest from those already chosen,
    beginning with point ``start``. ``m`` must not exceed N. On a CPU the loop runs in numpy (4-5x
    faster than torch's per-operation overhead allows at HDM's 2,048 points; the same indices,
    squared distances summed x, y, z in the same order)."""
    n = points.shape[1]
    if not 0 < m <= n:
        raise ValueError(f"cannot sample {m} of {n} points")
    if points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64):
        return torch.from_numpy(_fps_numpy(points.detach().numpy(), m, start))
    return _fps_torch(points.detach(), m, start)


def _fps_torch(points: Tensor, m: int, start: int) -> Tensor:
    b, n, _ = points.shape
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


def _fps_numpy(p: np.ndarray, m: int, start: int) -> np.ndarray:
    b, n, _ = p.shape
    x, y, z = (np.ascontiguousarray(p[..., k]) for k in range(3))
    idx = np.empty((b, m), np.int64)
    dist = np.full((b, n), np.inf, p.dtype)
    d, t = np.empty_like(dist), np.empty_like(dist)
    cur = np.full(b, start, np.int64)
    ar = np.arange(b)
    for i in range(m):
        idx[:, i] = cur
        np.subtract(x, x[ar, cur][:, None], out=d)
        np.multiply(d, d, out=d)
        for c in (y, z):
            np.subtract(c, c[ar, cur][:, None], out=t)
            np.multiply(t, t, out=t)
            np.add(d, t, out=d)
        np.minimum(dist, d, out=dist)
        cur = dist.argmax(-1)
    return idx


DENSE_PAIRS = 1 << 16
"""Neighbour searches of at most this many query x point pairs use the dense distance matrix."""


def _nearest_k(query: Tensor, points: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Distances and indices (B, M, k), nearest first, of the ``k`` nearest ``points`` to each of
    ``query``: k-d trees on a CPU for large searches (:func:`intertrack.ops.knn.knn`; 2-2.4x faster
    than the dense distance matrix at HDM's larger sizes, e.g. 16,384 points to 512 centres; slower
    below ~65,000 pairs: ``benchmarks/bench_pointops.py``), the dense matrix otherwise."""
    if query.device.type == "cpu" and query.shape[1] * points.shape[1] > DENSE_PAIRS:
        return knn(query, points, k)
    return torch.cdist(query, points).topk(k, dim=-1, largest=False)


@torch.no_grad()
def group_knn(
    centres: Float[Tensor, "B M 3"], points: Float[Tensor, "B N 3"], k: int, *, radius: float | None = None
) -> Int[Tensor, "B M K"]:
    """The ``k`` nearest points to each centre; with ``radius``, neighbours farther than it are
    replaced by the nearest one (ball query with a kNN fallback, so every group is full)."""
    k = min(k, points.shape[1])
    dk, idx = _nearest_k(centres, points, k)
    if radius is not None:
        idx = torch.where(dk <= radius, idx, idx[..., :1])
    return idx


def three_nn_interpolate(
    dst: Float[Tensor, "B N 3"], src: Float[Tensor, "B M 3"], feats: Float[Tensor, "B C M"], *, eps: float = 1e-8
) -> Float[Tensor, "B C N"]:
    """Features at ``dst`` interpolated from the 3 nearest ``src`` points with inverse-distance weights."""
    k = min(3, src.shape[1])
    with torch.no_grad():
        d, idx = _nearest_k(dst, src, k)
        w = 1.0 / (d + eps)
        w = w / w.sum(-1, keepdim=True)
    if use_sparse(feats, w):
        return sparse_weighted_sum(feats.transpose(1, 2), idx, w).transpose(1, 2)
    return (gather(feats, idx) * w[:, None]).sum(-1)
