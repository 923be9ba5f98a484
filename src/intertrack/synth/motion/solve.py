"""(Work in progress, see issue 3: contacts converge, interpenetration does not yet stay under
1 cm on the full mesh.) From an interaction script to a physically plausible motion: the paper's interaction
optimisation over body pose, body shape and per-frame object translation, with contact (400),
normal (6.25), interpenetration (9), initialisation (100) and acceleration (10) terms, plus a
ground term that keeps the feet on the floor.

Penetration uses the signed distance to the nearest object surface sample along its normal
(differentiable through a KD-tree search and a gather), so it needs no SDF grid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.ops.knn import nearest
from intertrack.ops.mesh import vertex_normals
from intertrack.ops.temporal import acceleration
from intertrack.structures.body import BodyParams
from intertrack.synth.motion.script import InteractionScript
from intertrack.synth.objects.canonical import ObjectInstance

__all__ = ["InteractionWeights", "SolvedMotion", "body_part_vertices", "signed_distance", "solve_interaction"]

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
    points: Tensor, R: Tensor, t: Tensor, samples: Tensor, normals: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Distance to an object and its signed version (negative inside) for world points (T, N, 3)
    of an object posed by ``R`` (T, 3, 3), ``t`` (T, 3), given its canonical surface ``samples``
    and outward ``normals`` (M, 3): the nearest sample and the offset along its normal. Works in
    the object frame, so one KD-tree serves all frames. Returns (dist, signed, normal_world)."""
    local = (points - t[:, None]) @ R  # R^T (p - t)
    nn = nearest(local.reshape(1, -1, 3), samples.to(local)[None])
    idx = nn.idx[0]
    s, n = samples.to(local)[idx], normals.to(local)[idx]
    sd = ((local.reshape(-1, 3) - s) * n).sum(-1)
    shape = points.shape[:-1]
    n_world = (n.reshape(*shape, 3) @ R.transpose(-1, -2))
    return nn.dists[0].reshape(shape), sd.reshape(shape), n_world


def _object_samples(obj: ObjectInstance, n: int, seed: int) -> tuple[Tensor, Tensor]:
    import trimesh

    pts, fi = trimesh.sample.sample_surface(obj.mesh, n, seed=seed)
    normals = obj.mesh.face_normals[fi]
    return torch.tensor(pts, dtype=torch.float32), torch.tensor(normals, dtype=torch.float32)


def solve_interaction(
    model: BodyModel,
    script: InteractionScript,
    obj: ObjectInstance,
    shape: Tensor,
    *,
    weights: InteractionWeights | None = None,
    iters: int = 150,
    lr: float = 0.02,
    seed: int = 0,
) -> SolvedMotion:
    """Optimise the body (and the held object's translation) so that the script's contacts hold,
    nothing interpenetrates, the feet stay on the ground and the motion is smooth."""
    w = weights or InteractionWeights()
    T = script.num_frames
    dt = model.dtype
    parts = body_part_vertices(model)
    ref_pose = torch.stack([model.anatomical_pose(a) for a in script.angles]).to(dt)
    yaw = torch.tensor(script.yaw, dtype=dt)
    go = torch.stack([torch.zeros_like(yaw), yaw, torch.zeros_like(yaw)], -1)
    rest = model(model.rest_params(1))
    with torch.no_grad():
        sole_y = rest.vertices[0, parts["soles"], 1].min()
    transl0 = torch.zeros(T, 3, dtype=dt)
    transl0[:, 0] = torch.tensor(script.root_xz[:, 0], dtype=dt)
    transl0[:, 2] = torch.tensor(script.root_xz[:, 1], dtype=dt)
    transl0[:, 1] = -sole_y
    pelvis_h = torch.tensor(script.pelvis_height, dtype=dt)
    has_h = ~torch.isnan(pelvis_h)
    if has_h.any():
        transl0[has_h, 1] = pelvis_h[has_h]

    samples, normals = _object_samples(obj, 3000, seed)
    R_obj = torch.tensor(script.R_obj, dtype=dt)
    t_script = torch.tensor(script.t_obj, dtype=dt)
    moving = torch.tensor(script.moving, dtype=torch.bool)

    pose = ref_pose.clone().requires_grad_(True)
    transl = transl0.clone().requires_grad_(True)
    shape_v = shape.to(dt).clone().reshape(1, -1).requires_grad_(True)
    dt_obj = torch.zeros(T, 3, dtype=dt, requires_grad=True)
    opt = torch.optim.Adam([{"params": [pose, transl, dt_obj], "lr": lr}, {"params": [shape_v], "lr": lr * 0.1}])
    contact_masks = {c.part: torch.zeros(T, dtype=torch.bool) for c in script.contacts}
    for c in script.contacts:
        contact_masks[c.part][torch.as_tensor(c.frames, dtype=torch.long)] = True

    def forward():
        p = BodyParams(go, pose, shape_v.expand(T, -1), transl, torch.ones(T, dtype=dt))
        return p, model(p), t_script + dt_obj * moving[:, None]

    losses = {}
    for it in range(iters):
        opt.zero_grad()
        p, out, t_obj = forward()
        v = out.vertices
        terms = {}
        d_all, sd_all, n_all = signed_distance(v, R_obj, t_obj, samples, normals)
        # contacts: the k closest vertices of each touching part lie on the object surface, with
        # their normals facing the surface's
        c_loss, n_loss = v.new_zeros(()), v.new_zeros(())
        vn = vertex_normals(v, model.faces) if script.contacts else None
        for part, mask in contact_masks.items():
            if not mask.any():
                continue
            ids = parts[part]
            d = d_all[mask][:, ids]
            k = min(12, len(ids))
            dk, order = d.topk(k, dim=-1, largest=False)
            c_loss = c_loss + dk.mean()
            dots = (vn[mask][:, ids] * n_all[mask][:, ids]).sum(-1)
            n_loss = n_loss + (1 + torch.gather(dots, 1, order)).mean()
        terms["contact"] = w.contact * c_loss
        terms["normal"] = w.normal * n_loss
        pen = torch.relu(-sd_all - 0.002) * (d_all < 0.15)  # 2 mm of tolerance for skin on a surface
        # ramped in: early on the limbs must be free to move past the object to reach their contacts
        ramp = min(1.0, 0.1 + 2.0 * it / iters)
        terms["penetration"] = ramp * w.penetration * 1e3 * pen.square().sum(-1).mean()
        terms["init"] = w.init * ((pose - ref_pose).square().mean() + (transl - transl0)[:, [0, 2]].square().mean()
                                  + 0.1 * (shape_v - shape.to(dt)).square().mean())  # fmt: skip
        terms["acceleration"] = w.acceleration * 100 * (acceleration(out.joints).square().sum(-1).mean()
                                                        + acceleration(t_obj).square().sum(-1).mean())  # fmt: skip
        low = v[:, parts["soles"], 1].min(dim=-1).values
        terms["ground"] = w.ground * low.square().mean()
        loss = sum(terms.values())
        loss.backward()
        opt.step()
        if model.name == "anny":
            with torch.no_grad():
                shape_v.clamp_(0, 1)
        if it == iters - 1 or it % 50 == 0:
            losses = {k: float(x.detach()) for k, x in terms.items()}
            log.debug("interaction it %d: %s", it, {k: round(x, 5) for k, x in losses.items()})
    with torch.no_grad():
        p, out, t_obj = forward()
        # the floor: shift each frame so that the lowest sole vertex touches y = 0
        low = out.vertices[:, parts["soles"], 1].min(dim=-1).values
        p = BodyParams(p.global_orient.detach(), p.body_pose.detach(), p.shape.detach(),
                       p.transl.detach() - torch.stack([torch.zeros_like(low), low, torch.zeros_like(low)], -1), p.scale.detach())  # fmt: skip
    return SolvedMotion(p, R_obj.numpy().astype(np.float64), t_obj.detach().numpy().astype(np.float64), losses)

