"""The human stage: per-frame points -> CorrAE vertices -> body fit -> temporal optimisation.

Also the two baselines of the paper's ablation (Table 6): registration without learned
correspondence (``nicp``: the body model fitted to the points directly) and optimisation of CorrAE's
latent codes instead of body parameters (``latent``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.body.fitting import fit_to_vertices
from intertrack.human.heading import correct_headings
from intertrack.human.landmarks import init_from_landmarks
from intertrack.human.optimize import (
    DEFAULT_REPROJECTION,
    HumanOptConfig,
    LandmarkTerms,
    adam_body_fit,
    optimize_human,
)
from intertrack.human.prior import GaussianPosePrior
from intertrack.models.corrae import CorrAE
from intertrack.object.optimize import MaskCrops
from intertrack.ops.knn import CachedChamfer
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from intertrack.ops.subset import random_subset_torch
from intertrack.ops.temporal import acceleration
from intertrack.structures.body import BodyParams

__all__ = ["HumanResult", "corrae_vertices", "nicp_fit", "optimize_latent", "refine_fit", "track_human"]


@dataclass
class HumanResult:
    """Tracked body: ``params`` (T), tracking-mesh ``vertices`` (T, V, 3), and timings (s)."""

    params: BodyParams | None
    vertices: Tensor
    timings: dict[str, float] = field(default_factory=dict)
    log: dict = field(default_factory=dict)


@torch.no_grad()
def corrae_vertices(model: CorrAE, points: Tensor, *, num_points: int = 1024, repeats: int = 4, seed: int = 0,
                    batch: int = 64) -> Tensor:  # fmt: skip
    """CorrAE on every frame (T, N, 3) -> (T, V, 3): the mean over ``repeats`` random subsets of
    ``num_points`` points (the network's input size)."""
    g = torch.Generator().manual_seed(seed)
    model.eval()
    outs = []
    for i in range(0, points.shape[0], batch):
        chunk = points[i : i + batch].float()
        acc = 0
        for _ in range(repeats):
            acc = acc + model(random_subset_torch(chunk, num_points, g))
        outs.append(acc / repeats)
    return torch.cat(outs)


def track_human(
    body: BodyModel,
    model: CorrAE,
    points: Tensor,
    *,
    opt: HumanOptConfig | None = None,
    prior: GaussianPosePrior | None = None,
    shape_frames: int = 8,
    fit_iterations: int = 30,
    masks: MaskCrops | None = None,
    heading_cue: np.ndarray | None = None,
    heading_threshold_deg: float = 45.0,
    landmarks: LandmarkTerms | None = None,
    progress: bool = False,
    shape: Tensor | None = None,
    head: BodyParams | None = None,
    population: str = "adult",
) -> HumanResult:
    """Ours: CorrAE -> body shape fitted on ``shape_frames`` evenly spaced frames and averaged (within
    ``population``'s shapes, :meth:`~intertrack.body.base.BodyModel.fit_bounds`) ->
    every frame fitted with that shape (``fit_iterations`` L-BFGS iterations) -> with a
    ``heading_cue`` (T, 3), frames facing more than ``heading_threshold_deg`` away from it turned
    (:func:`~intertrack.human.heading.correct_headings`) -> with ``landmarks``, the detected frames
    started from the image landmarks instead (:func:`refine_fit`) -> temporal optimisation.
    A window of a long sequence passes the sequence's ``shape`` (S,) (:func:`sequence_shape`) and
    its ``head``, the previous window's last frames, held fixed (:func:`refine_fit`)."""
    timings = {}
    t0 = time.time()
    corr = corrae_vertices(model, points)
    timings["corrae"] = time.time() - t0
    t0 = time.time()
    if shape is None:  # the sequence's shape from a few frames (unknown shape: the slow fit), then every frame with it
        pick = torch.linspace(0, corr.shape[0] - 1, min(shape_frames, corr.shape[0])).round().long().unique()
        shape = fit_to_vertices(body, corr[pick], bounds=body.fit_bounds(population)).params.shape.mean(0)
    fit2 = fit_to_vertices(body, corr, shape=shape, fit_scale=True, iterations=fit_iterations)
    timings["fit"] = time.time() - t0
    res = refine_fit(body, points, fit2.params, opt=opt, prior=prior, masks=masks, heading_cue=heading_cue,
                     heading_threshold_deg=heading_threshold_deg, landmarks=landmarks, progress=progress,
                     head=head, shape_bounds=body.fit_bounds(population))  # fmt: skip
    res.timings = {**timings, **res.timings}
    res.log = {"fit_v2v_to_corrae_cm": float(fit2.v2v.mean() * 100), **res.log}
    return res


def refine_fit(
    body: BodyModel,
    points: Tensor,
    init: BodyParams,
    *,
    opt: HumanOptConfig | None = None,
    prior: GaussianPosePrior | None = None,
    masks: MaskCrops | None = None,
    heading_cue: np.ndarray | None = None,
    heading_threshold_deg: float = 45.0,
    landmarks: LandmarkTerms | None = None,
    progress: bool = False,
    head: BodyParams | None = None,
    shape_bounds: tuple[Tensor, Tensor] | None = None,
) -> HumanResult:
    """What follows a per-frame body fit ``init`` (ours and the ``nicp`` baseline alike): with a
    ``heading_cue`` (T, 3), frames facing more than ``heading_threshold_deg`` away from it turned
    (:func:`~intertrack.human.heading.correct_headings`); with ``landmarks``, every frame with a
    reliable detection started from them instead (:func:`~intertrack.human.landmarks.init_from_landmarks`,
    at the depth of its points' centroid, with ``init``'s mean shape); then the temporal optimisation
    against ``points`` (and the landmarks), the shape too with ``opt.fit_shape`` (inside
    ``shape_bounds``). ``head`` (H frames, a window's seam): the first H frames
    start from it instead and stay there (the shape then stays too). Timings: ``landmark_init``, ``optimise``; log: ``heading``
    (with a cue), ``landmarks`` and ``optimisation``."""
    log: dict = {}
    timings: dict = {}
    if landmarks is not None:
        t0 = time.time()
        prior = prior or GaussianPosePrior.fit(body)
        depth = points.double().mean(1)[:, 2].numpy()
        from_lm, log["landmarks"] = init_from_landmarks(body, landmarks.lmap, landmarks.evidence, landmarks.K.numpy(),
                                                        init.shape.mean(0), depth, init, prior)  # fmt: skip
        init, log["landmarks"]["init_from_landmarks_frames"] = _pick_per_frame(body, init, from_lm, points, landmarks,
                                                                               opt or HumanOptConfig())  # fmt: skip
        timings["landmark_init"] = time.time() - t0
    if heading_cue is not None:
        init, log["heading"] = correct_headings(body, init, heading_cue, threshold_deg=heading_threshold_deg)
    frozen = 0
    if head is not None:
        frozen = head.batch_size
        if not 0 < frozen < init.batch_size:
            raise ValueError(f"refine_fit: a head of {frozen} frames for {init.batch_size} frames")
        init = BodyParams.cat([head.to(dtype=init.body_pose.dtype), init[frozen:]])
    params, hist = optimize_human(body, points, init, opt, prior=prior, masks=masks, heading_cue=heading_cue,
                                  landmarks=landmarks, progress=progress, frozen=frozen,
                                  shape_bounds=shape_bounds)  # fmt: skip
    with torch.no_grad():
        verts = body(params).vertices
    log["optimisation"] = hist
    return HumanResult(params, verts, {**timings, "optimise": hist["seconds"]}, log)


@torch.no_grad()
def _pick_per_frame(body: BodyModel, a: BodyParams, b: BodyParams, points: Tensor, landmarks: LandmarkTerms,
                    cfg: HumanOptConfig) -> tuple[BodyParams, int]:  # fmt: skip
    """Per frame the one of two initialisations ``a`` (from the cloud) and ``b`` (from the landmarks)
    that the evidence prefers: the lower of ``chamfer_weight`` x Chamfer to the frame's points plus
    ``reprojection_weight`` x reprojection error (:meth:`LandmarkTerms.per_frame`). Returns the
    params and how many frames took ``b``."""
    from intertrack.ops.knn import chamfer_distance

    target = random_subset_torch(points.to(body.dtype), cfg.num_points, torch.Generator().manual_seed(cfg.seed))
    weight = DEFAULT_REPROJECTION if cfg.reprojection_weight is None else cfg.reprojection_weight
    shape = a.shape.mean(0, keepdim=True).expand_as(a.shape).to(body.dtype)
    cost = []
    for p in (a, b):
        out = body(replace(p.to(dtype=body.dtype), shape=shape))
        cost.append(cfg.chamfer_weight * chamfer_distance(out.vertices, target)
                    + weight * landmarks.per_frame(out.vertices, out.joints))  # fmt: skip
    take = (cost[1] < cost[0])
    k = take[:, None]
    pick = BodyParams(torch.where(k, b.global_orient, a.global_orient), torch.where(k[..., None], b.body_pose, a.body_pose),
                      shape.clone(), torch.where(k, b.transl, a.transl),
                      torch.where(take, b.scale, a.scale))  # fmt: skip
    return pick, int(take.sum())


def _yaw_rotations(n: int, dtype: torch.dtype) -> Tensor:
    """n upright headings and n upside-down ones (2n, 3, 3)."""
    out = []
    for flip in (0.0, math.pi):
        for k in range(n):
            a = torch.tensor([0.0, 2 * math.pi * k / n, 0.0], dtype=torch.float64)
            R = axis_angle_to_matrix(torch.tensor([0.0, 0.0, flip], dtype=torch.float64)) @ axis_angle_to_matrix(a)
            out.append(R)
    return torch.stack(out).to(dtype)


def _chamfer_fit(
    body: BodyModel,
    target: Tensor,
    p0: BodyParams,
    *,
    steps: int,
    lr: float,
    prior: GaussianPosePrior,
    prior_weight: float,
    search_every: int = 5,
) -> tuple[BodyParams, Tensor]:
    """Adam on Chamfer(body, points) + prior per batch item (shape fixed); returns the params and
    each item's final loss."""
    chamfer = CachedChamfer(target, every=search_every)

    def losses(params: BodyParams, step: int | None) -> Tensor:
        return chamfer(body(params).vertices, step) + prior_weight * prior(params.body_pose)

    fitted = adam_body_fit(body, p0, p0.shape, lambda p, step: losses(p, step).sum(), steps=steps, lr=lr)
    with torch.no_grad():
        final = losses(fitted, None)
    return fitted, final


def nicp_fit(
    body: BodyModel,
    points: Tensor,
    *,
    coarse_steps: int = 100,
    fine_steps: int = 200,
    headings: int = 4,
    num_points: int = 2048,
    lr: float = 0.02,
    prior_weight: float = 1e-3,
    prior: GaussianPosePrior | None = None,
    seed: int = 0,
) -> BodyParams:
    """Baseline without learned correspondence (NICP-style registration): every frame fitted to its
    points by Chamfer alone (plus a pose prior). ``coarse_steps`` from each of ``2 x headings``
    initial orientations (upright and upside down), then ``fine_steps`` from the best one. The mean
    shape is used; scale and translation are fitted."""
    t = points.shape[0]
    dt = body.dtype
    target = random_subset_torch(points.to(dt), num_points, torch.Generator().manual_seed(seed))
    prior = prior or GaussianPosePrior.fit(body)
    R0 = _yaw_rotations(headings, dt)  # (H, 3, 3)
    h = R0.shape[0]
    tgt = target.repeat_interleave(h, 0)  # (T*H, N, 3)
    p0 = body.rest_params(t * h)
    p0.global_orient = matrix_to_axis_angle(R0.repeat(t, 1, 1))
    with torch.no_grad():
        p0.transl = tgt.mean(1) - body(p0).vertices.mean(1)
    coarse, loss = _chamfer_fit(body, tgt, p0, steps=coarse_steps, lr=lr, prior=prior, prior_weight=prior_weight)
    sel = torch.arange(t) * h + loss.reshape(t, h).argmin(1)
    fine, _ = _chamfer_fit(body, target, coarse[sel], steps=fine_steps, lr=lr / 2, prior=prior, prior_weight=prior_weight)
    return fine


def optimize_latent(
    model: CorrAE,
    points: Tensor,
    *,
    steps: int = 200,
    lr: float = 1e-3,
    chamfer_weight: float = 100.0,
    acc_weight: float = 1000.0,
    num_points: int = 2048,
    search_every: int = 5,
    seed: int = 0,
) -> tuple[Tensor, float]:
    """Ablation baseline: optimise CorrAE's per-frame latent codes (init: the encoder's) with the
    same Chamfer and acceleration terms as ours; returns the decoded vertices (T, V, 3) and the
    seconds the encoder took (its correspondence time)."""
    from intertrack.models.corrae import normalize_points

    g = torch.Generator().manual_seed(seed)
    target = random_subset_torch(points.float(), num_points, g)
    inp, c, s = normalize_points(random_subset_torch(points.float(), 1024, g))
    model.eval()
    flags = [p_.requires_grad for p_ in model.parameters()]
    for p_ in model.parameters():  # gradients only for the codes
        p_.requires_grad_(False)
    t0 = time.time()
    with torch.no_grad():
        z = model.encode(inp)
    encode_s = time.time() - t0
    z = z.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    chamfer = CachedChamfer(target, every=search_every)
    for step in range(steps):
        v = model.decode(z) * s + c
        loss = chamfer_weight * chamfer(v, step).mean()
        if v.shape[0] >= 3:
            loss = loss + acc_weight * acceleration(v).pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for p_, flag in zip(model.parameters(), flags, strict=True):
        p_.requires_grad_(flag)
    with torch.no_grad():
        return model.decode(z) * s + c, encode_s
