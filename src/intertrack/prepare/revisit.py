"""The passes of ``intertrack prepare`` that go back over frames already written: each frame's person
mask and its write (:func:`write_frame`), the pose model run backwards where it found no one
(:func:`track_back`), and the object mask carried backwards from every later keyframe
(:func:`propagate_back`, :func:`back_from_keyframes`).

A keyframe after the first (``--box-at``, ``--mask`` or ``--click`` on a later frame) fixes the
object mask where the forward propagation had gone wrong; the frames before it were propagated from
the keyframe before, and the error usually began some frames earlier (a leg swinging in front of the
object, the mask drifting onto the floor). So from each later keyframe the mask is also propagated
backwards, frame by frame with the same propagation and checks, and replaces the forward mask until
the two agree (IoU >= ``agree``: the forward mask is right from there back) or, where they never do,
over the half of the frames nearer to the keyframe. The person masks of the frames it changes are
made again from the pose model's probability, which the forward pass keeps for this
(``<out>/.prepare/prob/``).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path

import numpy as np

from intertrack.body.mediapipe_pose import found_backwards, landmarks_to_pixels, missing_runs
from intertrack.data.files import read_gray, read_mask, read_rgb, write_png_atomic
from intertrack.data.sequence import SequenceWriter
from intertrack.prepare.frames import resize_mask, resize_prob, resize_rgb
from intertrack.prepare.masks_human import drop_background, refine_person
from intertrack.prepare.masks_object import ObjectPropagator, PropagationConfig, QCResult

__all__ = ["back_from_keyframes", "learned_masks", "mask_iou", "person_mask", "prob_path", "propagate_back", "track_back", "write_frame"]

BACK_AGREE = 0.8
"""IoU of the backward and the forward object masks at which the backward pass stops."""


def prob_path(out: Path, i: int) -> Path:
    """Where the forward pass keeps frame ``i``'s person probability (uint8, processing size)."""
    return out / ".prepare" / "prob" / f"{i:06d}.png"


def write_frame(writer: SequenceWriter, i: int, rgb: np.ndarray, human: np.ndarray, obj: np.ndarray,
                refine: tuple | None, learned: tuple | None = None, prob: tuple[Path, np.ndarray] | None = None) -> None:  # fmt: skip
    """Write frame ``i``; with ``refine`` (the processing-size frame, person probability,
    landmarks and object mask) the person mask is first re-decided where the pose model calls the
    body hidden (:func:`~intertrack.prepare.masks_human.refine_person`) and loses what the frame's
    background colours explain (:func:`~intertrack.prepare.masks_human.drop_background`); with
    ``learned`` (see :func:`learned_masks`) the mask network then decides both masks again; ``prob``
    (path, uint8 probability) is kept for the backward passes. On the writer thread: this runs beside
    the next frame's object work."""
    if prob is not None:
        write_png_atomic(*prob)
    human = person_mask(human, obj, refine)
    writer.write_frame(i, rgb, *learned_masks(rgb, human, obj, learned))


def learned_masks(rgb: np.ndarray, human: np.ndarray, obj: np.ndarray, learned: tuple | None) -> tuple[np.ndarray, np.ndarray]:
    """The person and object masks of the full-size frame ``rgb`` from the mask network, with
    ``learned`` = (:class:`~intertrack.prepare.masks_learned.MaskRefiner`, the pose model's
    probability (H, W) uint8 at full size); as they are without. Where the network leaves no
    object, the classical object mask stays (the later stages need one)."""
    if learned is None:
        return human, obj
    refiner, prob = learned
    new_h, new_o = refiner(rgb, prob.astype(np.float32) / 255.0, human, obj)
    if obj.any() and not new_o.any():
        return new_h & ~obj, obj
    return new_h, new_o


def person_mask(human: np.ndarray, obj: np.ndarray, refine: tuple | None) -> np.ndarray:
    """The full-size person mask ``human`` (the pose model's, minus the object mask ``obj``) after the
    occluder and background steps, with ``refine`` (see :func:`write_frame`); as it is without."""
    if refine is None:
        return human
    size = (human.shape[1], human.shape[0])
    refined, zone = refine_person(*refine)
    if zone.any():
        human = np.where(resize_mask(zone, size), resize_mask(refined, size), human) & ~obj
    rgb_p, prob, _, obj_p = refine
    return human & ~resize_mask(drop_background(rgb_p, prob, obj_p), size)


def _remake_frame(out: Path, i: int, proc: np.ndarray, prob: np.ndarray | None, landmarks: np.ndarray | None,
                  obj: np.ndarray, occluders: bool, refiner) -> None:  # fmt: skip
    """Frame ``i``'s person mask made again, as the forward pass makes it, from the pose model's
    ``prob`` (uint8, processing size) and the full-size object mask ``obj``; both masks written
    (the mask network, with ``refiner``, deciding both again). Without ``prob`` (a frame written
    before it was kept) the written person mask less ``obj``."""
    d = out / "frames" / f"{i:06d}"
    if prob is None:
        human = read_mask(d / "human_mask.png") & ~obj
    else:
        h, w = obj.shape
        human = (resize_prob(prob, (w, h)) > 127) & ~obj
        refine = None
        if occluders and landmarks is not None:
            refine = (proc, prob.astype(np.float32) / 255.0, landmarks, resize_mask(obj, (proc.shape[1], proc.shape[0])))
        human = person_mask(human, obj, refine)
        if refiner is not None:
            human, obj = learned_masks(read_rgb(d / "rgb.png"), human, obj, (refiner, resize_prob(prob, (w, h))))
    write_png_atomic(d / "object_mask.png", np.where(obj, 255, 0).astype(np.uint8))
    write_png_atomic(d / "human_mask.png", np.where(human, 255, 0).astype(np.uint8))


def track_back(segmenter, out: Path, missing: list[int], n: int, proc_size: tuple[int, int], arrays: dict,
               occluders: bool, refiner=None) -> list[int]:  # fmt: skip
    """The pose model run again, backwards, over each run of frames where it found no one, starting
    from the found frame after the run: MediaPipe follows a person it has found into poses its
    detector misses (a person bent over an object at the start of a clip, found only once upright).
    Each recovered frame gets its person mask (as the forward pass makes it, minus the object mask
    written), its kept probability and its landmarks in ``arrays``. The segmenter is entered again.
    Returns the frames recovered."""
    if not missing_runs(missing, n):
        return []
    d, (pw, ph), got = out / "frames", proc_size, []
    with segmenter as seg:
        frame = lambda i: resize_rgb(read_rgb(d / f"{i:06d}" / "rgb.png"), (pw, ph))  # noqa: E731  (as the forward pass sent it)
        for i, pose, proc in found_backwards(seg, missing, n, frame):
            obj = read_mask(d / f"{i:06d}" / "object_mask.png")
            h, w = obj.shape
            if not ((resize_prob(pose.prob, (w, h)) > 127) & ~obj).any():
                continue
            write_png_atomic(prob_path(out, i), pose.prob)
            _remake_frame(out, i, proc, pose.prob, pose.landmarks, obj, occluders, refiner)
            arrays["image"][i], arrays["world"][i] = landmarks_to_pixels(pose, w, h), pose.world
            arrays["found"][i] = True
            got.append(i)
    return sorted(got)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks (1 where both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def propagate_back(frame: Callable[[int], tuple[np.ndarray, np.ndarray | None, np.ndarray | None]],
                   forward: Callable[[int], np.ndarray], key: int, key_mask: np.ndarray, before: int,
                   cfg: PropagationConfig | None = None, agree: float = BACK_AGREE) -> dict[int, tuple[np.ndarray, QCResult]]:  # fmt: skip
    """The object masks that replace the forward ones between the keyframe ``before`` and the later
    keyframe ``key`` (exclusive): ``key_mask`` (H, W) bool propagated backwards from ``key`` with
    :class:`~intertrack.prepare.masks_object.ObjectPropagator`, frame by frame, while its mask and
    ``forward(i)`` (the forward pass's mask of frame ``i``) disagree (IoU < ``agree``) and its checks
    pass; if they never agree, only the frames nearer to ``key`` than to ``before``. ``frame(i)``
    gives (rgb, person probability in [0, 1] or None, normalised landmarks or None) at the
    processing size. Returns {frame: (mask, checks)}."""
    if not key_mask.any() or key - before < 2:
        return {}
    prop = ObjectPropagator(cfg)
    rgb, prob, _ = frame(key)
    prop.reset(rgb, key_mask, prob)
    got: dict[int, tuple[np.ndarray, QCResult]] = {}
    for i in range(key - 1, before, -1):
        rgb, prob, landmarks = frame(i)
        m, qc = prop.step(rgb, prob, landmarks)
        if not qc.ok or mask_iou(m, forward(i)) >= agree:
            return got
        got[i] = (m, qc)
    middle = (before + key) / 2
    return {i: v for i, v in got.items() if i > middle}


def back_from_keyframes(out: Path, keys: list[int], start: int, n: int, proc_size: tuple[int, int], arrays: dict,
                        cfg: PropagationConfig, occluders: bool, refiner=None) -> dict[int, dict]:  # fmt: skip
    """:func:`propagate_back` from every keyframe of ``keys`` after the first that this run made
    (>= ``start``), on the frames written in ``out``; the frames it changes are written again (both
    masks, :func:`_remake_frame`). Returns {frame: its checks, with the keyframe it came from}."""
    keys = sorted(k for k in keys if k < n)
    d, (pw, ph) = out / "frames", proc_size
    changed: dict[int, dict] = {}

    def inputs(i: int):
        """Frame ``i`` at the processing size, its kept probability (uint8) or None, its normalised
        landmarks or None, and the full size (W, H)."""
        rgb = read_rgb(d / f"{i:06d}" / "rgb.png")
        h, w = rgb.shape[:2]
        p = prob_path(out, i)
        lm = None
        if arrays["found"][i]:  # back to MediaPipe's normalised landmarks [x, y, z, visibility]
            lm = arrays["image"][i] / np.array([w, h, w, 1], np.float32)
        return resize_rgb(rgb, (pw, ph)), read_gray(p) if p.is_file() else None, lm, (w, h)

    def frame(i: int):
        proc, prob, lm, _ = inputs(i)
        return proc, None if prob is None else prob.astype(np.float32) / 255.0, lm

    def forward(i: int) -> np.ndarray:
        return resize_mask(read_mask(d / f"{i:06d}" / "object_mask.png"), (pw, ph))

    for before, key in itertools.pairwise(keys):
        if key < start:
            continue
        got = propagate_back(frame, forward, key, forward(key), before, cfg)
        for i, (m, qc) in sorted(got.items()):
            proc, prob, lm, size = inputs(i)
            _remake_frame(out, i, proc, prob, lm, resize_mask(m, size), occluders, refiner)
            changed[i] = qc.to_json() | {"propagated_back_from": key}
    return changed
