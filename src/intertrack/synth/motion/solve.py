"""(Work in progress, see issue 3: contacts converge to under 2 cm; interpenetration of the full
mesh is still up to ~1-2.5 cm, where the issue asks for under 1 cm.)

From an interaction script to a physically plausible motion: the paper's interaction
optimisation over body pose, body shape and per-frame object translation, with contact (400),
normal (6.25), interpenetration (9), initialisation (100) and acceleration (10) terms, plus a
ground term that keeps the feet on the floor.

Distances come from :class:`~intertrack.synth.motion.sdf.ObjectSDF` (exact nearest-sample
distance, sign from a filled voxel grid), which copes with non-watertight furniture meshes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.ops.mesh import vertex_normals
from intertrack.ops.temporal import acceleration
from intertrack.structures.body import BodyParams
from intertrack.synth.motion.script import InteractionScript
from intertrack.synth.motion.sdf import ObjectSDF
from intertrack.synth.objects.canonical import ObjectInstance

__all__ = ["InteractionWeights", "SolvedMotion", "body_part_vertices", "near_object", "signed_distance", "solve_interaction"]

log = logging.getLogger(__name__)


@dataclass
class InteractionWeights:
    """Loss weights (the paper's defaults for the first five)."""

    contact: float = 400.0
    normal: float = 6.25
    penetration: float = 9.0
    init: float = 100.0
    acceleration: float = 10.0
    ground: float = 1000.0


@dataclass
class SolvedMotion:
    params: BodyParams  # world frame (Y up, ground y = 0)
    R_obj: np.ndarray  # (T, 3, 3)
    t_obj: np.ndarray  # (T, 3)
    losses: dict[str, float]


def body_part_vertices(model: BodyModel) -> dict[str, Tensor]:
    """Vertex ids of the parts that touch objects, found on the rest mesh: the hands (within 7 cm
    of the middle-finger base), the buttocks and the soles."""
    with torch.no_grad():
        out = model(model.rest_params(1))
    v, j = out.vertices[0], out.joints[0]
    J = {n: j[i] for i, n in enumerate(model.joint_names)}
    parts = {}
    for side in ("left", "right"):
        parts[f"{side}_hand"] = torch.nonzero((v - J[f"{side}_hand"]).norm(dim=-1) < 0.07)[:, 0]
    pel = J["pelvis"]
    but = (v[:, 1] < pel[1] - 0.02) & (v[:, 1] > pel[1] - 0.16) & (v[:, 2] < pel[2] - 0.04) & ((v[:, 0] - pel[0]).abs() < 0.17)
    parts["buttocks"] = torch.nonzero(but)[:, 0]
    foot_y = torch.minimum(J["left_ankle"][1], J["right_ankle"][1])
    parts["soles"] = torch.nonzero(v[:, 1] < foot_y - 0.03)[:, 0]
    for k, ids in parts.items():
        if len(ids) == 0:
            raise RuntimeError(f"{model.name}: found no {k} vertices on the rest mesh")
    return parts


def signed_distance(
    points: Tensor, R: Tensor, t: Tensor, sdf: ObjectSDF, *, radius: float | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Distance and signed distance (negative inside) to an object posed by ``R`` (T, 3, 3),
    ``t`` (T, 3) for world points (T, N, 3), and the outward normal (world) of the nearest surface
    point. With ``radius``, only points within it of the object centre are searched; the others
    get distance and signed distance ``FAR``."""
    shape = points.shape[:-1]
    mask = near_object(points, t, radius) if radius is not None else torch.ones(shape, dtype=torch.bool)
    dist = points.new_full(shape, FAR)
    sd = points.new_full(shape, FAR)
    n_world = points.new_zeros((*shape, 3))
    fi, vi = torch.nonzero(mask, as_tuple=True)
    if len(fi):
        local = ((points[fi, vi] - t[fi])[:, None] @ R[fi])[:, 0]  # R^T (p - t)
        d, s, n = sdf(local)
        dist = dist.index_put((fi, vi), d)
        sd = sd.index_put((fi, vi), s)
        n_world = n_world.index_put((fi, vi), (n[:, None] @ R[fi].transpose(-1, -2))[:, 0])
    return dist, sd, n_world


FAR = 1.0  # distance reported for points not searched


def near_object(points: Tensor, t: Tensor, radius: float) -> Tensor:
    """(T, N) mask of points within ``radius`` of the object centre ``t`` (T, 3)."""
    return (points.detach() - t.detach()[:, None]).norm(dim=-1) < radius


def solve_interaction(
    model: BodyModel,
    script: InteractionScript,
    obj: ObjectInstance,
    shape: Tensor,
    *,
    weights: InteractionWeights | None = None,
    iters: int = 150,
    lr: float = 0.02,
    skin_margin: float = 0.008,
    seed: int = 0,
) -> SolvedMotion:
    """Optimise the body (and the held object's translation) so that the script's contacts hold,
    nothing interpenetrates, the feet stay on the ground and the motion is smooth: ``iters`` Adam
    steps on ``model`` (Anny's tracking mesh: fast; its vertices keep ``skin_margin`` off the
    object because the rendered full mesh lies outside it). A second stage on the full mesh was
    tried and dropped: its penetration gradients pushed the hands 10-30 cm off their contacts."""
    w = weights or InteractionWeights()
    T = script.num_frames
    dt = model.dtype
    parts = body_part_vertices(model)
    with torch.no_grad():
        sole_y = model(model.rest_params(1)).vertices[0, parts["soles"], 1].min()
    transl0 = torch.zeros(T, 3, dtype=dt)
    transl0[:, 0] = torch.tensor(script.root_xz[:, 0], dtype=dt)
    transl0[:, 2] = torch.tensor(script.root_xz[:, 1], dtype=dt)
    transl0[:, 1] = -sole_y
    pelvis_h = torch.tensor(script.pelvis_height, dtype=dt)
    has_h = ~torch.isnan(pelvis_h)
    if has_h.any():
        transl0[has_h, 1] = pelvis_h[has_h]
    sdf = ObjectSDF(obj.mesh, num_samples=20_000, seed=seed)
    radius = float(np.linalg.norm(obj.extents) / 2 + 0.15)
    ref_pose = torch.stack([model.anatomical_pose(a) for a in script.angles]).to(dt)
    shape0 = shape.to(dt).reshape(1, -1)
    yaw = torch.tensor(script.yaw, dtype=dt)
    go = torch.stack([torch.zeros_like(yaw), yaw, torch.zeros_like(yaw)], -1)
    R_obj = torch.tensor(script.R_obj, dtype=dt)
    t_script = torch.tensor(script.t_obj, dtype=dt)
    moving = torch.tensor(script.moving, dtype=torch.bool)
    pose = ref_pose.clone().requires_grad_(True)
    transl = transl0.clone().requires_grad_(True)
    shape_v = shape0.clone().requires_grad_(True)
    dt_obj = torch.zeros(T, 3, dtype=dt, requires_grad=True)
    opt = torch.optim.Adam([{"params": [pose, transl, dt_obj], "lr": lr}, {"params": [shape_v], "lr": lr * 0.1}])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1.0 - 0.9 * i / max(iters, 1))  # decay to 10%
    contact_masks = {c.part: torch.zeros(T, dtype=torch.bool) for c in script.contacts}
    for c in script.contacts:
        contact_masks[c.part][torch.as_tensor(c.frames, dtype=torch.long)] = True
    xz_ref = torch.tensor(script.root_xz, dtype=dt)
    anchors = {c.part: (torch.tensor(c.anchor, dtype=dt), torch.tensor(c.normal, dtype=dt))
               for c in script.contacts if c.anchor is not None}  # fmt: skip
    hand_joint = {p: model.joint_names.index(p) for p in ("left_hand", "right_hand")}
    touching = {}
    for part in contact_masks:
        m = torch.zeros(model.num_vertices, dtype=torch.bool)
        m[parts[part]] = True
        touching[part] = m
    losses: dict[str, float] = {}
    for it in range(iters):
        opt.zero_grad()
        p = BodyParams(go, pose, shape_v.expand(T, -1), transl, torch.ones(T, dtype=dt))
        out = model(p)
        t_obj = t_script + dt_obj * moving[:, None]
        v = out.vertices
        d_all, sd_all, _ = signed_distance(v, R_obj, t_obj, sdf, radius=radius)
        terms = {}
        c_loss, n_loss = v.new_zeros(()), v.new_zeros(())
        vn = vertex_normals(v, model.faces) if script.contacts else None
        for part, mask in contact_masks.items():
            if not mask.any():
                continue
            ids = parts[part]
            # every vertex of a touching part is searched, however far: it must be pulled in
            d, _, n_c = signed_distance(v[mask][:, ids], R_obj[mask], t_obj[mask], sdf)
            k = min(12, len(ids))
            dk, order = d.topk(k, dim=-1, largest=False)
            c_loss = c_loss + dk.mean()
            dots = (vn[mask][:, ids] * n_c).sum(-1)
            n_loss = n_loss + (1 + torch.gather(dots, 1, order)).mean()
            if part in anchors:  # the grasp: the hand joint 2 cm off the anchor, along its normal
                a, n = anchors[part]
                target = (a + 0.02 * n) @ R_obj[mask].transpose(-1, -2) + t_obj[mask]
                c_loss = c_loss + (out.joints[mask][:, hand_joint[part]] - target).norm(dim=-1).mean()
        terms["contact"] = w.contact * c_loss
        terms["normal"] = w.normal * n_loss
        # the optimised mesh is coarser than the rendered one (Anny's tracking mesh lies up to ~2 cm
        # inside the full one), so non-contact vertices keep ``skin_margin`` away; touching parts
        # get 2 mm of tolerance
        margin = torch.full_like(sd_all, -skin_margin)
        for part, mask in contact_masks.items():
            margin[mask[:, None] & touching[part][None]] = 0.002
        pen = torch.relu(-sd_all - margin) * (d_all < 0.15)
        # penetration ramps in (x0.1 -> x1 over the first half): the limbs must first move past the
        # object to their contacts. (A final x5 phase was tried: it breaks contacts.)
        ramp = min(1.0, 0.1 + 2.0 * it / iters)
        terms["penetration"] = ramp * w.penetration * 1e3 * (pen.square().sum(-1).mean() + pen.amax(-1).square().mean())
        terms["init"] = w.init * ((pose - ref_pose).square().mean() + (transl[:, [0, 2]] - xz_ref).square().mean()
                                  + 0.1 * (shape_v - shape0).square().mean())  # fmt: skip
        terms["acceleration"] = w.acceleration * 100 * (acceleration(out.joints).square().sum(-1).mean()
                                                        + acceleration(t_obj).square().sum(-1).mean())  # fmt: skip
        low = v[:, parts["soles"], 1].min(dim=-1).values
        terms["ground"] = w.ground * low.square().mean()
        loss = sum(terms.values())
        loss.backward()
        opt.step()
        sched.step()
        if model.name == "anny":
            with torch.no_grad():
                shape_v.clamp_(0, 1)
        if it == iters - 1 or it % 50 == 0:
            losses = {k: float(x.detach()) for k, x in terms.items()}
            log.debug("interaction %s it %d: %s", model.topology, it, {k: round(x, 5) for k, x in losses.items()})
    with torch.no_grad():
        t_obj = t_script + dt_obj.detach() * moving[:, None]
        p = BodyParams(go, pose.detach(), shape_v.detach().expand(T, -1), transl.detach(), torch.ones(T, dtype=dt))
        low = model(p).vertices[:, parts["soles"], 1].min(dim=-1).values
        # the floor: shift each frame so that the lowest sole vertex touches y = 0
        p.transl = p.transl - torch.stack([torch.zeros_like(low), low, torch.zeros_like(low)], -1)
    return SolvedMotion(p, np.asarray(script.R_obj, dtype=np.float64), t_obj.numpy().astype(np.float64), losses)
