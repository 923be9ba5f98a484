"""Point-set metrics: F-score, Chamfer, object rotation error."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from jaxtyping import Float
from torch import Tensor

from intertrack.ops.knn import chamfer_distance, nearest

__all__ = ["FScore", "chamfer", "fscore", "rotation_error"]

chamfer = chamfer_distance
"""Chamfer distance (mean nn distance both ways, summed): :func:`intertrack.ops.chamfer_distance`."""


class FScore(NamedTuple):
    """``fscore``, ``precision``, ``recall``: (*batch,) for one threshold, (*batch, K) for K."""

    fscore: Tensor
    precision: Tensor
    recall: Tensor


def _harmonic(p: Tensor, r: Tensor) -> Tensor:
    s = p + r
    return torch.where(s > 0, 2 * p * r / s.clamp_min(1e-12), torch.zeros_like(s))


def fscore_from_distances(d_pred_to_gt: Tensor, d_gt_to_pred: Tensor, threshold: float | Sequence[float]) -> FScore:
    """F-score from precomputed nearest-neighbour distances (*batch, N) and (*batch, M)."""
    thr = torch.as_tensor(threshold, dtype=d_pred_to_gt.dtype, device=d_pred_to_gt.device)
    if (thr <= 0).any():
        raise ValueError(f"F-score thresholds must be positive, got {threshold}")
    t = thr.reshape(-1)
    p = (d_pred_to_gt[..., None] < t).to(d_pred_to_gt.dtype).mean(-2)
    r = (d_gt_to_pred[..., None] < t).to(d_gt_to_pred.dtype).mean(-2)
    f = _harmonic(p, r)
    if thr.ndim == 0:
        f, p, r = f[..., 0], p[..., 0], r[..., 0]
    return FScore(f, p, r)


def fscore(
    pred: Float[Tensor, "*batch N 3"], gt: Float[Tensor, "*batch M 3"], threshold: float | Sequence[float] = 0.01
) -> FScore:
    """F-score (Tatarchenko et al. 2019): harmonic mean of precision (share of predicted points
    within ``threshold`` of the GT) and recall (share of GT points within ``threshold`` of the
    prediction). ``threshold`` may be a list; the results then gain a last dim."""
    return fscore_from_distances(nearest(pred, gt).dists, nearest(gt, pred).dists, threshold)


def rotation_error(
    R_pred: Float[Tensor, "*batch 3 3"],
    R_gt: Float[Tensor, "*batch 3 3"],
    vertices: Float[Tensor, "V 3"],
    *,
    kind: str = "v2v",
) -> Float[Tensor, "*batch"]:
    """Object pose error in cm: the (canonical, metric) GT vertices under the predicted and the GT
    rotation, compared vertex to vertex (``v2v``) or by Chamfer distance (``chamfer``, the paper's
    Tables 3-4; blind to symmetric ambiguities)."""
    vp = vertices @ R_pred.transpose(-1, -2)
    vg = vertices @ R_gt.transpose(-1, -2)
    if kind == "v2v":
        return 100 * (vp - vg).norm(dim=-1).mean(-1)
    if kind == "chamfer":
        return 100 * chamfer_distance(vp, vg)
    raise ValueError(f"kind must be 'v2v' or 'chamfer', got {kind!r}")
