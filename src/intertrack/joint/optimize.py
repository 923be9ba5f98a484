"""Joint human-object refinement (InterTrack Eq. 4): the contacts of the per-frame reconstruction
pull the tracked body and object together while the separate terms keep what their stages reached.

    L = L_hum (Eq. 2: Chamfer x100, prior x1e-5, vertex acceleration)
      + L_obj (Chamfer x10, silhouette x1e-3 and edge x1e-4 weighted by visibility, rotation acceleration x50)
      + 10 * sum_frames vis_i * mean_pairs |O_i[j] - H_i[k]|^2

Only the body pose (global orientation + joints) and the object rotation move (paper Supp.; the
release too); shape, translations and scales are frozen. Object and contact terms are measured in
the object stage's normalised space, the human terms in metres with the human stage's weights.
Deviation: the object Chamfer keeps the object stage's visibility gate (the release applies it to
every frame; hidden frames' per-frame points are the least reliable), and every step sees all
frames (the release: random 64-frame windows) since the refinement is short.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from intertrack.body.base import BodyModel
from intertrack.human.optimize import HumanLosses, HumanOptConfig, LandmarkTerms
from intertrack.human.prior import GaussianPosePrior
from intertrack.joint.contacts import Contacts
from intertrack.object.optimize import (
    DTYPE,
    MaskCrops,
    ObjectLosses,
    ObjectOptConfig,
    ObjectPose,
    ObjectTrack,
    normalising_frame,
    warmup_cosine,
)
from intertrack.ops.subset import random_subset
from intertrack.ops.windows import freeze_rows
from intertrack.structures.body import BodyParams

__all__ = ["JointOptConfig", "JointResult", "optimize_joint"]


@dataclass(frozen=True)
class JointOptConfig:
    """Contact-aware refinement."""

    steps: int = 100
    """Adam steps, all frames per step (paper: 2,500 with batch 64)."""
    lr_human: float = 3e-3
    """peak learning rate of the body pose (paper: 1e-3 over 2,500 steps)."""
    lr_object: float = 2e-3
    """peak learning rate of the object rotation residual (paper: 6e-4)."""
    contact_weight: float = 10.0
    """weight of the contact term (paper: 10)."""
    contact_threshold: float = 0.02
    """contact distance in the per-frame normalised space (paper: 0.02)."""
    min_pairs: int = 5
    """frames with fewer contact pairs have none (release: 5)."""


@dataclass
class JointResult:
    params: BodyParams
    vertices: np.ndarray
    object: ObjectTrack
    log: dict


def optimize_joint(
    body: BodyModel,
    params: BodyParams,
    human_points: np.ndarray,
    object_points: np.ndarray,
    obj: ObjectTrack,
    visibility: np.ndarray,
    masks: MaskCrops | None,
    contacts: Contacts,
    cfg: JointOptConfig | None = None,
    *,
    human_cfg: HumanOptConfig | None = None,
    object_cfg: ObjectOptConfig | None = None,
    prior: GaussianPosePrior | None = None,
    human_masks: MaskCrops | None = None,
    heading_cue: np.ndarray | None = None,
    landmarks: LandmarkTerms | None = None,
    progress: bool = False,
    normalisation: tuple[np.ndarray, float] | None = None,
    gate: float | None = None,
    head: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> JointResult:
    """Refine ``params`` (the tracked body, T frames) and ``obj``'s rotations with the contacts;
    ``human_masks`` (:func:`~intertrack.human.optimize.human_mask_crops`), ``heading_cue`` and
    ``landmarks`` keep the human stage's silhouette, heading and image-landmark terms when it has them.
    A window of a long sequence passes the sequence's ``normalisation`` (centre, size) and visibility
    ``gate``, and its ``head``: (global_orient (H, 3), body_pose (H, P, 3), object R (H, 3, 3)) of the
    previous window's last H frames, which the first H frames take and keep."""
    from tqdm import tqdm

    cfg, hcfg, ocfg = cfg or JointOptConfig(), human_cfg or HumanOptConfig(), object_cfg or ObjectOptConfig()
    t0 = time.time()
    t_frames = human_points.shape[0]
    dt = DTYPE
    centre, D = normalising_frame(human_points, object_points) if normalisation is None else normalisation
    vis = np.asarray(visibility, dtype=np.float64)
    if gate is None:
        gate = ocfg.visibility_gate if (vis > ocfg.visibility_gate).any() else vis.max() - 1e-9
    h = 0 if head is None else len(head[0])
    R_obj = np.array(obj.R)
    if h:
        R_obj[:h] = head[2]
    rng = np.random.default_rng(ocfg.seed)
    target_n = (random_subset(object_points, ocfg.target_points, rng) - centre) / D
    olosses = ObjectLosses(target_n, masks, ocfg, centre, D, frame_weight=vis, chamfer_frame_weight=(vis > gate).astype(np.float64))
    oweights = {"chamfer": ocfg.chamfer_weight, "silhouette": olosses.silhouette_weight, "edge": ocfg.edge_weight,
                "acc_rotation": ocfg.acc_rotation_weight}  # fmt: skip
    w = torch.zeros(t_frames, 3, dtype=dt, requires_grad=True)
    canonical = torch.as_tensor(obj.canonical / D, dtype=dt)
    # the object terms see ocfg.num_points of the canonical points (a dense result would only slow them); contacts use their own
    sub = canonical[torch.as_tensor(np.sort(rng.choice(len(canonical), ocfg.num_points, replace=False)))] \
        if len(canonical) > ocfg.num_points else canonical
    pose = ObjectPose(sub, w, torch.as_tensor((obj.t - centre) / D, dtype=dt), torch.as_tensor(np.log(obj.scale), dtype=dt),
                      torch.as_tensor(R_obj, dtype=dt), recentre=False)  # fmt: skip
    hlosses = HumanLosses(body, torch.as_tensor(human_points), hcfg, prior=prior, masks=human_masks,
                          heading_cue=heading_cue, landmarks=landmarks)  # fmt: skip
    p = params.to(dtype=body.dtype)
    go = p.global_orient.detach().clone().requires_grad_(True)
    bp = p.body_pose.detach().clone().requires_grad_(True)
    if h:
        with torch.no_grad():
            go[:h] = torch.as_tensor(np.asarray(head[0]), dtype=go.dtype)
            bp[:h] = torch.as_tensor(np.asarray(head[1]), dtype=bp.dtype)
        freeze_rows([go, bp, w], h)
    fixed = {"shape": p.shape.mean(0, keepdim=True).expand(t_frames, -1).detach(), "transl": p.transl.detach(),
             "scale": p.scale.detach()}  # fmt: skip
    opt = torch.optim.Adam([{"params": [go, bp], "lr": cfg.lr_human}, {"params": [w], "lr": cfg.lr_object}])
    base_lr = [cfg.lr_human, cfg.lr_object]
    cf = torch.as_tensor(contacts.frame)
    ch = torch.as_tensor(contacts.human_vertex)
    co = torch.as_tensor(contacts.object_point)
    vis_t = torch.as_tensor(vis, dtype=dt)
    counts = torch.bincount(cf, minlength=t_frames).clamp_min(1).to(dt)

    def terms(step: int | None) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        bparams = BodyParams(go, bp, **fixed)
        h = hlosses(bparams, step)
        o = olosses(pose, slice(0, t_frames), step)
        total = hlosses.total(h) + olosses.total(o, oweights)
        if len(cf):
            x_obj = pose.place(cf, canonical[co])
            v = (hlosses.last_vertices.to(dt) - olosses.centre) / D
            d2 = (x_obj - v[cf, ch]).pow(2).sum(-1)
            per_frame = torch.zeros(t_frames, dtype=dt).index_add(0, cf, d2) / counts
            contact = (vis_t * per_frame).sum()
            total = total + cfg.contact_weight * contact
            h["contact"] = contact
        return {**h, **{f"object_{k}": v for k, v in o.items()}}, total

    history: dict = {"pairs": len(cf), "frames_with_contact": int(torch.unique(cf).numel())}
    for step in tqdm(range(cfg.steps), desc="joint optimisation", disable=not progress, unit="step"):
        tm, total = terms(step)
        if step == 0:
            history["start"] = {k: float(v.detach()) for k, v in tm.items()}
        for g, lr in zip(opt.param_groups, base_lr, strict=True):
            g["lr"] = lr * warmup_cosine(step, cfg.steps)
        opt.zero_grad()
        total.backward()
        opt.step()
    with torch.no_grad():
        tm, _ = terms(None)
        history["end"] = {k: float(v) for k, v in tm.items()}
        out_params = BodyParams(go.detach(), bp.detach(), **fixed)
        verts = body(out_params).vertices.float().numpy()
        _, R, _, _ = pose.metric(D, centre)
    history["seconds"] = time.time() - t0
    new_obj = ObjectTrack(obj.canonical, R.astype(np.float32), obj.t, obj.scale, obj.canonical_frame, obj.log)
    return JointResult(out_params, verts, new_obj, history)
