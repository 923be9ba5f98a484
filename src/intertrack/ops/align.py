"""Similarity (Umeyama) alignment of corresponding point sets."""

from __future__ import annotations

from typing import NamedTuple

import torch
from jaxtyping import Float
from torch import Tensor

__all__ = ["Similarity", "apply_similarity", "icp_similarity", "similarity_align"]


class Similarity(NamedTuple):
    """``dst ~= s * src @ R.T + t``: scale (*batch,), rotation (*batch, 3, 3), translation (*batch, 3)."""

    s: Tensor
    R: Tensor
    t: Tensor


def apply_similarity(sim: Similarity, points: Float[Tensor, "*batch N 3"]) -> Float[Tensor, "*batch N 3"]:
    return sim.s[..., None, None] * points @ sim.R.transpose(-1, -2) + sim.t[..., None, :]


def similarity_align(
    src: Float[Tensor, "*batch N 3"],
    dst: Float[Tensor, "*batch N 3"],
    *,
    with_scale: bool = True,
    weights: Float[Tensor, "*batch N"] | None = None,
) -> Similarity:
    """Least-squares similarity (Umeyama 1991) mapping ``src`` onto ``dst`` (rows correspond).

    Returns ``Similarity(s, R, t)`` with ``dst ~= s * src @ R.T + t``; ``R`` is a proper rotation
    (det +1). ``with_scale=False`` fixes ``s = 1`` (rigid Kabsch). Batched over leading dims and
    differentiable (except at degenerate, e.g. collinear, inputs).
    """
    if src.shape != dst.shape or src.shape[-1] != 3 or src.ndim < 2:
        raise ValueError(f"src and dst must both be (..., N, 3); got {tuple(src.shape)} and {tuple(dst.shape)}")
    if src.shape[-2] < 3:
        raise ValueError(f"need at least 3 corresponding points, got {src.shape[-2]}")
    if weights is None:
        w = torch.full(src.shape[:-1], 1.0 / src.shape[-2], dtype=src.dtype, device=src.device)
    else:
        if weights.shape != src.shape[:-1]:
            raise ValueError(f"weights must be {tuple(src.shape[:-1])}, got {tuple(weights.shape)}")
        w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-12)
    mu_s = (w[..., None] * src).sum(-2)
    mu_d = (w[..., None] * dst).sum(-2)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    cov = (w[..., None, None] * xd[..., :, None] * xs[..., None, :]).sum(-3)  # (..., 3, 3)
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones_like(S)
    D = torch.cat([D[..., :2], d[..., None]], dim=-1)
    R = U @ (D[..., :, None] * Vh)
    if with_scale:
        var_s = (w * (xs * xs).sum(-1)).sum(-1)
        s = (S * D).sum(-1) / var_s.clamp_min(1e-12)
    else:
        s = torch.ones(src.shape[:-2], dtype=src.dtype, device=src.device)
    t = mu_d - s[..., None] * (mu_s[..., None, :] @ R.transpose(-1, -2))[..., 0, :]
    return Similarity(s, R, t)


def icp_similarity(
    src: Float[Tensor, "N 3"],
    dst: Float[Tensor, "M 3"],
    *,
    iters: int = 30,
    with_scale: bool = True,
    init: Similarity | None = None,
    tol: float = 1e-7,
) -> Similarity:
    """Similarity aligning point sets without known correspondence (symmetric nearest-neighbour
    ICP with Umeyama steps). Starts from ``init``, else from matching centroids and RMS radii;
    stops after ``iters`` steps or when the mean squared residual improves by less than ``tol``."""
    from scipy.spatial import cKDTree

    if src.ndim != 2 or dst.ndim != 2:
        raise ValueError("icp_similarity aligns one (N, 3) set onto one (M, 3) set")
    if init is None:
        mu_s, mu_d = src.mean(0), dst.mean(0)
        s0 = ((dst - mu_d).square().sum(-1).mean() / (src - mu_s).square().sum(-1).mean().clamp_min(1e-12)).sqrt()
        if not with_scale:
            s0 = torch.ones_like(s0)
        init = Similarity(s0, torch.eye(3, dtype=src.dtype, device=src.device), mu_d - s0 * mu_s)
    sim, prev = init, float("inf")
    dst_np = dst.detach().cpu().numpy()
    dst_tree = cKDTree(dst_np)  # the target never moves: one tree for every iteration
    for _ in range(iters):
        moved = apply_similarity(sim, src).detach().cpu().numpy()
        d_f, i_f = dst_tree.query(moved, k=1)
        d_b, i_b = cKDTree(moved).query(dst_np, k=1)
        err = float((d_f**2).mean() + (d_b**2).mean())
        if prev - err < tol:
            break
        prev = err
        fwd_idx, bwd_idx = torch.as_tensor(i_f, device=src.device), torch.as_tensor(i_b, device=src.device)
        a = torch.cat([src, src[bwd_idx]])
        b = torch.cat([dst[fwd_idx], dst])
        sim = similarity_align(a, b, with_scale=with_scale)
    return sim
