"""Fast fitting of body-model parameters to vertices with known correspondence.

Used on CorrAE's output: batched over frames, for every ``BodyModel`` (Anny, SMPL, SMPL-H).

1. Closed-form start (:func:`init_from_vertices`): each rigid part of the body (the root and every
   pose joint, with the model's skinning weights as vertex weights) is aligned from the rest mesh to
   the target by weighted Kabsch; local rotations follow from the part hierarchy
   (``R_local = G_parent^T G_part``); translation by least squares. Tried for several shapes.
2. Refinement (:func:`fit_to_vertices`): L-BFGS on the mean squared vertex-to-vertex error over
   pose, shape (kept inside the model's bounds through a sigmoid), translation and scale.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import torch
from jaxtyping import Float
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.ops.rotations import matrix_to_axis_angle
from intertrack.structures.body import BodyParams

__all__ = ["VertexFit", "fit_to_vertices", "init_from_vertices", "scale_translation_fit"]


class VertexFit(NamedTuple):
    """``params`` (B) and the per-frame mean vertex-to-vertex error ``v2v`` (B,) in metres."""

    params: BodyParams
    v2v: Tensor


def _check(body: BodyModel, vertices: Tensor) -> None:
    if vertices.ndim != 3 or vertices.shape[1:] != (body.num_vertices, 3):
        raise ValueError(
            f"vertices must be (B, {body.num_vertices}, 3) for {body.name} ({body.topology}), got {tuple(vertices.shape)}"
        )
    if not torch.isfinite(vertices).all():
        raise ValueError("vertices contain NaN or inf")


def scale_translation_fit(src: Float[Tensor, "B V 3"], dst: Float[Tensor, "B V 3"]) -> tuple[Tensor, Tensor]:
    """Least-squares ``s`` (B,) and ``t`` (B, 3) with ``dst ~= s * src + t`` (no rotation)."""
    ms, md = src.mean(1, keepdim=True), dst.mean(1, keepdim=True)
    xs, xd = src - ms, dst - md
    s = (xs * xd).sum((1, 2)) / (xs * xs).sum((1, 2)).clamp_min(1e-12)
    return s, (md - s[:, None, None] * ms)[:, 0]


def _part_rotations(rest: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """Weighted Kabsch per part: rotations (B, G, 3, 3) taking ``rest`` (B, V, 3) to ``target``
    (B, V, 3) about each part's weighted centroid; ``weights`` (V, G)."""
    w = weights / weights.sum(0, keepdim=True).clamp_min(1e-12)
    mx = torch.einsum("vg,bvi->bgi", w, rest)
    my = torch.einsum("vg,bvi->bgi", w, target)
    cov = torch.einsum("vg,bvi,bvj->bgij", w, target, rest) - my[..., :, None] * mx[..., None, :]
    U, _, Vh = torch.linalg.svd(cov)
    d = torch.linalg.det(U @ Vh).sign()
    D = torch.ones(*d.shape, 3, dtype=cov.dtype, device=cov.device)
    D[..., 2] = torch.where(d == 0, torch.ones_like(d), d)
    return U @ (D[..., :, None] * Vh)


@torch.no_grad()
def _init_with_shape(
    body: BodyModel, target: Tensor, shape: Tensor, groups: tuple[Tensor, list[int]]
) -> tuple[BodyParams, Tensor]:
    b = target.shape[0]
    rest = body.rest_params(b)
    rest.shape = shape.to(body.dtype).expand(b, -1).clone()
    weights, parents = groups
    G = _part_rotations(body(rest).vertices, target, weights)
    local = G[:, parents].transpose(-1, -2) @ G[:, 1:]
    params = BodyParams(
        global_orient=matrix_to_axis_angle(G[:, 0]),
        body_pose=matrix_to_axis_angle(local),
        shape=rest.shape,
        transl=torch.zeros(b, 3, dtype=body.dtype, device=body.device),
        scale=torch.ones(b, dtype=body.dtype, device=body.device),
    )
    posed = body(params).vertices
    params.transl = (target - posed).mean(1)
    err = (posed + params.transl[:, None] - target).norm(dim=-1).mean(-1)
    return params, err


@torch.no_grad()
def init_from_vertices(
    body: BodyModel,
    vertices: Float[Tensor, "B V 3"],
    *,
    shape: Tensor | None = None,
    shape_candidates: int = 16,
    seed: int = 0,
) -> BodyParams:
    """Closed-form body parameters from corresponding vertices (see the module docstring).

    With ``shape`` (S,) or (B, S) given, the parts are aligned from that shape's rest mesh. Otherwise
    the mean shape and ``shape_candidates`` shapes drawn from the model's shape distribution (fixed
    ``seed``) are tried and each frame keeps the one whose closed-form fit is closest: the shape
    landscape of a body model such as Anny has local minima that gradient descent alone does not
    leave.
    """
    _check(body, vertices)
    target = vertices.to(body.dtype)
    groups = body.skinning_groups()
    if shape is not None:
        return _init_with_shape(body, target, shape.reshape(-1, len(body.shape_names)), groups)[0]
    g = torch.Generator().manual_seed(seed)
    cands = body.mean_shape(1)
    if shape_candidates > 0:
        cands = torch.cat([cands, body.random_shape(shape_candidates, generator=g).to(body.device)])
    best, best_err = None, None
    for c in cands:
        params, err = _init_with_shape(body, target, c[None], groups)
        if best is None:
            best, best_err = params, err
            continue
        better = err < best_err
        for name in ("global_orient", "body_pose", "shape", "transl"):
            cur = getattr(best, name)
            cur[better] = getattr(params, name)[better]
        best_err = torch.minimum(best_err, err)
    return best


def _to_free(shape: Tensor, bounds: tuple[float, float] | None) -> Tensor:
    if bounds is None:
        return shape.clone()
    lo, hi = bounds
    u = ((shape - lo) / (hi - lo)).clamp(1e-4, 1 - 1e-4)
    return torch.log(u) - torch.log1p(-u)


def _from_free(z: Tensor, bounds: tuple[float, float] | None) -> Tensor:
    if bounds is None:
        return z
    lo, hi = bounds
    return lo + (hi - lo) * torch.sigmoid(z)


@torch.no_grad()
def _gauss_newton_shape(body: BodyModel, params: BodyParams, target: Tensor, *, steps: int = 2, eps: float = 1e-3,
                        bounds: tuple[Tensor, Tensor] | None = None) -> Tensor:  # fmt: skip
    """Per-frame Gauss-Newton steps on the shape alone (pose fixed), Jacobian by finite differences
    (S + 1 forward passes); returns the new shape (B, S), kept inside ``bounds`` (lo (S,), hi (S,))."""
    b, ns = params.shape.shape
    shape = params.shape.clone()
    eye = torch.eye(ns, dtype=shape.dtype, device=shape.device)
    for _ in range(steps):
        base = body(replace(params, shape=shape)).vertices
        jac = torch.stack(
            [(body(replace(params, shape=shape + eps * eye[d])).vertices - base).reshape(b, -1) / eps for d in range(ns)], -1
        )  # (B, 3V, S)
        rhs = jac.transpose(1, 2) @ (target - base).reshape(b, -1, 1)
        step = torch.linalg.solve(jac.transpose(1, 2) @ jac + 1e-6 * eye, rhs)[..., 0]
        shape = shape + step
        if bounds is not None:
            shape = shape.clamp(*bounds)
    return shape


def _lbfgs(
    body: BodyModel,
    target: Tensor,
    p0: BodyParams,
    *,
    iterations: int,
    fit_shape: bool,
    fit_scale: bool,
    bounds: tuple[Tensor, Tensor] | None = None,
) -> BodyParams:
    """L-BFGS on the summed per-frame mean squared vertex error; a fitted shape stays inside ``bounds``."""
    go = p0.global_orient.clone().requires_grad_(True)
    pose = p0.body_pose.clone().requires_grad_(True)
    transl = p0.transl.clone().requires_grad_(True)
    log_s = p0.scale.clamp_min(1e-6).log().clone().requires_grad_(fit_scale)
    z = _to_free(p0.shape, bounds).requires_grad_(fit_shape)
    free = [go, pose, transl] + ([log_s] if fit_scale else []) + ([z] if fit_shape else [])

    def params() -> BodyParams:
        return BodyParams(go, pose, _from_free(z, bounds), transl, log_s.exp())

    opt = torch.optim.LBFGS(free, lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-12, history_size=20)  # fmt: skip

    def closure() -> Tensor:
        opt.zero_grad()
        loss = ((body(params()).vertices - target) ** 2).sum(-1).mean(-1).sum()
        loss.backward()
        return loss

    if iterations > 0:
        opt.step(closure)
    out = params().detach()
    if not fit_shape:
        out.shape = p0.shape.clone()
    return out


def fit_to_vertices(
    body: BodyModel,
    vertices: Float[Tensor, "B V 3"],
    *,
    shape: Tensor | None = None,
    init: BodyParams | None = None,
    rounds: int = 3,
    iterations: int = 30,
    fit_scale: bool = False,
    shape_candidates: int = 8,
    bounds: tuple[Tensor, Tensor] | None = None,
) -> VertexFit:
    """Body parameters whose vertices match ``vertices`` (B, V, 3) one to one.

    ``shape`` (S,) or (B, S) fixes the body shape (e.g. a sequence's mean shape): then only pose
    and translation (and scale with ``fit_scale``) are fitted by L-BFGS. Otherwise the shape is
    fitted per frame: ``rounds`` alternations of L-BFGS on the pose and Gauss-Newton on the shape,
    then ``iterations`` L-BFGS iterations on everything. ``init`` replaces the closed-form start.
    ``bounds`` (lo (S,), hi (S,)) the range a fitted shape keeps to (default: the model's
    ``shape_bounds``; :meth:`~intertrack.body.base.BodyModel.fit_bounds` gives the adult one).
    """
    _check(body, vertices)
    target = vertices.to(body.dtype)
    if bounds is None and body.shape_bounds is not None:
        bounds = body.fit_bounds("any")
    if bounds is not None:
        bounds = (bounds[0].to(body.dtype), bounds[1].to(body.dtype))
    if init is not None:
        p = init.to(dtype=body.dtype, device=body.device)
    else:
        p = init_from_vertices(body, target, shape=shape, shape_candidates=shape_candidates)
    if shape is None and bounds is not None:
        p.shape = p.shape.clamp(*bounds)
    if shape is not None:
        p.shape = shape.to(body.dtype).reshape(-1, len(body.shape_names)).expand(target.shape[0], -1).clone()
        p = _lbfgs(body, target, p, iterations=iterations, fit_shape=False, fit_scale=fit_scale)
    else:
        for _ in range(rounds):
            p = _lbfgs(body, target, p, iterations=10, fit_shape=False, fit_scale=fit_scale)
            p.shape = _gauss_newton_shape(body, p, target, bounds=bounds)
        p = _lbfgs(body, target, p, iterations=iterations, fit_shape=True, fit_scale=fit_scale, bounds=bounds)
    with torch.no_grad():
        v2v = (body(p).vertices - target).norm(dim=-1).mean(-1)
    return VertexFit(p, v2v)
