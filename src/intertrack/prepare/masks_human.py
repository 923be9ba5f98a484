"""Human masks and body landmarks from MediaPipe Pose (BlazePose GHUM 3D "full", with its
segmentation output; the model ships inside the mediapipe 0.10.21 wheel and runs in the tool
environment, see :mod:`intertrack.prepare.toolenv`).

The person mask is the segmentation probability > 0.5 *minus the object mask*: the pose model's
mask spreads onto held objects. MediaPipe follows one person, the most prominent one.

Landmarks kept per frame (``pose/mediapipe.npz`` in the sequence): ``image`` (T, 33, 4) [u, v in
full-frame pixels, z (relative depth, same scale as u), visibility], ``world`` (T, 33, 4) [x, y, z
in metres with the origin between the hips, visibility], ``found`` (T,), and the hip centre's
camera-space translation ``t_hips_cam`` (T, 3) and rotation ``R_world_to_cam`` (T, 3, 3) from PnP
of the world landmarks onto the image landmarks with the sequence's K (NaN where not found; the
depth is only as right as K: see :mod:`intertrack.prepare.intrinsics`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from intertrack.body.landmarks import MEDIAPIPE_NAMES
from intertrack.prepare.toolenv import PoseFrame

__all__ = ["LANDMARK_NAMES", "HumanSegmenter", "landmarks_to_pixels", "pnp_hips"]

LANDMARK_NAMES = MEDIAPIPE_NAMES
"""MediaPipe Pose's 33 landmarks in its order (:data:`intertrack.body.landmarks.MEDIAPIPE_NAMES`)."""


class HumanSegmenter(Protocol):
    """What :func:`intertrack.prepare.run.prepare_video` needs from a person segmenter
    (:class:`~intertrack.prepare.toolenv.PoseWorker` is one): a context manager with
    ``submit(rgb)`` and ``result() -> PoseFrame`` in submission order."""

    info: dict

    def __enter__(self) -> HumanSegmenter: ...
    def __exit__(self, *exc) -> None: ...
    def submit(self, rgb: np.ndarray) -> None: ...
    def result(self) -> PoseFrame: ...


def landmarks_to_pixels(pose: PoseFrame, width: int, height: int) -> np.ndarray:
    """(33, 4) [u, v, z, visibility] in pixels of a ``width`` x ``height`` frame (NaN if not found)."""
    lm = pose.landmarks
    out = np.full((33, 4), np.nan, np.float32)
    if pose.found:
        out[:, 0] = lm[:, 0] * width
        out[:, 1] = lm[:, 1] * height
        out[:, 2] = lm[:, 2] * width
        out[:, 3] = lm[:, 3]
    return out


def pnp_hips(image_px: np.ndarray, world: np.ndarray, K: np.ndarray, *, min_visibility: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (3, 3) and translation (3,) taking MediaPipe's hip-centred world landmarks into the
    camera, by PnP on the visible landmarks; NaN when fewer than 6 are visible."""
    import cv2

    nan = np.full((3, 3), np.nan), np.full(3, np.nan)
    if not np.isfinite(image_px).all() or not np.isfinite(world).all():
        return nan
    vis = (image_px[:, 3] > min_visibility) & (world[:, 3] > min_visibility)
    if vis.sum() < 6:
        return nan
    obj = world[vis, :3].astype(np.float64)
    img = image_px[vis, :2].astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, np.float64), None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return nan
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, np.float64), None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
    if not ok or tvec[2, 0] <= 0:
        return nan
    return cv2.Rodrigues(rvec)[0], tvec[:, 0]
