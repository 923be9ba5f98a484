"""Nearest neighbours and Chamfer distance.

The search runs on the CPU with a KD-tree (scipy ``cKDTree``) under ``torch.no_grad``; distances
are then recomputed from the found indices with a gather, so the result is differentiable in both
point sets at the cost of one subtraction. On other devices a chunked brute-force search is used.
``knn_naive`` / ``chamfer_distance_naive`` are the dense references used by the tests.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from jaxtyping import Float
from scipy.spatial import cKDTree
from torch import Tensor

__all__ = [
    "CachedChamfer",
    "KNNResult",
    "chamfer_distance",
    "chamfer_distance_naive",
    "chamfer_from_indices",
    "distances_at",
    "kd_trees",
    "knn",
    "knn_naive",
    "nearest",
    "nearest_indices",
    "nearest_indices_pair",
    "safe_norm",
]

_TINY = 1e-24


class KNNResult(NamedTuple):
    """``dists[..., i, j]``: distance from ``x[..., i]`` to its j-th neighbour ``y[..., idx[..., i, j]]``."""

    dists: Tensor
    idx: Tensor


def safe_norm(v: Float[Tensor, "... D"]) -> Float[Tensor, "..."]:
    """Euclidean norm over the last dim with a zero (not NaN) gradient at the origin."""
    sq = (v * v).sum(-1)
    return torch.sqrt(sq.clamp_min(_TINY)) * (sq > 0)


def _check_points(x: Tensor, y: Tensor) -> None:
    if x.ndim < 2 or y.ndim < 2:
        raise ValueError(f"points must be (..., N, D); got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(f"point dims differ: {x.shape[-1]} vs {y.shape[-1]}")
    try:
        torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    except RuntimeError:
        raise ValueError(f"batch dims differ: {tuple(x.shape[:-2])} vs {tuple(y.shape[:-2])}") from None
    if x.shape[-2] == 0 or y.shape[-2] == 0:
        raise ValueError("cannot search neighbours in an empty point set")


def _knn_idx_kdtree(x: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
    tree = cKDTree(y)
    # as many query threads as torch may use: a --threads / task process limit holds here too
    # (workers=-1 started one per core in every process of a multi-process run)
    _, idx = tree.query(x, k=k, workers=torch.get_num_threads())
    return idx.reshape(x.shape[0], k)


def _knn_idx_bruteforce(x: Tensor, y: Tensor, k: int, chunk: int = 4096) -> Tensor:
    out = []
    for s in range(0, x.shape[0], chunk):
        d = torch.cdist(x[s : s + chunk], y)
        out.append(d.topk(k, dim=-1, largest=False).indices)
    return torch.cat(out)


def _gather(y: Tensor, idx: Tensor) -> Tensor:
    """y (B, M, D), idx (B, N, K) -> (B, N, K, D)."""
    b, n, k = idx.shape
    flat = idx.reshape(b, n * k, 1).expand(-1, -1, y.shape[-1])
    return torch.gather(y, 1, flat).reshape(b, n, k, y.shape[-1])


def knn(
    x: Float[Tensor, "*batch N D"], y: Float[Tensor, "*batch M D"], k: int = 1
) -> KNNResult:
    """The ``k`` nearest neighbours in ``y`` of every point of ``x`` (sorted, nearest first).
    Batch dims broadcast.

    Differentiable in ``x`` and ``y`` through the distances (the indices are constants).
    """
    _check_points(x, y)
    if not 1 <= k <= y.shape[-2]:
        raise ValueError(f"k must be in [1, {y.shape[-2]}], got {k}")
    batch = torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    x = x.expand(*batch, *x.shape[-2:])
    y = y.expand(*batch, *y.shape[-2:])
    xb = x.reshape(-1, *x.shape[-2:])
    yb = y.reshape(-1, *y.shape[-2:])
    with torch.no_grad():
        if xb.device.type == "cpu":
            xn = xb.detach().to(torch.float64).numpy()
            yn = yb.detach().to(torch.float64).numpy()
            idx = torch.from_numpy(
                np.stack([_knn_idx_kdtree(xn[i], yn[i], k) for i in range(xb.shape[0])])
            )
        else:
            idx = torch.stack([_knn_idx_bruteforce(xb[i], yb[i], k) for i in range(xb.shape[0])])
    idx = idx.to(device=x.device, dtype=torch.long)
    dists = safe_norm(xb.unsqueeze(-2) - _gather(yb, idx))
    return KNNResult(dists.reshape(*batch, x.shape[-2], k), idx.reshape(*batch, x.shape[-2], k))


def nearest(x: Float[Tensor, "*batch N D"], y: Float[Tensor, "*batch M D"]) -> KNNResult:
    """Nearest neighbour: ``dists`` (*batch, N) and ``idx`` (*batch, N)."""
    r = knn(x, y, 1)
    return KNNResult(r.dists[..., 0], r.idx[..., 0])


def knn_naive(
    x: Float[Tensor, "*batch N D"], y: Float[Tensor, "*batch M D"], k: int = 1
) -> KNNResult:
    """Dense reference of :func:`knn` (O(N M) memory)."""
    _check_points(x, y)
    if not 1 <= k <= y.shape[-2]:
        raise ValueError(f"k must be in [1, {y.shape[-2]}], got {k}")
    d = safe_norm(x.unsqueeze(-2) - y.unsqueeze(-3))
    vals, idx = d.topk(k, dim=-1, largest=False)
    return KNNResult(vals, idx)


def _trimmed(d: Tensor, trim: float) -> Tensor:
    """The ``1 - trim`` fraction of smallest distances along the last dim (all of them at ``trim`` 0)."""
    if trim <= 0:
        return d
    if not 0 <= trim < 1:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    k = max(1, int(np.ceil((1 - trim) * d.shape[-1])))
    return d.topk(k, dim=-1, largest=False).values


def _chamfer_from(d_xy: Tensor, d_yx: Tensor, squared: bool, trim: float = 0.0) -> Tensor:
    if squared:
        d_xy, d_yx = d_xy * d_xy, d_yx * d_yx
    return _trimmed(d_xy, trim).mean(-1) + _trimmed(d_yx, trim).mean(-1)


def chamfer_distance(
    x: Float[Tensor, "*batch N D"],
    y: Float[Tensor, "*batch M D"],
    *,
    squared: bool = False,
) -> Float[Tensor, "*batch"]:
    """Chamfer distance: mean nn distance x->y plus mean nn distance y->x (official HDM/InterTrack
    definition; ``squared=True`` averages squared distances instead)."""
    return _chamfer_from(nearest(x, y).dists, nearest(y, x).dists, squared)


@torch.no_grad()
def nearest_indices(x: Float[Tensor, "B N D"], y: Float[Tensor, "B M D"], *, trees: list | None = None) -> Tensor:
    """Index (B, N) of the nearest ``y`` of every ``x`` (KD-tree per batch item, no gradient);
    ``trees``: the items' trees of ``y`` built before (:func:`kd_trees`), for a ``y`` that stays fixed."""
    _check_points(x, y)
    xn = x.detach().cpu().double().numpy()
    trees = kd_trees(y) if trees is None else trees
    idx = np.stack([trees[i].query(xn[i], k=1, workers=1)[1] for i in range(x.shape[0])])
    return torch.from_numpy(idx).to(device=x.device, dtype=torch.long)


@torch.no_grad()
def nearest_indices_pair(
    x: Float[Tensor, "B N D"],
    y1: Float[Tensor, "B M1 D"],
    y2: Float[Tensor, "B M2 D"],
    *,
    trees1: list | None = None,
    trees2: list | None = None,
    buckets: int = 8,
) -> tuple[Tensor, Tensor]:
    """Index (B, N) of the nearest ``y1`` of every ``x``, and index (B, N) of its nearest point in
    the union ``cat([y1, y2], 1)``, the second for a fraction of a search of the union: ``y2`` is
    searched only within each point's distance to ``y1`` (a point of ``y2`` farther than that
    cannot win), with one KD-tree query per bucket of points sorted by that distance, bounded by the
    bucket's largest; a far ``y2`` (another part of the scene) is pruned near the root. Exact: the
    same nearest points as :func:`nearest_indices` on the union, ties aside. ``trees1`` /
    ``trees2``: :func:`kd_trees` of ``y1`` / ``y2`` built before."""
    _check_points(x, y1)
    _check_points(x, y2)
    xn = x.detach().cpu().double().numpy()
    workers = torch.get_num_threads()
    m1 = y1.shape[1]
    trees1 = kd_trees(y1) if trees1 is None else trees1
    trees2 = kd_trees(y2) if trees2 is None else trees2
    own, union = [], []
    for i, (t1, t2) in enumerate(zip(trees1, trees2, strict=True)):
        d1, i1 = t1.query(xn[i], k=1, workers=workers)
        best = i1.copy()
        for part in np.array_split(np.argsort(d1, kind="stable"), max(1, min(buckets, len(d1)))):
            if len(part) == 0:
                continue
            d2, i2 = t2.query(xn[i][part], k=1, distance_upper_bound=float(d1[part].max()), workers=workers)
            win = d2 < d1[part]  # misses come back as inf
            best[part[win]] = m1 + i2[win]
        own.append(i1)
        union.append(best)
    dev = x.device
    return torch.from_numpy(np.stack(own)).to(dev, torch.long), torch.from_numpy(np.stack(union)).to(dev, torch.long)


def kd_trees(y: Float[Tensor, "B M D"]) -> list:
    """One ``cKDTree`` per batch item of ``y``."""
    yn = y.detach().cpu().double().numpy()
    return [cKDTree(yn[i]) for i in range(yn.shape[0])]


def chamfer_from_indices(
    x: Float[Tensor, "B N D"], y: Float[Tensor, "B M D"], idx_xy: Tensor, idx_yx: Tensor, *, squared: bool = False,
    trim: float = 0.0,
) -> Float[Tensor, " B"]:
    """Chamfer distance with given correspondences (``idx_xy`` (B, N) into ``y``, ``idx_yx``
    (B, M) into ``x``), e.g. from :func:`nearest_indices` computed a few steps earlier: iterative
    fits re-search neighbours only every few steps (as ICP does) and pay just a gather in between.
    ``trim``: the fraction of largest distances of each direction left out (trimmed ICP: points that
    sit in the wrong place do not drag the fit; 0 = the plain Chamfer)."""
    return _chamfer_from(distances_at(x, y, idx_xy), distances_at(y, x, idx_yx), squared, trim)


def distances_at(x: Float[Tensor, "B N D"], y: Float[Tensor, "B M D"], idx: Tensor) -> Float[Tensor, "B N"]:
    """Distance (B, N) from every ``x`` to ``y[b, idx[b, n]]`` (indices found before, e.g. by
    :func:`nearest_indices`); differentiable in both point sets."""
    return safe_norm(x - y[torch.arange(x.shape[0], device=x.device)[:, None], idx])


class CachedChamfer:
    """Chamfer distance to a fixed ``target`` (B, M, D) for iterative fits: ``cc(x, step)``
    re-searches the nearest neighbours only when ``step % every == 0`` (or on the first call)
    and otherwise reuses them, paying just a gather; the target's KD-trees are built once."""

    def __init__(self, target: Tensor, *, every: int = 5, squared: bool = False, trim: float = 0.0):
        self.target, self.every, self.squared, self.trim = target, max(int(every), 1), squared, trim
        self._idx: tuple[Tensor, Tensor] | None = None
        self._trees: list | None = None  # the target's, built at the first search

    def __call__(self, x: Tensor, step: int | None = None) -> Tensor:
        if self._idx is None or step is None or step % self.every == 0:
            if self._trees is None:
                self._trees = kd_trees(self.target)
            self._idx = (nearest_indices(x, self.target, trees=self._trees), nearest_indices(self.target, x))
        return chamfer_from_indices(x, self.target, *self._idx, squared=self.squared, trim=self.trim)


def chamfer_distance_naive(
    x: Float[Tensor, "*batch N D"], y: Float[Tensor, "*batch M D"], *, squared: bool = False
) -> Float[Tensor, "*batch"]:
    """Dense reference of :func:`chamfer_distance`."""
    return _chamfer_from(knn_naive(x, y).dists[..., 0], knn_naive(y, x).dists[..., 0], squared)

