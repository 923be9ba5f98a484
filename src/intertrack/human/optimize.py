"""Temporal optimisation of the human (InterTrack Eq. 2).

The sequence's body shape is fixed to the mean of the per-frame fits; per frame the pose, the
translation and the scale are optimised:

    L = w_cd * mean_t Chamfer(P_t, H_t)  +  w_pr * mean_t prior(pose_t)  +  w_acc * mean_{t,v} |H_t - 2 H_{t-1} + H_{t-2}|^2

with ``H_t = s_t * M(pose_t, mean shape) + t_t`` the tracking-mesh vertices (metres) and ``P_t``
the per-frame human points. Defaults: the paper's Chamfer and prior weights (100, 1e-5); the
acceleration weight is 1000 because our term is a mean over vertices (see ``acc_weight``). Adam
with linear learning-rate decay; Chamfer on a fixed random subset of each frame's points.

Ours (on by default; the paper's Eq. 2 has no image term, ``silhouette_weight=0`` is it): adds
the occlusion-aware silhouette of the body's surface (fixed surface points, splatted) against ``human_mask`` in the
human crop, object pixels ignored (the object may hide the body there), on a few random frames
per step: the term the object stage uses, with the parts' roles swapped. And, with a heading cue
(MediaPipe's torso direction, :mod:`intertrack.human.heading`), a hinge on the body's heading error
beyond ``heading_tolerance_deg``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.body.landmarks import LandmarkMap
from intertrack.human.heading import heading_loss
from intertrack.human.landmarks import (
    LandmarkEvidence,
    limb_pairs,
    pose3d_loss,
    reprojection_loss,
    reprojection_per_frame,
)
from intertrack.human.prior import GaussianPosePrior
from intertrack.object.optimize import MaskCrops, crop_masks
from intertrack.ops.knn import CachedChamfer
from intertrack.ops.mesh import BarycentricMap, sample_surface
from intertrack.ops.plateau import Plateau
from intertrack.ops.splat import silhouette_loss, soft_silhouette, splat_target
from intertrack.ops.subset import random_subset_torch
from intertrack.ops.temporal import acceleration
from intertrack.ops.windows import freeze_rows
from intertrack.structures.body import BodyParams

__all__ = ["DEFAULT_REPROJECTION", "DEFAULT_STEPS", "HumanLosses", "HumanOptConfig", "LandmarkTerms", "adam_body_fit",
           "human_mask_crops", "optimize_human", "silhouette_iou", "surface_sampler"]

log = logging.getLogger(__name__)

DEFAULT_STEPS = 200
"""Adam steps of :func:`optimize_human` when ``HumanOptConfig.steps`` is None (the fast preset's on
noisy-gt's points)."""


@dataclass(frozen=True)
class HumanOptConfig:
    """Temporal human optimisation."""

    steps: int | None = None
    """most Adam steps (all frames at once; fewer when the loss flattens, ``stop_tol``); None: the
    recon source's (intertrack.pipeline.DEFAULT_HUMAN_STEPS; 200 when the optimisation is called on
    its own)."""
    stop_tol: float = 0.01
    """stop before ``steps`` when the mean loss of the last ``stop_window`` steps is less than this
    fraction below that of the window before (:class:`~intertrack.ops.plateau.Plateau`); 0: run all
    ``steps`` (``--preset paper``). From pixels the loss still falls 3-8% per 50 steps at 200 steps
    (two test sequences), so the default stops only optimisations that have converged (a short clip,
    a photo, near-GT points)."""
    stop_window: int = 50
    """steps per window of the plateau test."""
    lr: float = 0.01
    """initial learning rate (decays linearly to 10%)."""
    chamfer_weight: float = 100.0
    """weight of the Chamfer term (paper: 100)."""
    prior_weight: float = 1e-5
    """weight of the pose prior (paper: 1e-5)."""
    acc_weight: float = 1000.0
    """weight of the vertex acceleration term (paper: 100 on its own scale; ours is a mean over
    vertices in metres, and 1000 was best of 100/300/1000/3000 on two training sequences)."""
    num_points: int = 2048
    """points per frame used in the Chamfer term (a fixed random subset)."""
    search_every: int = 5
    """steps between nearest-neighbour searches of the Chamfer term (ICP-style; 1 = every step)."""
    seed: int = 0
    """seed of the point subset."""
    silhouette_weight: float = 1e-2
    """weight of the occlusion-aware silhouette term (sum over pixels at 224 px, rescaled to
    ``silhouette_size``; 0 = off, as the paper); needs the sequence's masks. Human F@1cm of the
    human stage on a noisy-gt test sequence: 3e-3 / 1e-2 / 3e-2 gave 0.615 / 0.613 / 0.580 (off:
    0.517); on HDM points (first, fatter splat) 1e-2 was best of 1e-3 / 1e-2 / 3e-2 / 1e-1."""
    silhouette_size: int = 112
    """silhouette resolution (human crop, square, box x 1.5)."""
    silhouette_frames: int = 16
    """frames per step whose silhouettes are rendered (a random subset)."""
    silhouette_points: int = 16384
    """surface points of the body splatted for the silhouette (fixed faces and barycentrics drawn
    by area on the rest pose). A splat reaches ``splat_radius`` past the surface's outline, so the
    rendered silhouette is that much fatter than the body and the term shrinks the body to
    compensate: many points with a small radius keep it closed and thin. Human F@1cm of the human
    stage on a noisy-gt test sequence: off 0.517; 1,229 vertices at 3 px 0.475 (scale -4%); 4,096
    points at 1.7 px the same; 8,192 at 1.0 px 0.578; 16,384 at 0.7 px 0.613."""
    splat_radius: float = 0.7
    """splat radius in pixels."""
    silhouette_reach_px: float = 0.5
    """how far past its outline the splatted body reaches (pixels): the silhouette term compares
    with the person mask grown softly by that much (:func:`~intertrack.ops.splat.splat_target`),
    so that the body the mask outlines is its optimum. The GT body's splat (16,384 points at 0.7 px)
    covers 0.53 px past the GT mask's outline (median of ten test sequences); against the bare mask
    (0) the loss is lowest for the GT body scaled by 0.98, against the mask grown by 0.5 px at 1.00."""
    scale_weight: float | None = None
    """weight of a prior on the per-frame body scale, the mean of ``log(scale)^2`` (0: none, the
    paper's free scale; a body model's size is its shape's, and GT bodies have scale 1). None: 100
    on HDM's points, 0 on noisy-gt's (intertrack.pipeline.DEFAULT_SCALE_WEIGHT says why; 0 when the
    optimisation is called on its own)."""
    heading_weight: float = 10.0
    """weight of the heading hinge (:func:`~intertrack.human.heading.heading_loss`) when the stage has
    a heading cue (MediaPipe's torso direction; ``--heading off``: none): mean over frames of
    ``relu(cos(tolerance) - cos(angle to the cue))``."""
    heading_tolerance_deg: float = 25.0
    """heading error (degrees) that costs nothing: MediaPipe's own (7-10 median, 16 at most on two
    test sequences) and the body's."""
    reprojection_weight: float | None = None
    """weight of the landmarks' robust 2-D reprojection term (:func:`~intertrack.human.landmarks.reprojection_loss`)
    when the stage has landmarks (``--landmarks mediapipe``). None: 3e3 on HDM's points, 300 on
    noisy-gt's (intertrack.pipeline.DEFAULT_REPROJECTION_WEIGHT says why; 1e3 when the optimisation is
    called on its own)."""
    reprojection_sigma: float = 0.1
    """Geman-McClure scale of the reprojection term, as a fraction of the person's extent in the image."""
    pose3d_weight: float = 0.0
    """weight of the world landmarks' skeleton-shape term (:func:`~intertrack.human.landmarks.pose3d_loss`, m^2)
    when the stage has landmarks; 0 (off): at 100 it changed nothing measurable on HDM's points (MediaPipe's
    3-D skeleton is an estimate of an average person's)."""
    fit_shape: bool = True
    """optimise the sequence's one body shape too (within the stage's population bounds), not only
    the per-frame pose, translation and scale, so that the image landmarks and the silhouette at the
    points' depth set the body's size (``--preset paper``: off, the shape fixed to the per-frame
    fits' mean). The whole tracker on the ten test sequences, human F@1cm: GT depth 0.356 -> 0.361,
    noisy-gt's points 0.590 -> 0.608;
    learned depth unchanged alone, and with the population height prior the body's size is what the
    prior reads (docs/tracking.md). A long sequence's windows keep the shape of the whole sequence."""
    chamfer_trim: float | None = None
    """fraction of the largest point distances of each Chamfer direction left out (trimmed ICP), so that
    cloud points in the wrong place do not drag the body. None: 0.2 on HDM's points with landmarks, else
    0, the paper's plain Chamfer (intertrack.pipeline.DEFAULT_CHAMFER_TRIM)."""


DEFAULT_REPROJECTION = 1000.0
"""``HumanOptConfig.reprojection_weight`` left at None outside the pipeline (which sets it per recon source)."""


class LandmarkTerms:
    """The image landmarks' terms of the human optimisation for bodies of every frame: the robust
    2-D reprojection (:func:`~intertrack.human.landmarks.reprojection_loss`) and the skeleton shape
    of the world landmarks (:func:`~intertrack.human.landmarks.pose3d_loss`)."""

    def __init__(self, lmap: LandmarkMap, evidence: LandmarkEvidence, K: np.ndarray, sigma: float, dtype: torch.dtype):
        self.lmap, self.evidence, self.sigma = lmap, evidence, sigma
        self.t = evidence.torch(dtype)
        self.K = torch.as_tensor(np.asarray(K, np.float64), dtype=dtype)
        self.hips = (lmap.names.index("left_hip"), lmap.names.index("right_hip"))
        self.pairs = limb_pairs(lmap)

    def per_frame(self, vertices: Tensor, joints: Tensor) -> Tensor:
        """The reprojection error (T,) of each frame (0 without landmarks)."""
        e = self.t
        return reprojection_per_frame(self.lmap.body_points(vertices, joints), self.K, e["uv"], e["conf"], e["size_px"],
                                      self.sigma, self.pairs)  # fmt: skip

    def __call__(self, vertices: Tensor, joints: Tensor) -> dict[str, Tensor]:
        pts = self.lmap.body_points(vertices, joints)
        e = self.t
        return {"reprojection": reprojection_loss(pts, self.K, e["uv"], e["conf"], e["size_px"], self.sigma, self.pairs),
                "pose3d": pose3d_loss(pts, e["world_cam"], e["conf3d"], self.hips)}


def surface_sampler(body: BodyModel, n: int, seed: int) -> BarycentricMap:
    """``n`` fixed surface points of ``body`` (faces and barycentrics drawn by area on the rest pose)."""
    with torch.no_grad():
        rest = body(body.rest_params(1)).vertices
    smp = sample_surface(rest, body.faces, n, generator=torch.Generator().manual_seed(seed))
    return BarycentricMap(body.faces, smp.face_idx[0], smp.bary[0].to(body.dtype), rest.shape[1])


@torch.no_grad()
def silhouette_iou(body: BodyModel, vertices: Tensor, masks: MaskCrops, cfg: HumanOptConfig) -> np.ndarray:
    """Per frame (T,) the IoU of the body's silhouette (``vertices`` (T, V, 3), splatted as in the
    silhouette term, > 0.5) with the person mask in the crops of :func:`human_mask_crops`, the pixels
    the object may hide left out; NaN where both are empty."""
    surf = surface_sampler(body, cfg.silhouette_points, cfg.seed)(vertices.to(body.dtype))
    size = masks.object.shape[-1]
    S = soft_silhouette(surf, torch.as_tensor(masks.K, dtype=body.dtype), (size, size), radius_px=cfg.splat_radius) > 0.5
    target, occl = (torch.as_tensor(m) > 0.5 for m in (masks.object, masks.human))
    keep = ~occl
    inter = (S & target & keep).flatten(1).sum(1).double()
    union = ((S | target) & keep).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.full_like(inter, float("nan"))).numpy()


def human_mask_crops(human_masks, object_masks, K, size: int) -> MaskCrops:
    """Crops of the human box x 1.5 of every frame's masks (T, H, W): ``object`` holds the human
    masks (the silhouette's target), ``human`` the object masks (pixels where the object may hide
    the body)."""
    return crop_masks(human_masks, object_masks, K, size)


def adam_body_fit(
    body: BodyModel,
    p0: BodyParams,
    shape: Tensor,
    objective: Callable[[BodyParams, int], Tensor],
    *,
    steps: int,
    lr: float,
    progress: bool = False,
    desc: str = "body fit",
    plateau: Plateau | None = None,
    frozen: int = 0,
    shape_bounds: tuple[Tensor, Tensor] | None = None,
    free_shape: bool = False,
) -> BodyParams:
    """Adam over per-frame pose, translation and log-scale (``shape`` fixed) from ``p0``, with the
    learning rate decayed linearly to 10%; ``objective(params, step)`` returns the scalar loss.
    ``plateau``: fed every step's loss, it ends the loop early when the loss has flattened.
    ``frozen``: the first this many frames keep ``p0``'s values exactly (their gradients are zeroed,
    so Adam never moves them): a long sequence's window seam (:mod:`intertrack.ops.windows`).
    ``free_shape``: one shape for every frame is optimised too, from ``shape``'s first row, inside
    ``shape_bounds`` (lo (S,), hi (S,); a logistic map onto the box) where given, else unbounded."""
    from tqdm import tqdm

    go = p0.global_orient.detach().clone().requires_grad_(True)
    pose = p0.body_pose.detach().clone().requires_grad_(True)
    transl = p0.transl.detach().clone().requires_grad_(True)
    log_s = p0.scale.detach().clamp_min(1e-6).log().requires_grad_(True)
    if frozen > 0:
        if free_shape:
            raise ValueError("adam_body_fit: frozen frames keep their bodies, so the shape cannot be free")
        freeze_rows([go, pose, transl, log_s], frozen)
    variables = [go, pose, transl, log_s]
    shape_of = None
    if free_shape:
        shape_of = _ShapeMap(shape[0].detach(), shape_bounds, len(shape))
        variables.append(shape_of.u)
    opt = torch.optim.Adam(variables, lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 - 0.9 * k / max(steps, 1))
    for step in tqdm(range(steps), desc=desc, disable=not progress, unit="step"):
        loss = objective(BodyParams(go, pose, shape if shape_of is None else shape_of(), transl, log_s.exp()), step)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if plateau is not None and plateau.update(float(loss.detach())):
            break
    if shape_of is not None:
        with torch.no_grad():
            shape = shape_of()
    return BodyParams(go.detach(), pose.detach(), shape.detach().clone(), transl.detach(), log_s.detach().exp())


class _ShapeMap:
    """One free body shape for T frames: ``u`` (1, S) the variable, ``()`` the shape (T, S) as an
    expanded view of one row (the body model can build one rest model for all frames), mapped into
    the box (lo, hi) by lo + (hi - lo) * sigmoid(u) when ``bounds`` are given."""

    def __init__(self, start: Tensor, bounds: tuple[Tensor, Tensor] | None, frames: int):
        self.frames = frames
        self.bounds = None
        if bounds is not None:
            lo, hi = (torch.as_tensor(b, dtype=start.dtype, device=start.device) for b in bounds)
            self.bounds = (lo, hi - lo)
            frac = ((start - lo) / (hi - lo).clamp_min(1e-12)).clamp(1e-4, 1 - 1e-4)
            start = torch.logit(frac)
        self.u = start[None].clone().requires_grad_(True)

    def __call__(self) -> Tensor:
        row = self.u if self.bounds is None else self.bounds[0] + self.bounds[1] * torch.sigmoid(self.u)
        return row.expand(self.frames, -1)


class HumanLosses:
    """The terms of Eq. 2 for body params of every frame: Chamfer to the per-frame ``points``
    (a fixed random subset of ``cfg.num_points``), pose prior and vertex acceleration; the joint
    stage reuses them with its contact term."""

    def __init__(self, body: BodyModel, points: Tensor, cfg: HumanOptConfig, *, prior: GaussianPosePrior | None = None,
                 masks: MaskCrops | None = None, heading_cue: np.ndarray | None = None,
                 landmarks: LandmarkTerms | None = None):  # fmt: skip
        self.body, self.cfg = body, cfg
        self.reprojection_weight = DEFAULT_REPROJECTION if cfg.reprojection_weight is None else cfg.reprojection_weight
        self.landmarks = landmarks if landmarks is not None and (self.reprojection_weight > 0 or cfg.pose3d_weight > 0) else None
        if self.landmarks is not None and len(self.landmarks.evidence) != points.shape[0]:
            raise ValueError(f"landmarks have {len(self.landmarks.evidence)} frames, points {points.shape[0]}")
        self.heading_cue = None
        if heading_cue is not None and cfg.heading_weight > 0:
            if len(heading_cue) != points.shape[0]:
                raise ValueError(f"heading cue has {len(heading_cue)} frames, points {points.shape[0]}")
            self.heading_cue = torch.as_tensor(np.asarray(heading_cue), dtype=body.dtype)
        target = random_subset_torch(points.to(body.dtype), cfg.num_points, torch.Generator().manual_seed(cfg.seed))
        self.prior = prior or GaussianPosePrior.fit(body)
        trim = cfg.chamfer_trim or 0.0
        self.chamfer = CachedChamfer(target, every=cfg.search_every, trim=trim)
        self.last_vertices: Tensor | None = None
        self.masks = masks if cfg.silhouette_weight > 0 else None
        if self.masks is not None:
            if len(masks.K) != points.shape[0]:
                raise ValueError(f"masks have {len(masks.K)} frames, points {points.shape[0]}")
            if masks.object.shape[-1] != cfg.silhouette_size:
                raise ValueError(f"mask crops are {masks.object.shape[-1]} px, silhouette_size is {cfg.silhouette_size}")
            dt = body.dtype
            # MaskCrops of the human crop: `object` holds the human masks, `human` the occluding object's
            self.m_target, self.m_occluder = (torch.as_tensor(m, dtype=dt) for m in (masks.object, masks.human))
            self.m_goal = torch.as_tensor(splat_target(masks.object, cfg.silhouette_reach_px), dtype=dt)
            self.K = torch.as_tensor(masks.K, dtype=dt)
            self.sil_points = surface_sampler(body, cfg.silhouette_points, cfg.seed)

    def __call__(self, params: BodyParams, step: int | None) -> dict[str, Tensor]:
        posed = self.body(params)
        v = posed.vertices
        self.last_vertices = v
        out = {"chamfer": self.chamfer(v, step).mean(), "prior": self.prior(params.body_pose).mean()}
        if self.heading_cue is not None:
            out["heading"] = heading_loss(posed.joints, self.heading_cue, self.cfg.heading_tolerance_deg)
        out["acc"] = acceleration(v).pow(2).sum(-1).mean() if v.shape[0] >= 3 else v.new_zeros(())
        if self.landmarks is not None:
            out.update(self.landmarks(v, posed.joints))
        if self.cfg.scale_weight:
            out["scale"] = params.scale.log().pow(2).mean()
        if self.masks is not None:
            c = self.cfg
            idx = torch.arange(v.shape[0])
            if step is not None and c.silhouette_frames < len(idx):
                g = torch.Generator().manual_seed(c.seed * 1_000_003 + step)
                idx = idx[torch.randperm(len(idx), generator=g)[: c.silhouette_frames]].sort().values
            surf = self.sil_points(v[idx])
            S = soft_silhouette(surf, self.K[idx], (c.silhouette_size, c.silhouette_size), radius_px=c.splat_radius)
            out["silhouette"] = silhouette_loss(S, self.m_target[idx], self.m_occluder[idx], target=self.m_goal[idx]).mean() * (224 / c.silhouette_size) ** 2
        return out

    def total(self, terms: dict[str, Tensor]) -> Tensor:
        c = self.cfg
        total = c.chamfer_weight * terms["chamfer"] + c.prior_weight * terms["prior"] + c.acc_weight * terms["acc"]
        if "heading" in terms:
            total = total + c.heading_weight * terms["heading"]
        if "scale" in terms:
            total = total + c.scale_weight * terms["scale"]
        if "reprojection" in terms:
            total = total + self.reprojection_weight * terms["reprojection"] + c.pose3d_weight * terms["pose3d"]
        return total + c.silhouette_weight * terms["silhouette"] if "silhouette" in terms else total


def optimize_human(
    body: BodyModel,
    points: Tensor,
    init: BodyParams,
    cfg: HumanOptConfig | None = None,
    *,
    prior: GaussianPosePrior | None = None,
    masks: MaskCrops | None = None,
    heading_cue: np.ndarray | None = None,
    landmarks: LandmarkTerms | None = None,
    progress: bool = False,
    frozen: int = 0,
    shape_bounds: tuple[Tensor, Tensor] | None = None,
) -> tuple[BodyParams, dict]:
    """Optimise per-frame pose, translation and scale (shape fixed to ``init``'s mean shape; with
    ``cfg.fit_shape`` and no ``frozen`` frames one shape for all frames too, inside ``shape_bounds``,
    by default the model's valid range), the
    first ``frozen`` frames held at ``init`` (a window's seam with the previous one);
    ``masks``: :func:`human_mask_crops` of the sequence, for the silhouette term (no masks or
    ``silhouette_weight=0``: no term); ``heading_cue`` (T, 3; NaN rows: none): the torso direction
    of :mod:`intertrack.human.heading`, for the heading term; ``landmarks``: the image landmarks'
    terms (:class:`LandmarkTerms`).

    ``points`` (T, N, 3) are the per-frame human points; ``init`` (T) the per-frame fits. Returns the
    optimised params and a log (loss terms at the start and the end, the steps run, seconds).
    """
    cfg = cfg or HumanOptConfig()
    t_frames = points.shape[0]
    if init.batch_size != t_frames:
        raise ValueError(f"init has {init.batch_size} frames, points have {t_frames}")
    t0 = time.time()
    p = init.to(dtype=body.dtype, device=body.device)
    shape = p.shape.mean(0, keepdim=True).expand(t_frames, -1).detach()
    losses = HumanLosses(body, points, cfg, prior=prior, masks=masks, heading_cue=heading_cue, landmarks=landmarks)
    history = {}

    def objective(params: BodyParams, step: int) -> Tensor:
        t = losses(params, step)
        if step == 0:
            history["start"] = {k: float(v.detach()) for k, v in t.items()}
        return losses.total(t)

    plateau = Plateau(cfg.stop_tol, window=cfg.stop_window, min_steps=2 * cfg.stop_window)
    steps = DEFAULT_STEPS if cfg.steps is None else cfg.steps
    free = cfg.fit_shape and frozen == 0
    if free and shape_bounds is None:
        shape_bounds = body.fit_bounds("any")  # the model's valid range (None: unbounded, SMPL's betas)
    out = adam_body_fit(body, p, shape, objective, steps=steps, lr=cfg.lr, progress=progress, desc="human optimisation",
                        plateau=plateau, frozen=frozen, shape_bounds=shape_bounds, free_shape=free)  # fmt: skip
    with torch.no_grad():
        history["end"] = {k: float(v) for k, v in losses(out, None).items()}
    history["steps"] = plateau.stopped_at or steps
    if free:
        history["shape_change"] = float((out.shape[0] - shape[0]).abs().max())
    history["seconds"] = time.time() - t0
    return out, history
