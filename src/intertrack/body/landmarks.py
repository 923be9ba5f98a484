"""MediaPipe Pose's 33 landmarks on a body model: which point of the body each one observes.

MediaPipe's (and COCO's) keypoints are surface-ish points, not the skeleton's joints: its "hips"
sit wider and lower than the hip joints, its "ankles" on the malleoli, its "heels" and "foot
index" on the sole. So each landmark is mapped to a point the body model *regresses from its
vertices* where the model has such a regressor (Anny bundles COCO-WholeBody-style weights: nose,
eyes, ears, shoulders, elbows, wrists, hips, knees, ankles, big/small toes, heels), and to one of
the shared 25 joints (:data:`~intertrack.body.joints.JOINT_NAMES`) where it has none (SMPL /
SMPL-H, and the hands of every model). One map serves every body model through
:meth:`~intertrack.body.base.BodyModel.keypoint_weights`.

The map (:data:`LANDMARK_MAP`, one row per body point; "kp:" a regressed keypoint, "joint:" a
shared joint; several MediaPipe indices are averaged):

| body point | MediaPipe landmarks | Anny | without a regressor |
|---|---|---|---|
| nose | 0 nose | kp:nose | joint:nose |
| left / right eye | 2 / 5 eye (centre) | kp:left_eye / right_eye | - |
| left / right ear | 7 / 8 ear | kp:left_ear / right_ear | - |
| left / right shoulder | 11 / 12 | kp:left_shoulder / ... | joint:left_shoulder / ... |
| left / right elbow | 13 / 14 | kp | joint |
| left / right wrist | 15 / 16 | kp | joint |
| left / right hand | mean of 17 + 19 / 18 + 20 (pinky and index knuckles) | joint:left_hand (base of the middle finger) | joint |
| left / right hip | 23 / 24 | kp | joint |
| left / right knee | 25 / 26 | kp | joint |
| left / right ankle | 27 / 28 | kp | joint |
| left / right heel | 29 / 30 | kp | - |
| left / right toes | 31 / 32 (foot index) | kp:left_big_toe / ... | joint:left_foot (ball of the foot) |

"Left" is the person's left in both. The thumbs (21, 22), inner/outer eye corners and mouth corners
are not used (the eye centres and the nose already fix the head).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from intertrack.body.joints import JOINT_NAMES

__all__ = ["LANDMARK_MAP", "MEDIAPIPE_NAMES", "LandmarkMap", "landmark_map"]

MEDIAPIPE_NAMES: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip
"""MediaPipe Pose's 33 landmarks in its order (BlazePose topology)."""


def _sides(name: str, left: tuple[int, ...], right: tuple[int, ...], kp: str | None, joint: str | None):
    return [(f"{s}_{name}", idx, kp and f"{s}_{kp}", joint and f"{s}_{joint}") for s, idx in (("left", left), ("right", right))]


LANDMARK_MAP: tuple[tuple[str, tuple[int, ...], str | None, str | None], ...] = (
    ("nose", (0,), "nose", "nose"),
    *_sides("eye", (2,), (5,), "eye", None),
    *_sides("ear", (7,), (8,), "ear", None),
    *_sides("shoulder", (11,), (12,), "shoulder", "shoulder"),
    *_sides("elbow", (13,), (14,), "elbow", "elbow"),
    *_sides("wrist", (15,), (16,), "wrist", "wrist"),
    *_sides("hand", (17, 19), (18, 20), None, "hand"),
    *_sides("hip", (23,), (24,), "hip", "hip"),
    *_sides("knee", (25,), (26,), "knee", "knee"),
    *_sides("ankle", (27,), (28,), "ankle", "ankle"),
    *_sides("heel", (29,), (30,), "heel", None),
    *_sides("toes", (31,), (32,), "big_toe", "foot"),
)
"""(body point, MediaPipe indices averaged, regressed keypoint name or None, shared joint or None):
the keypoint is used where the body model regresses it, else the joint; a row with neither for a
model is dropped for it."""


@dataclass
class LandmarkMap:
    """How a body model's output gives the points MediaPipe observes. ``names`` (L,) body points;
    ``mediapipe`` (L, 33) averaging weights over MediaPipe's landmarks; ``weights`` (L, V + 25) over
    the concatenation of the model's vertices and its 25 joints (rows sum to 1)."""

    names: tuple[str, ...]
    mediapipe: Tensor
    weights: Tensor
    kinds: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.names)

    def body_points(self, vertices: Tensor, joints: Tensor) -> Tensor:
        """(..., L, 3) body points of bodies with ``vertices`` (..., V, 3) and ``joints`` (..., 25, 3);
        differentiable."""
        w = self.weights.to(vertices)
        nv = vertices.shape[-2]
        if w.shape[1] != nv + joints.shape[-2]:
            raise ValueError(f"landmark map is for {w.shape[1] - len(JOINT_NAMES)} vertices, got {nv}")
        return torch.einsum("lv,...vd->...ld", w[:, :nv], vertices) + torch.einsum("lj,...jd->...ld", w[:, nv:], joints)

    def observe(self, landmarks: np.ndarray) -> np.ndarray:
        """MediaPipe's landmarks (..., 33, C) (the last channel a visibility) -> (..., L, C): the
        coordinates averaged over each row's landmarks, the visibility their minimum (NaN stays NaN)."""
        lm = np.asarray(landmarks, np.float64)
        m = self.mediapipe.numpy().astype(np.float64)
        out = np.einsum("lk,...kc->...lc", m, lm)
        if lm.shape[-1] > 3:
            vis = lm[..., 3]
            out[..., 3] = np.stack([vis[..., row > 0].min(-1) for row in m], -1)
        return out


def landmark_map(body) -> LandmarkMap:
    """The :class:`LandmarkMap` of ``body`` (a :class:`~intertrack.body.base.BodyModel`): regressed
    keypoints where :meth:`~intertrack.body.base.BodyModel.keypoint_weights` has them, else shared
    joints (see the module's table)."""
    kps = body.keypoint_weights()
    nv, nj = body.num_vertices, len(JOINT_NAMES)
    names, mp_rows, rows, kinds = [], [], [], []
    for name, idx, kp, joint in LANDMARK_MAP:
        row = torch.zeros(nv + nj, dtype=torch.float64)
        if kp is not None and kps is not None and kp in kps:
            row[:nv] = kps[kp].double()
            kinds.append("kp:" + kp)
        elif joint is not None:
            row[nv + JOINT_NAMES.index(joint)] = 1.0
            kinds.append("joint:" + joint)
        else:
            continue
        m = torch.zeros(len(MEDIAPIPE_NAMES), dtype=torch.float64)
        m[list(idx)] = 1.0 / len(idx)
        names.append(name)
        mp_rows.append(m)
        rows.append(row)
    return LandmarkMap(tuple(names), torch.stack(mp_rows), torch.stack(rows), tuple(kinds))
