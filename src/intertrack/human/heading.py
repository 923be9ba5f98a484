"""Which way the person faces, from the image: MediaPipe Pose's body landmarks as a heading cue.

Per-frame points leave a body's heading open where they are poor: HDM's human cloud on a test
sequence put the fitted body 80 degrees off (docs/tracking.md), and no
Chamfer or silhouette term turns it back (a silhouette seen from the front and from the back is the
same). MediaPipe's 3-D landmarks of the same frames, placed in the camera by PnP
(:func:`intertrack.body.mediapipe_pose.pnp_hips`), face the right way: on two ProciGen-Video test
sequences their torso heading was 7-10 degrees from the GT body's (median; 16 at most).

The cue (:func:`landmark_forward`): per frame the torso's forward direction in camera space, the
cross product of its left-pointing hip + shoulder axis and its up axis (hips to shoulders), from
``<seq>/pose/mediapipe.npz`` (written by ``intertrack prepare``) or, for any other sequence,
MediaPipe run on its frames (:func:`intertrack.human.landmarks.sequence_landmarks`, in the tool environment of
:mod:`intertrack.body.mediapipe_pose`). The human stage uses it twice (``--heading mediapipe``;
off by default: see docs/tracking.md for what it gave on HDM's points):

1. :func:`correct_headings`: frames whose fitted body faces more than ``threshold`` degrees away
   from the cue (a median over neighbouring frames that the frame's own cue agrees with, so that
   one bad detection does not turn a body) are turned about their own up axis, through the
   pelvis, to face it;
2. :func:`heading_loss`: a hinge in the temporal optimisation (and the joint stage) on how far
   beyond ``tolerance`` degrees the body's heading is from the cue, so that the Chamfer term does
   not pull a corrected body back into the wrong minimum.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import Tensor

from intertrack.body.joints import JOINT_NAMES
from intertrack.body.landmarks import MEDIAPIPE_NAMES
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle, wrap_angle
from intertrack.structures.body import BodyParams

__all__ = ["body_forward", "correct_headings", "heading_angles", "heading_loss", "landmark_forward"]

log = logging.getLogger(__name__)

_J = {n: i for i, n in enumerate(JOINT_NAMES)}
TORSO_JOINTS = ("left_hip", "right_hip", "left_shoulder", "right_shoulder")
"""The joints (ours and MediaPipe's names alike) that give the torso's axes."""
MIN_VISIBILITY = 0.5
"""MediaPipe visibility below which a torso landmark does not count (the frame gets no cue)."""
AGREE_DEG = 30.0
"""How far a frame's own heading error may be from its neighbourhood's median for the frame to turn."""


def _unit(v):
    """``v`` (..., 3; numpy or torch) scaled to unit length."""
    if isinstance(v, Tensor):
        return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp_min(1e-9)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _in_plane(v, up):
    """``v`` projected onto the plane normal to the unit ``up`` and made unit (numpy or torch)."""
    return _unit(v - (v * up).sum(-1, keepdims=True) * up)


def _forward(lh, rh, ls, rs):
    """Unit forward (..., 3) and up (..., 3) of a torso: left axis x up, with up from hips to shoulders."""
    left = (lh - rh) + (ls - rs)
    up = (ls + rs) / 2 - (lh + rh) / 2
    f = torch.cross(left, up, dim=-1) if isinstance(lh, Tensor) else np.cross(left, up)
    return _unit(f), _unit(up)


def body_forward(joints: Tensor | np.ndarray) -> tuple[Tensor | np.ndarray, Tensor | np.ndarray]:
    """(forward, up) (T, 3) unit vectors of bodies from their 25 joints (T, 25, 3) (:data:`JOINT_NAMES`);
    differentiable for tensors."""
    return _forward(*(joints[..., _J[n], :] for n in TORSO_JOINTS))


def landmark_forward(landmarks: dict[str, np.ndarray]) -> np.ndarray:
    """Camera-space torso forward (T, 3) from MediaPipe's landmarks (``world`` (T, 33, 4) and the
    PnP rotation ``R_world_to_cam`` (T, 3, 3), as in ``pose/mediapipe.npz``); NaN rows where the
    person was not found, a torso landmark is not visible or PnP failed."""
    world = np.asarray(landmarks["world"], np.float64)
    R = np.asarray(landmarks["R_world_to_cam"], np.float64)
    idx = [MEDIAPIPE_NAMES.index(n) for n in TORSO_JOINTS]
    f, _ = _forward(*(world[:, i, :3] for i in idx))
    out = np.einsum("tij,tj->ti", R, f)
    ok = np.isfinite(out).all(1) & (world[:, idx, 3] > MIN_VISIBILITY).all(1) & np.asarray(landmarks["found"], bool)
    out[~ok] = np.nan
    return out


def heading_angles(forward: np.ndarray, up: np.ndarray, cue: np.ndarray) -> np.ndarray:
    """Signed angles (T,) radians about ``up`` from the body's ``forward`` to the ``cue``'s (both
    projected onto the plane normal to ``up``); NaN where the cue is."""
    a, b = _in_plane(forward, up), _in_plane(cue, up)
    return np.arctan2(np.sum(np.cross(a, b) * up, -1), np.sum(a * b, -1))


def _window_median(x: np.ndarray, window: int) -> np.ndarray:
    """Median of the finite values within ``window`` frames centred on each frame (NaN if none); of
    angles, through their unit vectors' mean direction, so that +179 and -179 degrees agree."""
    t, h = len(x), window // 2
    out = np.full(t, np.nan)
    for i in range(t):
        v = x[max(0, i - h) : i + h + 1]
        v = v[np.isfinite(v)]
        if len(v):
            mean = np.arctan2(np.sin(v).mean(), np.cos(v).mean())
            out[i] = mean + np.median(wrap_angle(v - mean))
    return out


@torch.no_grad()
def correct_headings(body, params: BodyParams, cue: np.ndarray, *, threshold_deg: float = 45.0,
                     window: int = 9) -> tuple[BodyParams, dict]:  # fmt: skip
    """Turn the frames of ``params`` whose body faces more than ``threshold_deg`` degrees away from
    the ``cue`` (T, 3; NaN rows: no cue) about their own up axis through the pelvis, so that they
    face it: by the median angle over ``window`` frames, where that median is past the threshold and
    the frame's own angle (if it has a cue) is within :data:`AGREE_DEG` of it (so that neither one
    bad detection nor the neighbours of a wrongly facing stretch turn a body). Returns the params and
    a log (the angles before, which frames turned)."""
    out = body(params)
    forward, up = (v.double().numpy() for v in body_forward(out.joints))
    ang = heading_angles(forward, up, cue)
    smooth = _window_median(ang, window)
    own = np.abs(wrap_angle(ang - smooth))  # NaN without a cue of its own
    agrees = ~(own > np.deg2rad(AGREE_DEG))  # a frame's own cue must not contradict its neighbours'
    turn = np.isfinite(smooth) & (np.abs(smooth) > np.deg2rad(threshold_deg)) & agrees
    logd = {"cue_frames": int(np.isfinite(ang).sum()),
            "median_error_deg": float(np.degrees(np.nanmedian(np.abs(ang)))) if np.isfinite(ang).any() else None,
            "turned_frames": int(turn.sum())}  # fmt: skip
    if not turn.any():
        return params, logd
    dt = params.global_orient.dtype
    aa = torch.as_tensor(np.where(turn[:, None], up * np.nan_to_num(smooth)[:, None], 0.0), dtype=dt)
    Rc = axis_angle_to_matrix(aa)  # (T, 3, 3)
    pelvis = out.joints[:, _J["pelvis"]].to(dt)
    keep = torch.as_tensor(~turn)[:, None]  # the other frames exactly as they were
    go = torch.where(keep, params.global_orient, matrix_to_axis_angle(Rc @ axis_angle_to_matrix(params.global_orient)))
    # v = s R m + t about the pelvis p: R' = Rc R, t' = Rc (t - p) + p
    transl = torch.where(keep, params.transl, (Rc @ (params.transl - pelvis)[..., None])[..., 0] + pelvis)
    logd["turned_deg"] = [round(float(np.degrees(a)), 1) for a in smooth[turn]]
    return BodyParams(go, params.body_pose, params.shape, transl, params.scale), logd


def heading_loss(joints: Tensor, cue: Tensor, tolerance_deg: float) -> Tensor:
    """Mean over the frames with a cue (``cue`` (T, 3), NaN rows: none) of how far the body's heading
    (from ``joints`` (T, 25, 3)) is past ``tolerance_deg`` from the cue's: ``relu(cos(tol) - cos(angle))``
    in the plane normal to the body's up axis; 0 when no frame has a cue."""
    ok = torch.isfinite(cue).all(-1)
    if not ok.any():
        return joints.new_zeros(())
    forward, up = body_forward(joints[ok])
    up = up.detach()
    cos = (_in_plane(forward, up) * _in_plane(cue[ok].to(joints.dtype), up)).sum(-1)
    return torch.relu(np.cos(np.deg2rad(tolerance_deg)) - cos).mean()
