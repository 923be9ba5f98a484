"""The body from image evidence: MediaPipe Pose's landmarks as the main cue of the human stage.

Per-frame clouds leave a body's pose and heading open where they are poor; the image fixes them.
MediaPipe Pose gives, per frame, 33 landmarks in pixels with a visibility, and the same landmarks
in metres about the hip centre ("world" landmarks, from the GHUM body fit inside the network; their
scale is an average person's). :mod:`intertrack.body.landmarks` maps them onto the body model.
Three uses here:

1. :func:`landmark_evidence`: the per-frame targets, ``uv`` (T, L, 2) pixels with a confidence
   ``conf`` (T, L) (MediaPipe's visibility, 0 below ``min_visibility`` and in frames without a
   detection), the world landmarks turned into the camera by the PnP rotation of
   ``pose/mediapipe.npz`` (``world_cam``, hip-centred), and the person's size in pixels (the
   landmarks' extent, which normalises the reprojection residuals).
2. :func:`init_from_landmarks`: each detected frame's body starts from a fit of its pose and
   orientation to ``world_cam`` (orientation first by Kabsch on the torso, then pose by Adam with
   the pose prior), placed on the ray of the 2-D hip centre at a depth given per frame (the cloud's,
   a known height's or PnP's), then refined against the 2-D landmarks. Frames without a reliable
   detection keep the fallback (the CorrAE fit).
3. :func:`reprojection_loss` and :func:`pose3d_loss`: the confidence-weighted robust 2-D term
   (Geman-McClure, as SMPLify) and the 3-D shape-of-the-skeleton term of the temporal and joint
   optimisations (:class:`~intertrack.human.optimize.HumanLosses`).

The landmarks fix where the body is in the image and how it is posed; how far away it is comes
from the depth source (``depth``) the stage names in its log.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.body.landmarks import LandmarkMap
from intertrack.human.prior import GaussianPosePrior
from intertrack.ops.align import similarity_align
from intertrack.ops.rotations import matrix_to_axis_angle
from intertrack.structures.body import BodyParams

__all__ = [
    "LandmarkEvidence",
    "gmof",
    "init_from_landmarks",
    "landmark_evidence",
    "limb_pairs",
    "pose3d_loss",
    "project",
    "reprojection_loss",
    "reprojection_per_frame",
    "sequence_landmarks",
]  # fmt: skip

log = logging.getLogger(__name__)

TORSO = ("left_hip", "right_hip", "left_shoulder", "right_shoulder")
"""Body points whose world landmarks set a frame's orientation (:func:`init_from_landmarks`)."""


@dataclass
class LandmarkEvidence:
    """Per-frame landmark targets of a sequence in the order of a :class:`LandmarkMap`: ``uv`` (T, L, 2)
    pixels, ``conf`` (T, L) in [0, 1] (0: not used), ``world_cam`` (T, L, 3) metres about the hip
    centre in camera axes (NaN where PnP failed), ``size_px`` (T,) the person's extent in pixels,
    ``reliable`` (T,) frames whose torso was seen, ``t_hips_cam`` (T, 3) PnP's hip centre (metres
    at the world landmarks' average-person scale; NaN where it failed)."""

    uv: np.ndarray
    conf: np.ndarray
    world_cam: np.ndarray
    size_px: np.ndarray
    reliable: np.ndarray
    t_hips_cam: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    def torch(self, dtype: torch.dtype = torch.float64) -> dict[str, Tensor]:
        """``uv``, ``conf``, ``size_px`` and ``world_cam`` (NaN as 0, with their confidence 0) as tensors."""
        ok = np.isfinite(self.world_cam).all(-1)
        return {"uv": torch.as_tensor(self.uv, dtype=dtype), "conf": torch.as_tensor(self.conf, dtype=dtype),
                "size_px": torch.as_tensor(self.size_px, dtype=dtype),
                "world_cam": torch.as_tensor(np.where(ok[..., None], self.world_cam, 0.0), dtype=dtype),
                "conf3d": torch.as_tensor(np.where(ok, self.conf, 0.0), dtype=dtype)}  # fmt: skip


def landmark_evidence(landmarks: dict[str, np.ndarray], lmap: LandmarkMap, *, min_visibility: float = 0.5,
                      human_masks: np.ndarray | None = None, mask_margin: float = 0.03) -> LandmarkEvidence:  # fmt: skip
    """:class:`LandmarkEvidence` from MediaPipe's arrays (``image`` (T, 33, 4) [u, v, z, visibility]
    pixels, ``world`` (T, 33, 4), ``found`` (T,), ``R_world_to_cam`` (T, 3, 3), ``t_hips_cam`` (T, 3),
    as in ``pose/mediapipe.npz``) through ``lmap``. A landmark counts with its visibility where that is
    at least ``min_visibility``; a frame is reliable where both hips and both shoulders count. With
    ``human_masks`` (T, H, W), a landmark farther than ``mask_margin`` x the person's extent outside
    its frame's person mask does not count: MediaPipe guesses the joints an object hides and reports
    them visible (the legs of a person behind a table land on the table's legs), and the mask says
    exactly where the person is seen; the frame's reliability (which starts its body from the
    landmarks) is decided before, as a hidden hip still orients the torso well enough."""
    found = np.asarray(landmarks["found"], bool)
    img = lmap.observe(np.asarray(landmarks["image"], np.float64))  # (T, L, 4)
    world = lmap.observe(np.asarray(landmarks["world"], np.float64))
    vis = np.nan_to_num(img[..., 3], nan=0.0)
    conf = np.where(found[:, None] & (vis >= min_visibility) & np.isfinite(img[..., :2]).all(-1), vis, 0.0)
    R = np.asarray(landmarks["R_world_to_cam"], np.float64)
    hips = [lmap.names.index(n) for n in ("left_hip", "right_hip")]
    w = world[..., :3] - world[:, hips, :3].mean(1, keepdims=True)
    world_cam = np.einsum("tij,tlj->tli", R, w)  # NaN rows where PnP failed
    uv = np.nan_to_num(img[..., :2])
    size = np.zeros(len(uv))
    for t in range(len(uv)):
        sel = conf[t] > 0
        if sel.sum() >= 2:
            size[t] = np.linalg.norm(np.ptp(uv[t, sel], axis=0))
    torso = [lmap.names.index(n) for n in TORSO]
    reliable = found & (conf[:, torso] > 0).all(1) & np.isfinite(world_cam[:, torso]).all((1, 2)) & (size > 1)
    size = np.where(size > 1, size, max(float(np.median(size[size > 1])) if (size > 1).any() else 100.0, 1.0))
    if human_masks is not None:  # after `reliable`: a hidden torso landmark is a fair guess for the orientation
        conf = conf * _inside_masks(uv, human_masks, mask_margin * size)
    return LandmarkEvidence(uv, conf, world_cam, size, reliable, np.asarray(landmarks["t_hips_cam"], np.float64))


def _inside_masks(uv: np.ndarray, masks: np.ndarray, margin_px: np.ndarray) -> np.ndarray:
    """(T, L) 1 where pixel ``uv`` (T, L, 2) lies within ``margin_px`` (T,) of its frame's mask (T, H, W), else 0."""
    from scipy import ndimage

    masks = np.asarray(masks, bool)
    if len(masks) != len(uv):
        raise ValueError(f"landmarks have {len(uv)} frames, the person masks {len(masks)}")
    t, h, w = masks.shape
    out = np.zeros(uv.shape[:2])
    for i in range(t):
        if not masks[i].any():
            continue
        dist = ndimage.distance_transform_edt(~masks[i])
        x = np.clip(np.round(uv[i, :, 0]).astype(int), 0, w - 1)
        y = np.clip(np.round(uv[i, :, 1]).astype(int), 0, h - 1)
        inside = (uv[i, :, 0] >= 0) & (uv[i, :, 0] < w) & (uv[i, :, 1] >= 0) & (uv[i, :, 1] < h)
        out[i] = inside & (dist[y, x] <= max(float(margin_px[i]), 1.0))
    return out


def gmof(x: Tensor, sigma: float) -> Tensor:
    """Geman-McClure robust penalty ``sigma^2 x^2 / (sigma^2 + x^2)`` of residual norms ``x``
    (quadratic near 0, bounded by ``sigma^2``), as in SMPLify."""
    x2 = x * x
    return sigma * sigma * x2 / (sigma * sigma + x2)


def project(points: Tensor, K: Tensor) -> Tensor:
    """Pixels (..., 2) of camera-space ``points`` (..., 3) through intrinsics ``K`` (3, 3) (depth
    clamped at 1 mm: points behind the camera get a large, finite residual)."""
    z = points[..., 2:3].clamp_min(1e-3)
    return (points[..., :2] / z) * torch.stack([K[0, 0], K[1, 1]]) + torch.stack([K[0, 2], K[1, 2]])


def reprojection_per_frame(points: Tensor, K: Tensor, uv: Tensor, conf: Tensor, size_px: Tensor, sigma: float,
                           pairs: Tensor | None = None) -> Tensor:  # fmt: skip
    """Per frame (T,) the confidence-weighted Geman-McClure reprojection error of body points
    ``points`` (T, L, 3) (camera space) against landmarks ``uv`` (T, L, 2) with confidences ``conf``
    (T, L): ``sum_l conf * gmof(|proj - uv| / size_px, sigma) / sum_l conf``, residuals as a fraction
    of the person's extent ``size_px`` (T,) so that the term reads the same at any resolution; 0 in
    frames without confidence. ``pairs`` (P, 2): rows (left, right) whose two landmarks may have been
    swapped (2-D pose models confuse a limb's sides, most often on a small or occluded person): each
    such pair costs the lower of its two assignments, so that a swapped pair does not twist the body."""
    px = project(points, K)
    r = torch.linalg.norm(px - uv, dim=-1) / size_px[:, None]
    cost = conf * gmof(r, sigma)
    wsum = conf.sum(-1)
    if pairs is None or len(pairs) == 0:
        return cost.sum(-1) / wsum.clamp_min(1e-12)
    a, b = pairs[:, 0], pairs[:, 1]
    free = torch.zeros(points.shape[1], dtype=torch.bool, device=points.device)
    free[a] = free[b] = True
    pa, pb = px[:, a], px[:, b]
    sa = conf[:, b] * gmof(torch.linalg.norm(pa - uv[:, b], dim=-1) / size_px[:, None], sigma)  # a's point on b's landmark
    sb = conf[:, a] * gmof(torch.linalg.norm(pb - uv[:, a], dim=-1) / size_px[:, None], sigma)
    pair = torch.minimum(cost[:, a] + cost[:, b], sa + sb)
    return (cost[:, ~free].sum(-1) + pair.sum(-1)) / wsum.clamp_min(1e-12)


def reprojection_loss(points: Tensor, K: Tensor, uv: Tensor, conf: Tensor, size_px: Tensor, sigma: float,
                      pairs: Tensor | None = None) -> Tensor:  # fmt: skip
    """:func:`reprojection_per_frame` averaged over the frames with any confidence; 0 when none has."""
    ok = conf.sum(-1) > 0
    if not ok.any():
        return points.new_zeros(())
    return reprojection_per_frame(points, K, uv, conf, size_px, sigma, pairs)[ok].mean()


SWAPPABLE = ("elbow", "wrist", "hand", "knee", "ankle", "heel", "toes")
"""The limbs whose left and right landmarks the reprojection term lets swap (:func:`limb_pairs`); the
torso's (shoulders, hips) and the face's stay as labelled: they fix the heading."""


def limb_pairs(lmap: LandmarkMap) -> Tensor:
    """(P, 2) rows of ``lmap`` (left, right) of the :data:`SWAPPABLE` limbs it has."""
    rows = [(lmap.names.index(f"left_{n}"), lmap.names.index(f"right_{n}")) for n in SWAPPABLE
            if f"left_{n}" in lmap.names and f"right_{n}" in lmap.names]  # fmt: skip
    return torch.tensor(rows, dtype=torch.long).reshape(-1, 2)


def pose3d_loss(points: Tensor, world_cam: Tensor, conf: Tensor, hips: tuple[int, int]) -> Tensor:
    """How far the body's skeleton is from the world landmarks' shape: per frame the confidence-weighted
    mean squared distance (m^2) between the body points ``points`` (T, L, 3) and ``world_cam`` (T, L, 3),
    both about their hip centre (rows ``hips``), the landmarks scaled to the body's torso size
    (MediaPipe's metric scale is an average person's); averaged over frames with any confidence."""
    wsum = conf.sum(-1)
    ok = wsum > 0
    if not ok.any():
        return points.new_zeros(())
    a = points - points[:, list(hips)].mean(1, keepdim=True)
    b = world_cam - world_cam[:, list(hips)].mean(1, keepdim=True)
    with torch.no_grad():  # the landmarks' scale to the body's, per frame (least squares)
        s = (conf * (a * b).sum(-1)).sum(-1) / (conf * (b * b).sum(-1)).sum(-1).clamp_min(1e-12)
        s = torch.where(s > 0, s, torch.ones_like(s))
    d2 = (a - s[:, None, None] * b).pow(2).sum(-1)
    return ((conf * d2).sum(-1)[ok] / wsum[ok]).mean()


def init_from_landmarks(body: BodyModel, lmap: LandmarkMap, ev: LandmarkEvidence, K: np.ndarray, shape: Tensor,
                        depth: np.ndarray, fallback: BodyParams, prior: GaussianPosePrior, *, steps: int = 150, lr: float = 0.03,
                        prior_weight: float = 1e-3, sigma: float = 0.1) -> tuple[BodyParams, dict]:  # fmt: skip
    """Per-frame bodies from the landmarks (see the module docstring), through intrinsics ``K``. ``shape`` (S,) the sequence's
    body shape; ``depth`` (T,) the camera-space depth (m) of each frame's body centre (its vertices'
    mean); ``fallback`` (T) the params of frames without a reliable detection. Returns the params
    and a log (frames initialised from the landmarks, their median final 2-D residual in pixels)."""
    t = len(ev)
    if fallback.batch_size != t or len(depth) != t:
        raise ValueError(f"init_from_landmarks: {t} frames of landmarks, {fallback.batch_size} fallback, {len(depth)} depths")
    sel = np.flatnonzero(ev.reliable)
    logd = {"landmark_frames": len(sel), "frames": t}
    if len(sel) == 0:
        return fallback, logd
    dt = body.dtype
    ev_t = {k: v[torch.as_tensor(sel)] for k, v in ev.torch(dt).items()}
    hips = (lmap.names.index("left_hip"), lmap.names.index("right_hip"))
    torso = [lmap.names.index(n) for n in TORSO]
    n = len(sel)
    p = body.rest_params(n)
    p.shape = shape.to(dt).expand(n, -1).clone()
    with torch.no_grad():
        rest = body(p)
        pts0 = lmap.body_points(rest.vertices, rest.joints).double().numpy()
    R = similarity_align(torch.as_tensor(pts0[:, torso]), torch.as_tensor(ev.world_cam[sel][:, torso]), with_scale=False).R
    p.global_orient = matrix_to_axis_angle(R.to(dt))
    go = p.global_orient.clone().requires_grad_(True)
    pose = p.body_pose.clone().requires_grad_(True)
    opt = torch.optim.Adam([go, pose], lr=lr)
    for _ in range(steps):  # pose and orientation from the world landmarks' shape
        out = body(BodyParams(go, pose, p.shape, p.transl, p.scale))
        pts = lmap.body_points(out.vertices, out.joints)
        loss = pose3d_loss(pts, ev_t["world_cam"], ev_t["conf3d"], hips) * n + prior_weight * prior(pose).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return _place(body, lmap, ev_t, sel, BodyParams(go.detach(), pose.detach(), p.shape, p.transl, p.scale), K, depth,
                  fallback, prior, hips=hips, steps=steps, lr=lr, prior_weight=prior_weight, sigma=sigma, logd=logd)


def _place(body: BodyModel, lmap: LandmarkMap, ev_t: dict[str, Tensor], sel: np.ndarray, p: BodyParams, K: np.ndarray,
           depth: np.ndarray, fallback: BodyParams, prior: GaussianPosePrior, *, hips: tuple[int, int], steps: int,
           lr: float, prior_weight: float, sigma: float, logd: dict) -> tuple[BodyParams, dict]:  # fmt: skip
    """The posed bodies ``p`` (the frames ``sel``) put on the ray of their 2-D hip centre at ``depth``,
    then refined against the 2-D landmarks (holding the world landmarks' shape and the depth);
    the other frames from ``fallback``."""
    dt = body.dtype
    Kt = torch.as_tensor(np.asarray(K, np.float64), dtype=dt)
    z = torch.as_tensor(np.asarray(depth, np.float64)[sel], dtype=dt)
    with torch.no_grad():
        out = body(p)
        pts = lmap.body_points(out.vertices, out.joints)
        h = pts[:, list(hips)].mean(1)
        off = out.vertices.mean(1) - h  # body centre from the hip centre
        u = ev_t["uv"][:, list(hips)].mean(1)
        ray = torch.cat([(u - Kt[:2, 2]) / torch.stack([Kt[0, 0], Kt[1, 1]]), torch.ones_like(u[:, :1])], -1)
        lam = (z - off[:, 2]) / ray[:, 2]
        transl = lam[:, None] * ray - h
    go, pose = p.global_orient.clone().requires_grad_(True), p.body_pose.clone().requires_grad_(True)
    tr = transl.clone().requires_grad_(True)
    opt = torch.optim.Adam([go, pose, tr], lr=lr / 3)
    n, pairs = len(sel), limb_pairs(lmap)
    for _ in range(steps):  # the image fixes placement and pose; the depth and the 3-D shape stay held
        out = body(BodyParams(go, pose, p.shape, tr, p.scale))
        pts = lmap.body_points(out.vertices, out.joints)
        loss = (100.0 * reprojection_loss(pts, Kt, ev_t["uv"], ev_t["conf"], ev_t["size_px"], sigma, pairs)
                + 10.0 * pose3d_loss(pts, ev_t["world_cam"], ev_t["conf3d"], hips)
                + 10.0 * (out.vertices[..., 2].mean(1) - z).pow(2).mean()) * n + prior_weight * prior(pose).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = body(BodyParams(go, pose, p.shape, tr, p.scale))
        pts = lmap.body_points(out.vertices, out.joints)
        r = torch.linalg.norm(project(pts, Kt) - ev_t["uv"], dim=-1)
        c = ev_t["conf"] > 0
        logd["init_reprojection_px"] = float(r[c].median()) if c.any() else None
    res = fallback.to(dtype=dt)
    idx = torch.as_tensor(sel)
    go_all, pose_all, tr_all = res.global_orient.clone(), res.body_pose.clone(), res.transl.clone()
    go_all[idx], pose_all[idx], tr_all[idx] = go.detach(), pose.detach(), tr.detach()
    shape_all = p.shape[:1].expand(res.batch_size, -1).clone()
    scale_all = res.scale.clone()
    scale_all[idx] = p.scale
    return BodyParams(go_all, pose_all, shape_all, tr_all, scale_all), logd


def sequence_landmarks(seq, *, progress: bool = True) -> dict[str, np.ndarray]:
    """MediaPipe's landmarks of every frame of ``seq``: its ``pose/mediapipe.npz`` (``intertrack
    prepare`` writes one) or MediaPipe Pose run on its frames now (the tool environment; ``intertrack
    prepare --setup`` makes it). Keys as in that file: ``image``, ``world`` (T, 33, 4), ``found``
    (T,), ``R_world_to_cam`` (T, 3, 3), ``t_hips_cam`` (T, 3). MediaPipe sees the whole frame
    (person crops made its landmarks worse on two test sequences: 3.9 -> 4.5 and 15.9 -> 17.0 px).
    Runs of frames where it found no one are run again backwards from the frame after them
    (:func:`~intertrack.body.mediapipe_pose.missing_runs`), as ``intertrack prepare`` does."""
    from tqdm import tqdm

    from intertrack.body.mediapipe_pose import (
        PoseWorker,
        found_backwards,
        landmarks_to_pixels,
        missing_runs,
        pnp_hips,
    )

    path = seq.root / "pose" / "mediapipe.npz"
    if path.is_file():
        with np.load(path) as d:
            return {k: d[k] for k in ("image", "world", "found", "R_world_to_cam", "t_hips_cam")}
    t, (w, h), K = len(seq), (seq.meta.width, seq.meta.height), seq.camera.K
    out = {"image": np.full((t, 33, 4), np.nan, np.float32), "world": np.full((t, 33, 4), np.nan, np.float32),
           "found": np.zeros(t, bool), "R_world_to_cam": np.full((t, 3, 3), np.nan), "t_hips_cam": np.full((t, 3), np.nan)}  # fmt: skip
    with PoseWorker() as worker:
        worker.submit(seq.frame(0).rgb)
        for i in tqdm(range(t), desc="body landmarks", disable=not progress, unit="frame"):
            if i + 1 < t:  # the next frame goes in while this one is read back
                worker.submit(seq.frame(i + 1).rgb)
            pose = worker.result()
            out["image"][i], out["world"][i], out["found"][i] = landmarks_to_pixels(pose, w, h), pose.world, pose.found
            out["R_world_to_cam"][i], out["t_hips_cam"][i] = pnp_hips(out["image"][i], out["world"][i], K)
    forward = int(out["found"].sum())
    missed = np.flatnonzero(~out["found"]).tolist()
    if missing_runs(missed, t) and forward:  # backwards from the frame after each run of misses, as prepare does
        with PoseWorker() as worker:
            for i, pose, _ in found_backwards(worker, missed, t, lambda i: seq.frame(i).rgb):
                out["image"][i], out["world"][i], out["found"][i] = landmarks_to_pixels(pose, w, h), pose.world, True
                out["R_world_to_cam"][i], out["t_hips_cam"][i] = pnp_hips(out["image"][i], out["world"][i], K)
    log.info("MediaPipe found the person in %d of %d frames (%d more run backwards)", int(out["found"].sum()), t,
             int(out["found"].sum()) - forward)  # fmt: skip
    return out
