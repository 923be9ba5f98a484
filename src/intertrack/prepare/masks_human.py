"""Human masks and body landmarks from MediaPipe Pose (BlazePose GHUM 3D "full", with its
segmentation output; the model ships inside the mediapipe 0.10.21 wheel and runs in the tool
environment, see :mod:`intertrack.body.mediapipe_pose`).

The person mask is the segmentation probability > 0.5 *minus the object mask*: the pose model's
mask spreads onto held objects. Where the pose model says a body part is hidden (a landmark's
visibility under 0.7) away from the object, something else is in front of it (a plant, furniture)
and its mask spreads over that too: there :func:`refine_person` re-decides the mask by GrabCut on
the frame's colours and edges, the visible limbs and the mask's core kept (:func:`visible_skeleton`).
Everywhere, the pixels the pose model is not sure of and whose colour the frame's background
explains better than the person go (:func:`drop_background`).
MediaPipe follows one person, the most prominent one.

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
from intertrack.body.mediapipe_pose import PoseFrame

__all__ = ["BONES", "LANDMARK_NAMES", "HumanSegmenter", "RecordingSegmenter", "drop_background", "occluded_zone", "refine_person",
           "visible_skeleton"]

LANDMARK_NAMES = MEDIAPIPE_NAMES
"""MediaPipe Pose's 33 landmarks in its order (:data:`intertrack.body.landmarks.MEDIAPIPE_NAMES`)."""

BONES = ((11, 12), (11, 13), (13, 15), (12, 14), (14, 16), (11, 23), (12, 24), (23, 24), (23, 25), (25, 27), (24, 26),
         (26, 28), (27, 29), (28, 30), (29, 31), (30, 32), (27, 31), (28, 32), (15, 17), (15, 19), (16, 18), (16, 20),
         (0, 11), (0, 12))  # fmt: skip
"""Pairs of MediaPipe landmarks joined by a limb (arms, torso, legs, feet, hands, head to shoulders)."""
TORSO = (11, 12, 24, 23)


def _pixels(landmarks: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    return np.round(landmarks[:, :2] * [w, h]).astype(np.int32)


def visible_skeleton(landmarks: np.ndarray | None, shape: tuple[int, int], width: float, visibility: float = 0.7) -> np.ndarray:
    """(H, W) bool: the limbs whose two landmarks are visible (MediaPipe's visibility over
    ``visibility``) as lines ``width`` px wide, the torso filled when its four corners are, a head
    disc when the nose is; ``landmarks`` (33, >=4) normalised x, y as MediaPipe gives them."""
    import cv2

    m = np.zeros(shape, np.uint8)
    if landmarks is None or not np.isfinite(landmarks[:, :4]).all():
        return m.astype(bool)
    p, v = _pixels(landmarks, shape), landmarks[:, 3]
    wd = max(1, round(width))
    for a, b in BONES:
        if v[a] > visibility and v[b] > visibility:
            cv2.line(m, tuple(map(int, p[a])), tuple(map(int, p[b])), 1, wd)
    if all(v[j] > visibility for j in TORSO):
        cv2.fillConvexPoly(m, p[list(TORSO)], 1)
    if v[0] > visibility:
        cv2.circle(m, tuple(map(int, p[0])), max(1, round(0.6 * width)), 1, -1)
    return m.astype(bool)


def occluded_zone(landmarks: np.ndarray | None, shape: tuple[int, int], width: float, visibility: float = 0.7) -> np.ndarray:
    """(H, W) bool: lines ``width`` px wide along the limbs with a landmark the pose model calls
    hidden (visibility at most ``visibility``): where something may stand in front of the body."""
    import cv2

    m = np.zeros(shape, np.uint8)
    if landmarks is None or not np.isfinite(landmarks[:, :4]).all():
        return m.astype(bool)
    p, v = _pixels(landmarks, shape), landmarks[:, 3]
    for a, b in BONES:
        if min(v[a], v[b]) <= visibility:
            cv2.line(m, tuple(map(int, p[a])), tuple(map(int, p[b])), 1, max(1, round(width)))
    return m.astype(bool)


def drop_background(rgb: np.ndarray, prob: np.ndarray, obj: np.ndarray | None = None, *, threshold: float = 0.5,
                    confident: float = 0.95, core: float = 0.9, margin: float = 2.0, ring: float = 0.04,
                    surround: float = 0.15, samples: int = 2000) -> np.ndarray:  # fmt: skip
    """(H, W) bool: the pixels of the pose model's mask (``prob > threshold``, off the object mask
    ``obj``) that it is not sure of (``prob < confident``) and whose colour this frame's background
    explains better than the person by a log-likelihood ``margin``: where the mask spreads onto
    what stands in front of or beside the body (a counter, a table top, the floor between the legs).

    Two of GrabCut's colour models (:func:`~intertrack.prepare.masks_object._colour_models`, of
    ``samples`` pixels each, seeded), the person's from ``prob > core`` off the object, the
    background's from the pixels more than ``ring`` x the person's height off the mask, within
    its box grown by ``surround`` x the height. All False when either has under 100 pixels."""
    import cv2

    from intertrack.prepare.masks_object import _colour_models, better_explained

    base = prob > threshold
    obj = np.zeros_like(base) if obj is None else obj.astype(bool)
    out = np.zeros_like(base)
    ys, xs = np.nonzero(base)
    if len(ys) < 50:
        return out
    h, w = base.shape
    height = float(ys.max() - ys.min() + 1)
    m = int(surround * height) + 4
    y0, y1, x0, x1 = max(0, ys.min() - m), min(h, ys.max() + m + 1), max(0, xs.min() - m), min(w, xs.max() + m + 1)
    sub, o, p, px = base[y0:y1, x0:x1], obj[y0:y1, x0:x1], prob[y0:y1, x0:x1], rgb[y0:y1, x0:x1]
    r = max(2, round(ring * height))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    person = (p > core) & ~o
    far = ~cv2.dilate(sub.astype(np.uint8), k).astype(bool) & ~o
    if person.sum() < 100 or far.sum() < 100:
        return out
    rng = np.random.default_rng(0)

    def pick(sel: np.ndarray) -> np.ndarray:
        v = px[sel]
        return v[rng.choice(len(v), min(len(v), samples), replace=False)]

    fg, bg = _colour_models(pick(person), pick(far))
    out[y0:y1, x0:x1] = better_explained(px, sub & ~o & (p < confident), bg, fg, margin)
    return out


def refine_person(rgb: np.ndarray, prob: np.ndarray, landmarks: np.ndarray | None, obj: np.ndarray | None = None, *,
                  threshold: float = 0.5, visibility: float = 0.7, zone: float = 0.35, object_margin: float = 0.2,
                  band: float = 0.10, limb_width: float = 0.08, iterations: int = 1) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The person mask of ``rgb`` (H, W, 3) from the pose model's probability ``prob`` (H, W, in
    [0, 1]) and its ``landmarks`` (33, >=4, normalised), minus the object mask ``obj``; and the
    zone it re-decided (all False when none).

    The zone: along the limbs the pose model calls hidden (:func:`occluded_zone`, ``zone`` x the
    person's height wide), away from the object (``object_margin`` x the height: a held or pushed
    object hides the hands, and its own mask takes it out). There GrabCut on the colours decides,
    on the zone's box grown by three bands: the mask eroded by ``band`` x the height and the visible
    limbs (:func:`visible_skeleton`, ``limb_width`` x the height) sure person, the rest of the
    mask and a band around it probable, the object and beyond the band sure background. Elsewhere
    the mask is ``prob > threshold`` as it is."""
    import cv2

    base = prob > threshold
    obj = np.zeros_like(base) if obj is None else obj.astype(bool)
    empty = np.zeros_like(base)
    ys, xs = np.nonzero(base)
    if landmarks is None or len(xs) < 20:
        return base & ~obj, empty
    h, w = base.shape
    height = float(ys.max() - ys.min() + 1)
    z = occluded_zone(landmarks, (h, w), zone * height, visibility) & ~obj
    b = max(2, round(band * height))
    m = 3 * b + 4

    def box(mask, grow):
        ys_, xs_ = np.nonzero(mask)
        return max(0, ys_.min() - grow), min(h, ys_.max() + grow + 1), max(0, xs_.min() - grow), min(w, xs_.max() + grow + 1)

    if (z & base).any() and obj.any():  # the dilation only where it can matter (it costs with the kernel's size)
        d = max(1, round(object_margin * height))
        oy0, oy1, ox0, ox1 = box(z & base, m + d)
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * d + 1, 2 * d + 1))
        near = cv2.dilate(obj[oy0:oy1, ox0:ox1].astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        z[oy0:oy1, ox0:ox1] &= ~near.astype(bool)
    if not (z & base).any():
        return base & ~obj, empty
    y0, y1, x0, x1 = box(z & base, m)
    sub = base[y0:y1, x0:x1].astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * b + 1, 2 * b + 1))
    tri = np.full(sub.shape, cv2.GC_BGD, np.uint8)
    tri[cv2.dilate(sub, k).astype(bool)] = cv2.GC_PR_BGD
    tri[sub.astype(bool)] = cv2.GC_PR_FGD
    tri[cv2.erode(sub, k).astype(bool)] = cv2.GC_FGD
    tri[visible_skeleton(landmarks, (h, w), limb_width * height, visibility)[y0:y1, x0:x1] & sub.astype(bool)] = cv2.GC_FGD
    tri[obj[y0:y1, x0:x1]] = cv2.GC_BGD
    if not (tri == cv2.GC_FGD).any() or not np.isin(tri, (cv2.GC_BGD, cv2.GC_PR_BGD)).any():
        return base & ~obj, empty
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)
    cv2.grabCut(np.ascontiguousarray(rgb[y0:y1, x0:x1, ::-1]), tri, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    cut = np.zeros_like(base)
    cut[y0:y1, x0:x1] = (tri == cv2.GC_FGD) | (tri == cv2.GC_PR_FGD)
    return np.where(z, cut, base) & ~obj, z


class HumanSegmenter(Protocol):
    """What :func:`intertrack.prepare.run.prepare_video` needs from a person segmenter
    (:class:`~intertrack.body.mediapipe_pose.PoseWorker` is one): a context manager with
    ``submit(rgb)`` and ``result() -> PoseFrame`` in submission order."""

    info: dict

    def __enter__(self) -> HumanSegmenter: ...
    def __exit__(self, *exc) -> None: ...
    def submit(self, rgb: np.ndarray) -> None: ...
    def result(self) -> PoseFrame: ...


class RecordingSegmenter:
    """A :class:`HumanSegmenter` that keeps every :class:`~intertrack.body.mediapipe_pose.PoseFrame`
    the wrapped one returns (``frames``, in order): the pose model's probabilities for later use."""

    def __init__(self, inner: HumanSegmenter):
        self.inner = inner
        self.frames: list[PoseFrame] = []
        self.info: dict = getattr(inner, "info", {})

    def __enter__(self) -> RecordingSegmenter:
        self.inner.__enter__()
        self.info = self.inner.info
        return self

    def __exit__(self, *exc) -> None:
        self.inner.__exit__(*exc)

    def submit(self, rgb: np.ndarray) -> None:
        self.inner.submit(rgb)

    def result(self) -> PoseFrame:
        f = self.inner.result()
        self.frames.append(f)
        return f
