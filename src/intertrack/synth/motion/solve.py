"""From an interaction script to a physically plausible motion: the paper's interaction
optimisation over body pose, body shape and the held object's per-frame rotation and translation,
with contact (400), normal (6.25), interpenetration (9), initialisation (100) and acceleration (10)
terms, plus ground terms that keep the feet on the floor and the object above it.

The optimisation runs on Anny's coarse tracking mesh (fast), each vertex carrying how far the
rendered full mesh lies outside it, so that contacts and penetration hold for the rendered skin.

Smooth in time by construction: every optimised trajectory (the body's pose and placement on top of
the script's reference, the held object's correction) is a cubic B-spline with a knot every
:data:`KNOT_SPACING_S` seconds (:func:`temporal_basis`), whatever the frame rate and the frame count;
the object's correction fades in and out over :data:`ENVELOPE_RAMP_S` where it is picked up and put
down (:func:`object_envelope`), so it starts and stops with zero velocity; the floor placement and
the release of the last penetrations are smoothed over :data:`FLOOR_SMOOTH_S`. The acceleration
term penalises the mean square of the joints' and the object's accelerations and, much more
strongly, any wrist or object corner over :data:`PEAK_ACCELERATION` (:func:`excess_acceleration`),
so that a few frames of one wrist cannot peak where the contacts pull.

Distances come from :class:`~intertrack.synth.motion.sdf.ObjectSDF` (exact nearest-sample
distance, sign from a filled voxel grid), which copes with non-watertight furniture meshes.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.ops.mesh import vertex_normals
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from intertrack.ops.temporal import acceleration
from intertrack.structures.body import BodyParams
from intertrack.synth.motion.script import InteractionScript, min_jerk
from intertrack.synth.motion.sdf import ObjectSDF
from intertrack.synth.objects.canonical import ObjectInstance

__all__ = [
    "InteractionWeights",
    "SolvedMotion",
    "body_part_vertices",
    "excess_acceleration",
    "near_object",
    "object_envelope",
    "project_out",
    "release_penetration",
    "signed_distance",
    "smooth_in_time",
    "solve_interaction",
    "temporal_basis",
]

log = logging.getLogger(__name__)


KNOT_SPACING_S = 0.2
"""Seconds between the knots of the body's optimised trajectories' cubic B-splines."""
OBJECT_KNOT_SPACING_S = 0.5
"""Seconds between the knots of the held object's correction (a grip's offset changes slowly; with
the body's 0.2 s the correction wobbled by 1-2 cm/frame^2)."""
ENVELOPE_RAMP_S = 0.3
"""Seconds over which the held object's correction fades in after it leaves its rest and out before
it rests again."""
FLOOR_SMOOTH_S = 0.1
"""Standard deviation (seconds) of the Gaussian that smooths the per-frame floor placement and the
release shifts."""


def temporal_basis(num_frames: int, fps: float, spacing_s: float = KNOT_SPACING_S, dtype: torch.dtype = torch.float32) -> Tensor:
    """(T, K) uniform cubic B-spline basis at the frames: knots every ``spacing_s`` seconds (at
    least one frame), the first one knot before frame 0 and the last one after frame T - 1, so that
    the rows sum to 1 (a constant is representable) and every trajectory ``basis @ coefficients`` is
    twice continuously differentiable in time with bounded acceleration."""
    h = max(1.0, spacing_s * fps)  # frames between knots
    k = np.arange(-1, int(np.ceil((num_frames - 1) / h)) + 2)
    x = np.abs(np.arange(num_frames)[:, None] - k[None] * h) / h
    b = np.where(x < 1, 2 / 3 - x**2 + x**3 / 2, np.where(x < 2, (2 - x) ** 3 / 6, 0.0))
    return torch.tensor(b, dtype=dtype)


def smooth_in_time(x: np.ndarray, fps: float, sigma_s: float = FLOOR_SMOOTH_S) -> np.ndarray:
    """``x`` (T, ...) low-passed along time by a Gaussian of ``sigma_s`` seconds (ends held)."""
    from scipy.ndimage import gaussian_filter1d

    sigma = sigma_s * fps
    if sigma < 0.3 or len(x) < 2:
        return np.asarray(x, dtype=np.float64).copy()
    return gaussian_filter1d(np.asarray(x, dtype=np.float64), sigma, axis=0, mode="nearest")


def object_envelope(moving: np.ndarray, fps: float, ramp_s: float = ENVELOPE_RAMP_S) -> np.ndarray:
    """(T,) weight in [0, 1] of the held object's correction: 0 where it rests (not ``moving``),
    rising along a minimum-jerk profile over ``ramp_s`` seconds from the last frame it rests (and
    falling to the next), so that a correction starts and ends with zero velocity and acceleration.
    Frames beyond the window's ends count as moving."""
    moving = np.asarray(moving, bool)
    T = len(moving)
    rest = np.flatnonzero(~moving)
    if len(rest) == 0:
        return np.ones(T)
    gap = np.abs(np.arange(T)[:, None] - rest[None]).min(1)  # frames to the nearest resting frame
    return min_jerk(gap / max(ramp_s * fps, 1.0))


@dataclass
class InteractionWeights:
    """Loss weights (the paper's defaults for the first five)."""

    contact: float = 400.0
    normal: float = 6.25
    penetration: float = 9.0
    init: float = 100.0
    acceleration: float = 10.0
    peak_acceleration: float = 1e6
    """on the squared excess of each wrist's and each object corner's acceleration over
    :data:`PEAK_ACCELERATION` (the mean-square acceleration term lets a few frames of one wrist peak)."""
    ground: float = 10000.0
    object_rotation_init: float = 10.0  # how much the held object's rotation may leave the script's


@dataclass
class SolvedMotion:
    params: BodyParams  # world frame (Y up, ground y = 0)
    R_obj: np.ndarray  # (T, 3, 3)
    t_obj: np.ndarray  # (T, 3)
    losses: dict[str, float]


def excess_acceleration(x: Tensor, limit: float) -> Tensor:
    """Mean over inner frames and points of the squared excess of each point's acceleration (the
    norm of its second difference in time) over ``limit``: ``x`` (T, N, 3), ``limit`` in units per
    frame^2. Zero, with zero gradient, while every acceleration stays under the limit."""
    return torch.relu(acceleration(x).norm(dim=-1) - limit).square().mean()


def body_part_vertices(model: BodyModel) -> dict[str, Tensor]:
    """Vertex ids of the parts that touch objects, found on the rest mesh: the hands (within 7 cm
    of the middle-finger base), the buttocks and the soles (both, and each foot's)."""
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
    for side, sign in (("left", 1), ("right", -1)):  # the body's left is +X
        parts[f"{side}_sole"] = parts["soles"][sign * (v[parts["soles"], 0] - pel[0]) > 0]
    for k, ids in parts.items():
        if len(ids) == 0:
            raise RuntimeError(f"{model.name}: found no {k} vertices on the rest mesh")
    return parts


class SDFQuery(NamedTuple):
    """Which (frame, vertex) pairs a signed-distance call searched and their nearest samples."""

    frames: Tensor
    verts: Tensor
    idx: Tensor


def signed_distance(
    points: Tensor, R: Tensor, t: Tensor, sdf: ObjectSDF, *, radius: float | None = None,
    max_distance: float | None = None,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Distance and signed distance (negative inside) to an object posed by ``R`` (T, 3, 3),
    ``t`` (T, 3) for world points (T, N, 3), and the outward normal (world) of the nearest surface
    point. With ``radius``, only points within it of the object centre are searched; with
    ``max_distance``, points outside the object farther than that from its surface are not kept
    (:meth:`ObjectSDF.nearest_index`; inside points always are): the others get distance and
    signed distance ``FAR``, so a caller that looks only at distances below ``max_distance`` gets
    the same answer, faster."""
    return signed_distance_query(points, R, t, sdf, radius=radius, max_distance=max_distance)[:3]


def signed_distance_query(
    points: Tensor, R: Tensor, t: Tensor, sdf: ObjectSDF, *, radius: float | None = None,
    max_distance: float | None = None, reuse: SDFQuery | None = None,
) -> tuple[Tensor, Tensor, Tensor, SDFQuery]:  # fmt: skip
    """:func:`signed_distance`, also returning its query; with ``reuse`` (the query of an earlier
    call on nearby points), the same pairs and nearest samples are used without searching (a pair
    left out by that search's ``max_distance`` stays out)."""
    shape = points.shape[:-1]
    if reuse is None:
        mask = near_object(points, t, radius) if radius is not None else torch.ones(shape, dtype=torch.bool)
        fi, vi = torch.nonzero(mask, as_tuple=True)
    else:
        fi, vi = reuse.frames, reuse.verts
    dist = points.new_full(shape, FAR)
    sd = points.new_full(shape, FAR)
    n_world = points.new_zeros((*shape, 3))
    idx = reuse.idx if reuse is not None else torch.zeros(0, dtype=torch.long)
    if len(fi):
        local = ((points[fi, vi] - t[fi])[:, None] @ R[fi])[:, 0]  # R^T (p - t)
        if reuse is None:
            idx = sdf.nearest_index(local, max_distance)
            if max_distance is not None:
                keep = idx >= 0
                fi, vi, idx, local = fi[keep], vi[keep], idx[keep], local[keep]
        d, s, n = sdf(local, idx)
        dist = dist.index_put((fi, vi), d)
        sd = sd.index_put((fi, vi), s)
        n_world = n_world.index_put((fi, vi), (n[:, None] @ R[fi].transpose(-1, -2))[:, 0])
    return dist, sd, n_world, SDFQuery(fi, vi, idx)


FAR = 1.0  # distance reported for points not searched


def near_object(points: Tensor, t: Tensor, radius: float) -> Tensor:
    """(T, N) mask of points within ``radius`` of the object centre ``t`` (T, 3)."""
    return (points.detach() - t.detach()[:, None]).norm(dim=-1) < radius


PEAK_ACCELERATION = {"wrist": 4.5 * 0.01 * 15**2, "object": 3.5 * 0.01 * 15**2}
"""m/s^2 above which a wrist's or an object corner's acceleration is penalised by
:attr:`InteractionWeights.peak_acceleration` (4.5 and 3.5 cm/frame^2 at 15 fps: under the
bounds of :data:`~intertrack.synth.motion.quality.BOUNDS`, 6 and 4.5)."""
PEN_LINEAR = 50.0  # x penetration weight, per metre of each frame's deepest point (100 left gaps of 2.4 cm, 300 broke contacts)
FOOT_SKATE = 1.0  # x ground weight, on squared sole steps (m per frame) of planted feet (10 tried: worse)
GRASP_OFFSET = 0.02  # m: the hand joint (the middle finger's base) off its anchor, along the anchor's normal
PEN_RANGE = 0.15  # m: vertices farther than this from the object's surface have no penetration term
PEN_VERTICES = 1229  # Anny's tracking mesh, on which the penetration weight was tuned


def skin_offsets(model: BodyModel, skin_model: BodyModel, shape: Tensor, radius: float | np.ndarray = 0.02) -> Tensor:
    """(V,) how far ``skin_model``'s surface (the rendered mesh) lies outside each vertex of
    ``model`` (a coarser topology of the same body), along its normal, in the rest pose of body
    ``shape``: the largest outward offset of the fine vertices within ``radius`` (metres; one for
    all vertices or one per vertex), at least 0.
    (The nearest fine vertex's offset was tried for the touching parts: hands lost their contacts.)"""
    from scipy.spatial import cKDTree

    with torch.no_grad():
        pc = model(dataclasses.replace(model.rest_params(1), shape=shape.to(model.dtype).reshape(1, -1))).vertices[0]
        pf = skin_model(dataclasses.replace(skin_model.rest_params(1), shape=shape.to(skin_model.dtype).reshape(1, -1))).vertices[0]
        nc = vertex_normals(pc, model.faces)
    pc_, pf_, nc_ = pc.double().numpy(), pf.double().numpy(), nc.double().numpy()
    out = np.zeros(len(pc_))
    for i, nb in enumerate(cKDTree(pf_).query_ball_point(pc_, r=radius)):
        if nb:
            out[i] = max(0.0, float(((pf_[nb] - pc_[i]) @ nc_[i]).max()))
    return torch.tensor(out, dtype=model.dtype)


def _top_k(n: int) -> int:
    """How many of a part's ``n`` vertices the contact term pulls onto the surface (a palm's worth)."""
    return min(n, max(12, n // 6))


class _Problem:
    """The interaction objective: the script as tensors, the object's SDF, the weights."""

    def __init__(self, script: InteractionScript, obj: ObjectInstance, shape: Tensor, sdf: ObjectSDF,
                 w: InteractionWeights, dt: torch.dtype, ref_pose: Tensor, skin: Tensor | None, fps: float):  # fmt: skip
        T = script.num_frames
        self.skin = skin  # (V,) skin offsets of the optimised mesh's vertices, or None
        self.T, self.w, self.sdf, self.dt = T, w, sdf, dt
        self.radius = float(np.linalg.norm(obj.extents) / 2 + PEN_RANGE)
        self.ref_pose = ref_pose
        self.shape0 = shape.to(dt).reshape(1, -1)
        yaw = torch.tensor(script.yaw, dtype=dt)
        self.go = torch.stack([torch.zeros_like(yaw), yaw, torch.zeros_like(yaw)], -1)
        self.R_script = torch.tensor(script.R_obj, dtype=dt)
        self.t_script = torch.tensor(script.t_obj, dtype=dt)
        self.moving = torch.tensor(script.moving, dtype=torch.bool)
        self.envelope = torch.tensor(object_envelope(script.moving, fps), dtype=dt)
        self.xz_ref = torch.tensor(script.root_xz, dtype=dt)
        self.contact_masks = {c.part: torch.zeros(T, dtype=torch.bool) for c in script.contacts}
        for c in script.contacts:
            self.contact_masks[c.part][torch.as_tensor(c.frames, dtype=torch.long)] = True
        self.anchors = {c.part: (torch.tensor(c.anchor, dtype=dt), torch.tensor(c.normal, dtype=dt))
                        for c in script.contacts if c.anchor is not None}  # fmt: skip
        # the object's lowest points, for the term that keeps a held object above the floor
        v = np.asarray(obj.mesh.vertices)
        self.obj_low = torch.tensor(v[np.argsort(v[:, 1])[: min(len(v), 256)]], dtype=dt)
        # and its bounding box's corners, whose accelerations count a turn as much as a translation
        lo, hi = v.min(0), v.max(0)
        self.obj_corners = torch.tensor(np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), -1).reshape(-1, 3), dtype=dt)
        self._queries: dict[str, SDFQuery] = {}  # the last nearest-sample search of each term
        self.peak = {k: a / fps**2 for k, a in PEAK_ACCELERATION.items()}  # metres per frame^2

    def _sdf(self, key: str, points: Tensor, R: Tensor, t: Tensor, search: bool, **kw) -> tuple[Tensor, Tensor, Tensor]:
        reuse = None if search or key not in self._queries else self._queries[key]
        d, sd, n, self._queries[key] = signed_distance_query(points, R, t, self.sdf, reuse=reuse, **kw)
        return d, sd, n

    def object_pose(self, dt_obj: Tensor, drot: Tensor) -> tuple[Tensor, Tensor]:
        """The object's (R (T, 3, 3), t (T, 3)): the script's, corrected where it is held (the
        correction weighted by :func:`object_envelope`: none where it rests)."""
        m = self.envelope[:, None]
        return axis_angle_to_matrix(drot * m) @ self.R_script, self.t_script + dt_obj * m

    def terms(self, model: BodyModel, parts: dict[str, Tensor], p: BodyParams, dt_obj: Tensor, drot: Tensor, *,
              ramp: float, margin_free: float, margin_contact: float, search: bool = True, hover: float = 0.0) -> tuple[dict[str, Tensor], Tensor]:  # fmt: skip
        """The weighted loss terms, and the posed vertices. Free vertices must stay ``margin_free``
        off the object; touching parts may sink ``margin_contact`` in. Without ``search``, the
        nearest samples of the previous call's search are reused (the body moved little since).
        ``hover``: how much farther than its final 2 cm the grasp holds the hand off the anchor
        (the approach: hands come in along the anchor's normal instead of through the object)."""
        w = self.w
        out = model(p)
        v = out.vertices
        R_obj, t_obj = self.object_pose(dt_obj, drot)
        d_all, sd_all, _ = self._sdf("all", v, R_obj, t_obj, search, radius=self.radius)
        skin = self.skin if self.skin is not None else v.new_zeros(v.shape[1])
        sd_all = sd_all - skin  # the signed distance of the rendered skin over each vertex
        c_loss, n_loss = v.new_zeros(()), v.new_zeros(())
        plane: list[Tensor] = []
        plane_rows: list[tuple[Tensor, Tensor, Tensor]] = []
        vn = vertex_normals(v, model.faces) if self.contact_masks else None
        margin = torch.full_like(sd_all, -margin_free)
        for part, mask in self.contact_masks.items():
            if not mask.any():
                continue
            ids = parts[part]
            rows = torch.nonzero(mask)[:, 0]
            # every vertex of a touching part is searched, however far: it must be pulled in
            _, sd_c, n_c = self._sdf(part, v[mask][:, ids], R_obj[mask], t_obj[mask], search)
            dk, order = (sd_c - skin[ids]).abs().topk(_top_k(len(ids)), dim=-1, largest=False)
            c_loss = c_loss + dk.mean()
            dots = (vn[mask][:, ids] * n_c).sum(-1)
            n_loss = n_loss + (1 + torch.gather(dots, 1, order)).mean()
            if part in self.anchors:  # the grasp: the hand joint 2 cm off the anchor, along its normal
                a, n = self.anchors[part]
                Rm = R_obj[mask].transpose(-1, -2)
                target = (a + (GRASP_OFFSET + hover) * n) @ Rm + t_obj[mask]
                c_loss = c_loss + (out.joints[mask][:, model.joint_names.index(part)] - target).norm(dim=-1).mean()
                # and the whole hand on the outer side of the anchor's tangent plane: nearest-surface
                # penetration cannot free a hand that sank into a thin part (its pushes cancel)
                a_w, n_w = a @ Rm + t_obj[mask], n @ Rm
                rel = v[mask][:, ids] - a_w[:, None]
                height = (rel * n_w[:, None]).sum(-1) - skin[ids]
                # for the vertices inside the object near the anchor (where the plane is the
                # surface), the depth below the plane replaces the depth to the nearest surface
                inside = ((sd_c - skin[ids]) < -margin_contact).detach() & (rel.detach().norm(dim=-1) < 0.12)
                plane.append(torch.relu(-margin_contact - height) * inside)
                plane_rows.append((rows, ids, inside))
            margin[rows[:, None], ids[None]] = margin_contact
        terms = {"contact": w.contact * c_loss, "normal": w.normal * n_loss}
        pen = torch.relu(-sd_all - margin) * (d_all < PEN_RANGE)
        for rows, ids, inside in plane_rows:
            keep = torch.ones_like(pen, dtype=torch.bool)
            keep[rows[:, None], ids[None]] = ~inside
            pen = pen * keep
        # the sum over vertices counts per PEN_VERTICES vertices, so that a finer mesh is not
        # penalised more for the same depth
        per_vertex = PEN_VERTICES / v.shape[1]
        terms["penetration"] = ramp * w.penetration * 1e3 * (per_vertex * pen.square().sum(-1).mean() + pen.amax(-1).square().mean())
        for h in plane:
            terms["penetration"] = terms["penetration"] + ramp * w.penetration * 1e3 * (per_vertex * h.square().sum(-1).mean() + h.amax(-1).square().mean())
        # and linear in each frame's deepest point, so that the last centimetre costs more than
        # the same distance of contact gap (squares alone leave ~1 cm where contacts pull)
        deepest = pen.amax(-1).mean() + sum((h.amax(-1).mean() for h in plane), pen.new_zeros(()))
        terms["penetration"] = terms["penetration"] + ramp * w.penetration * PEN_LINEAR * deepest
        terms["init"] = w.init * ((p.body_pose - self.ref_pose).square().mean()
                                  + (p.transl[:, [0, 2]] - self.xz_ref).square().mean()
                                  + 0.1 * (p.shape[:1] - self.shape0).square().mean()) \
            + w.object_rotation_init * drot.square().sum(-1).mean()  # fmt: skip
        corners = self.obj_corners @ R_obj.transpose(-1, -2) + t_obj[:, None]
        terms["acceleration"] = w.acceleration * 100 * (acceleration(out.joints).square().sum(-1).mean()
                                                        + acceleration(corners).square().sum(-1).mean())  # fmt: skip
        wrists = out.joints[:, [model.joint_names.index(j) for j in ("left_wrist", "right_wrist")]]
        terms["acceleration"] = terms["acceleration"] + w.peak_acceleration * (
            excess_acceleration(wrists, self.peak["wrist"]) + excess_acceleration(corners, self.peak["object"]))
        low = v[:, parts["soles"], 1].min(dim=-1).values
        obj_low = ((self.obj_low @ R_obj.transpose(-1, -2))[..., 1] + t_obj[:, None, 1]).min(-1).values
        # seated, the seat carries the body: the feet only rest near the floor (a tenth of the weight)
        seated = self.contact_masks.get("buttocks")
        feet = torch.where(seated, 0.1, 1.0).to(low) if seated is not None else 1.0
        terms["ground"] = w.ground * ((feet * low.square()).mean() + torch.relu(-obj_low).square().mean())
        # planted feet do not slide: the ground-plane velocity of each foot's sole while it is down
        skate = v.new_zeros(())
        for side in ("left_sole", "right_sole"):
            sole = v[:, parts[side]]
            down = (sole[:, :, 1].detach().amin(-1) < 0.02).to(v)
            vel = (sole[1:, :, [0, 2]].mean(1) - sole[:-1, :, [0, 2]].mean(1)).square().sum(-1)
            skate = skate + (vel * down[1:] * down[:-1]).mean()
        terms["ground"] = terms["ground"] + w.ground * FOOT_SKATE * skate
        return terms, v


class _Trajectories:
    """The optimised variables as spline coefficients (``x``: pose, transl, dt_obj, drot (K, ...),
    and the shape) and the per-frame trajectories they give: the body's pose and placement on top
    of the bases ``pose0`` (T, P, 3) and ``transl0`` (T, 3), the object's correction alone."""

    def __init__(self, basis: Tensor, object_basis: Tensor, pose0: Tensor, transl0: Tensor, shape0: Tensor):
        K, Ko, dt = basis.shape[1], object_basis.shape[1], pose0.dtype
        self.basis, self.object_basis, self.pose0, self.transl0 = basis.to(dt), object_basis.to(dt), pose0, transl0
        self.x = {"pose": torch.zeros(K, *pose0.shape[1:], dtype=dt), "transl": torch.zeros(K, 3, dtype=dt),
                  "shape": shape0.clone(), "dt_obj": torch.zeros(Ko, 3, dtype=dt), "drot": torch.zeros(Ko, 3, dtype=dt)}  # fmt: skip

    def _curve(self, c: Tensor, basis: Tensor | None = None) -> Tensor:
        basis = self.basis if basis is None else basis
        return (basis @ c.reshape(len(c), -1)).reshape(-1, *c.shape[1:])

    def body(self, go: Tensor) -> BodyParams:
        T = len(self.pose0)
        return BodyParams(go, self.pose0 + self._curve(self.x["pose"]), self.x["shape"].expand(T, -1),
                          self.transl0 + self._curve(self.x["transl"]), torch.ones(T, dtype=self.pose0.dtype))  # fmt: skip

    def object(self) -> tuple[Tensor, Tensor]:
        return self._curve(self.x["dt_obj"], self.object_basis), self._curve(self.x["drot"], self.object_basis)


def _adam(problem: _Problem, model: BodyModel, traj: _Trajectories, iters: int, lr: float, *,
          margin_free: float, margin_contact: float, search_every: int = 4) -> dict[str, float]:  # fmt: skip
    """Adam on the spline coefficients of ``traj`` (updated in place) against ``problem``'s
    objective posed on ``model``; returns the final terms. The object's nearest surface samples
    are searched every ``search_every`` steps."""
    parts = body_part_vertices(model)
    x = traj.x
    for v in x.values():
        v.requires_grad_(True)
    opt = torch.optim.Adam([{"params": [x["pose"], x["transl"], x["dt_obj"], x["drot"]], "lr": lr},
                            {"params": [x["shape"]], "lr": lr * 0.1}])  # fmt: skip
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1.0 - 0.9 * i / max(iters, 1))  # decay to 10%
    losses: dict[str, float] = {}
    for it in range(iters):
        p = traj.body(problem.go)
        dt_obj, drot = traj.object()
        opt.zero_grad()
        # penetration ramps in (x0.1 -> x1 over the first half): the limbs must first move past the
        # object to their contacts; meanwhile the grasp holds the hands 8 cm -> 0 farther off the
        # anchor, so that they come in along its normal. (A final x5 phase was tried: it breaks contacts.)
        ramp = min(1.0, 0.1 + 2.0 * it / iters)
        hover = 0.08 * max(0.0, 1.0 - it / (0.4 * iters))
        terms, _ = problem.terms(model, parts, p, dt_obj, drot, ramp=ramp, margin_free=margin_free,
                                 margin_contact=margin_contact, search=it % search_every == 0, hover=hover)  # fmt: skip
        sum(terms.values()).backward()
        opt.step()
        sched.step()
        if model.shape_bounds is not None:
            with torch.no_grad():
                x["shape"].clamp_(*model.shape_bounds)
        if it == iters - 1 or it % 50 == 0:
            losses = {k: float(v.detach()) for k, v in terms.items()}
            log.debug("interaction %s it %d: %s", model.topology, it, {k: round(v, 5) for k, v in losses.items()})
    for v in x.values():
        v.requires_grad_(False)
    return losses


def solve_interaction(
    model: BodyModel,
    script: InteractionScript,
    obj: ObjectInstance,
    shape: Tensor,
    *,
    skin_model: BodyModel | None = None,
    weights: InteractionWeights | None = None,
    iters: int = 150,
    lr: float = 0.02,
    skin_margin: float = 0.008,
    sdf: ObjectSDF | None = None,
    pose_layer: Tensor | None = None,
    seed: int = 0,
    fps: float = 15.0,
) -> SolvedMotion:
    """Optimise the body (and the held object's rotation and translation) so that the script's
    contacts hold, nothing interpenetrates, the feet stay on the ground and the motion is smooth:
    ``iters`` Adam steps on ``model`` (Anny's coarse tracking mesh: fast), over the coefficients of
    cubic B-splines in time (:func:`temporal_basis` at ``fps``, the script's frame rate): the body's
    pose and placement correct the script's reference, the object's correction fades in and out
    where it is picked up and put down (:func:`object_envelope`).

    ``skin_model``: the finer topology of the same body that is rendered (Anny's full mesh lies up
    to 2 cm outside the tracking mesh, most at the fingers): with it, every coarse vertex carries
    its :func:`skin_offsets` and the terms hold for the rendered skin (free vertices 3 mm off the
    object, touching parts at most 2 mm in); without it, free vertices keep ``skin_margin`` off.
    (A second stage on the full mesh was tried instead: its penetration gradients pushed the hands
    off their contacts, or, for hands inside thin parts, cancelled out.) ``sdf``: the object's
    signed distance (built here with ``seed`` if not given). ``pose_layer`` (T, P, 3, 3): local
    rotations composed onto the script's reference pose (the mocap layer, :func:`~intertrack.synth.
    motion.mocap.mocap_layer`).

    The reference placement stands the reference pose on the floor frame by frame, smoothed over
    :data:`FLOOR_SMOOTH_S` (the lowest sole vertex jumps between heel, toes and feet); so is the
    final placement (the soles within a few millimetres of the floor)."""
    if skin_model is not None and (skin_model.name != model.name or skin_model.shape_names != model.shape_names):
        raise ValueError("skin_model must be the same body model as model (another topology)")
    w = weights or InteractionWeights()
    T = script.num_frames
    dt = model.dtype
    parts = body_part_vertices(model)
    if sdf is None:
        sdf = ObjectSDF(obj.mesh, num_samples=20_000, seed=seed)
    ref_pose = torch.stack([model.anatomical_pose(a) for a in script.angles]).to(dt)
    if pose_layer is not None:
        if pose_layer.shape != (T, model.num_pose_joints, 3, 3):
            raise ValueError(f"pose_layer must be ({T}, {model.num_pose_joints}, 3, 3), got {tuple(pose_layer.shape)}")
        ref_pose = matrix_to_axis_angle(pose_layer.to(dt) @ axis_angle_to_matrix(ref_pose))
    yaw = torch.tensor(script.yaw, dtype=dt)
    go = torch.stack([torch.zeros_like(yaw), yaw, torch.zeros_like(yaw)], -1)
    transl0 = torch.zeros(T, 3, dtype=dt)
    transl0[:, 0] = torch.tensor(script.root_xz[:, 0], dtype=dt)
    transl0[:, 2] = torch.tensor(script.root_xz[:, 1], dtype=dt)
    with torch.no_grad():  # the reference pose standing on the floor, or at the scripted seat height
        ref = model(BodyParams(go, ref_pose, shape.to(dt).reshape(1, -1).expand(T, -1), transl0, torch.ones(T, dtype=dt)))
        height = -ref.vertices[:, parts["soles"], 1].min(dim=-1).values.double().numpy()
    pelvis_h = np.asarray(script.pelvis_height, dtype=np.float64)
    has_h = ~np.isnan(pelvis_h)
    height[has_h] = pelvis_h[has_h]
    transl0[:, 1] = torch.tensor(smooth_in_time(height, fps), dtype=dt)
    skin = None
    if skin_model is not None:
        # the buttocks take 3.5 cm neighbourhoods, which reach the fine vertices between their
        # sparse coarse ones (wider ones elsewhere were tried: they count the fingers over the palm)
        radius = np.full(model.num_vertices, 0.02)
        radius[parts["buttocks"].numpy()] = 0.035
        skin = skin_offsets(model, skin_model, shape, radius=radius)
    problem = _Problem(script, obj, shape, sdf, w, dt, ref_pose, skin, fps)
    traj = _Trajectories(temporal_basis(T, fps, dtype=dt), temporal_basis(T, fps, OBJECT_KNOT_SPACING_S, dtype=dt),
                         ref_pose, transl0, problem.shape0)  # fmt: skip
    losses = _adam(problem, model, traj, iters, lr, margin_free=skin_margin if skin is None else 0.003,
                   margin_contact=0.002)  # fmt: skip
    final = skin_model or model
    with torch.no_grad():
        R_obj, t_obj = problem.object_pose(*traj.object())
        p = traj.body(problem.go)
        low = final(p).vertices[:, body_part_vertices(final)["soles"], 1].min(dim=-1).values
        # the floor: shift the body so that the lowest sole vertex touches y = 0 (smoothed in time),
        # except where the person sits (a shift would push them into the seat; the ground term keeps
        # the feet near it)
        if "buttocks" in problem.contact_masks:
            low = torch.where(problem.contact_masks["buttocks"], low.clamp(max=0.0), low)
        low = torch.tensor(smooth_in_time(low.double().numpy(), fps), dtype=dt)
        p.transl = p.transl - torch.stack([torch.zeros_like(low), low, torch.zeros_like(low)], -1)
    return SolvedMotion(p, R_obj.numpy().astype(np.float64), t_obj.numpy().astype(np.float64), losses)


def release_penetration(vertices: np.ndarray, R_obj: np.ndarray, t_obj: np.ndarray, sdf: ObjectSDF, moving: np.ndarray,
                        object_vertices: np.ndarray, *, tolerance: float = 0.004, max_shift: float = 0.03,
                        rounds: int = 4, contact_range: float | None = 0.05, fps: float = 15.0) -> tuple[np.ndarray, Tensor]:  # fmt: skip
    """The held object's translations (T, 3) moved off the rendered body where it still sinks in
    after the optimisation (fingers and wrists round handles and box sides, which the coarse mesh's
    sparse vertices straddle): where the object is ``moving`` (held or pushed), it steps away from
    the vertices of ``vertices`` (T, V, 3, the full mesh) more than ``tolerance`` inside it, along
    their depth-weighted mean outward normal, by the deepest depth (each frame at most ``max_shift``
    in all); frames whose penetrations push opposite ways (a box squeezed between two hands) do not
    push, an object standing on the floor moves within the floor plane.

    The shifts are smooth in time (at ``fps``): each round's steps are spread to the frames within
    :data:`FLOOR_SMOOTH_S` (each takes its neighbourhood's largest), Gaussian-smoothed over that
    time and weighted by :func:`object_envelope` (none where the object rests, fading in and out
    with zero velocity); where a round would make a frame's deepest point deeper (a toolbox pushed
    off the hand must not swing into the leg), the round's change fades out smoothly around it.
    ``object_vertices``: the object's canonical vertices (its size and lowest point). World frame,
    Y up, floor at y = 0. Also returns the distance (T, V) of ``vertices`` to the object at those
    translations (:func:`signed_distance`'s first output; ``FAR`` for the vertices outside the object
    farther than ``contact_range`` from it; None: every vertex within the object's diagonal of its
    centre), so that the caller's contacts need no query of their own. The result does not depend
    on ``contact_range``: only the vertices inside the object (always searched) move it."""
    T = len(t_obj)
    shift = np.zeros((T, 3))
    Rt = torch.tensor(R_obj, dtype=torch.float32)
    v = torch.tensor(vertices, dtype=torch.float32)
    ov = np.asarray(object_vertices, float)  # canonical
    radius = float(np.linalg.norm(np.ptp(ov, 0)))
    floor_y = np.einsum("nj,tij->tni", ov, R_obj)[..., 1].min(1)  # (T,) lowest point above t_y
    env = object_envelope(moving, fps)
    half = max(1, round(FLOOR_SMOOTH_S * fps))  # frames each step spreads to

    def penetration(sh: np.ndarray) -> tuple[np.ndarray, Tensor, Tensor]:
        # only the vertices inside (always searched) and those near the surface matter here
        d, sd, n = signed_distance(v, Rt, torch.tensor(t_obj + sh, dtype=torch.float32), sdf, radius=radius,
                                   max_distance=contact_range)  # fmt: skip
        return (-sd - tolerance).clamp_min(0).numpy(), n, d  # (T, V) depth beyond the tolerance, normals, distance

    def spread(x: np.ndarray) -> np.ndarray:  # each frame takes the largest of its neighbourhood, then a Gaussian
        norm = np.linalg.norm(x, axis=1) if x.ndim == 2 else x
        pick = [lo + int(np.argmax(norm[lo : f + half + 1])) for f in range(T) for lo in [max(0, f - half)]]
        return smooth_in_time(x[pick], fps)

    depth, n, dist = penetration(shift)
    for _ in range(rounds):
        step = np.zeros((T, 3))
        for f in np.nonzero((env > 0) & (depth.max(1) > 0))[0]:
            w = depth[f]
            u = (w[:, None] * n[f].numpy()).sum(0) / w.sum()
            if np.linalg.norm(u) < 0.5:  # opposite pushes cancel: moving would not free both sides
                continue
            u = u / np.linalg.norm(u)
            if floor_y[f] + t_obj[f, 1] + shift[f, 1] < 0.01:  # standing on the floor: no push downwards
                u[1] = 0.0
                if np.linalg.norm(u) < 1e-3:
                    continue
            step[f] = -u * (w.max() + 0.002)  # the object moves away from the body
        if not step.any():
            break
        new = shift + spread(step) * env[:, None]
        norm = np.linalg.norm(new, axis=1, keepdims=True)
        new = new * np.minimum(1.0, max_shift / np.maximum(norm, 1e-12))
        new_depth, new_n, new_d = penetration(new)
        worse = new_depth.max(1) > depth.max(1) + 1e-4
        if worse.any():  # fade the round's change out around the frames it made deeper
            keep = 1.0 - np.clip(spread(worse.astype(np.float64)) * 2.0, 0.0, 1.0)
            keep[worse] = 0.0
            new = shift + keep[:, None] * (new - shift)
            new_depth, new_n, new_d = penetration(new)
        shift, depth, n, dist = new, new_depth, new_n, new_d
    return t_obj + shift, dist


def project_out(vertices: np.ndarray, R_obj: np.ndarray, t_obj: np.ndarray, sdf: ObjectSDF, *, tolerance: float = 0.003,
                rounds: int = 3, contact_range: float = 0.05, fps: float = 15.0) -> tuple[np.ndarray, Tensor]:  # fmt: skip
    """The body's vertices (T, V, 3, world) pushed out of the object posed by ``R_obj``, ``t_obj``
    where they still lie more than ``tolerance`` inside it after the optimisation and the release
    (fingers pressed into a carried box's sides, thighs into a seat): each such vertex moves along
    the direction to its nearest surface point by its depth beyond ``tolerance``; the depths
    are smooth in time (at ``fps``: each frame takes the largest of the frames within
    :data:`FLOOR_SMOOTH_S`, Gaussian-smoothed over that time), so that a vertex pressed in over a
    few frames comes out and goes back in without a jump. ``rounds`` passes (a push can leave a
    vertex inside a neighbouring part of the object). Also returns the distance (T, V) of the
    result to the object (``FAR`` for vertices outside it farther than ``contact_range``), as
    :func:`release_penetration` does."""
    from scipy.ndimage import maximum_filter1d

    v = np.asarray(vertices, dtype=np.float64).copy()
    R, t = np.asarray(R_obj, dtype=np.float64), np.asarray(t_obj, dtype=np.float64)
    samples = sdf.samples.double().numpy()
    radius = float(np.linalg.norm(np.ptp(samples, 0)))
    half = max(1, round(FLOOR_SMOOTH_S * fps))
    for _ in range(rounds):
        near = near_object(torch.tensor(v), torch.tensor(t), radius).numpy()
        fi, vi = np.nonzero(near)
        local = np.einsum("nj,nji->ni", v[fi, vi] - t[fi], R[fi])  # R^T (p - t)
        idx = sdf.nearest_index(torch.tensor(local, dtype=torch.float32), contact_range)
        keep = idx.numpy() >= 0
        fi, vi, local, idx = fi[keep], vi[keep], local[keep], idx[keep]
        _, sd, _ = sdf(torch.tensor(local, dtype=torch.float32), idx)
        depth = np.zeros(v.shape[:2])
        depth[fi, vi] = np.maximum(0.0, -sd.double().numpy() - tolerance)
        if not depth.any():
            break
        # towards the nearest surface point (out, whatever way its normal faces), 2 mm beyond the
        # tolerance, so that the next round does not find the same vertices at its edge
        out = np.zeros((*v.shape[:2], 3))
        u = samples[idx.numpy()] - local
        out[fi, vi] = np.einsum("nij,nj->ni", R[fi], u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9))
        step = np.where(depth > 0, depth + 0.002, 0.0)
        push = np.maximum(smooth_in_time(maximum_filter1d(step, 2 * half + 1, axis=0), fps), step)
        v += push[..., None] * out
    d, _, _ = signed_distance(torch.tensor(v, dtype=torch.float32), torch.tensor(R, dtype=torch.float32),
                              torch.tensor(t, dtype=torch.float32), sdf, radius=radius, max_distance=contact_range)  # fmt: skip
    return v, d
