"""``intertrack prepare``: a video (file, frame folder or image pattern) and one object hint into
an ``intertrack-seq/1`` sequence with per-frame person and object masks, K with its provenance,
and MediaPipe's body landmarks.

Per frame, at the processing size (long side at most ``max_side``): the pose worker segments the
person (it runs in its own process, one frame ahead, beside the object work); the object mask
comes from GrabCut on a keyframe (a hint) or from propagation with checks
(:mod:`intertrack.prepare.masks_object`); masks are resized to full size, the person mask minus
the object mask, and written with the full-size frame (on a writer thread).

A failed check stops the run (``qc="stop"``) with a message naming the frame and the
``--box-at`` that fixes it; everything before that frame is kept in the output folder
(``<out>/.prepare/``), so the rerun with the new keyframe restarts there. ``qc="warn"`` goes on
and records the frames instead.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from intertrack.body.mediapipe_pose import landmarks_to_pixels, pnp_hips
from intertrack.data.files import (
    read_mask,
    write_json_atomic,
    write_npz_atomic,
    write_png_atomic,
)
from intertrack.data.sequence import SequenceMeta, SequenceWriter
from intertrack.errors import UserError
from intertrack.prepare.frames import (
    FrameSource,
    processing_size,
    resize_mask,
    resize_prob,
    resize_rgb,
)
from intertrack.prepare.hints import Hint, load_mask_hint, parse_hints
from intertrack.prepare.intrinsics import Intrinsics, assumed_warning, resolve_intrinsics
from intertrack.prepare.masks_human import LANDMARK_NAMES, HumanSegmenter
from intertrack.prepare.masks_object import (
    ObjectPropagator,
    PropagationConfig,
    click_reach,
    hands_box,
    local_click_edit,
    refine_with_clicks,
    segment_box,
)
from intertrack.prepare.preview import contact_sheet, grid_picture, keyframe_picture, qc_picture
from intertrack.prepare.revisit import back_from_keyframes, prob_path, track_back, write_frame

__all__ = ["PrepareConfig", "PrepareQCError", "PrepareResult", "prepare_video"]

log = logging.getLogger(__name__)
STATE_VERSION = 1


@dataclass
class PrepareConfig:
    """Settings of ``intertrack prepare`` besides the inputs."""

    max_side: int = 640
    """processing size: the long side in pixels (masks are written at full size)."""
    qc: Literal["stop", "warn"] = "stop"
    """on a failed object-mask check: stop with a message naming the frame, or warn and go on."""
    propagation: PropagationConfig = field(default_factory=PropagationConfig)
    """object-mask propagation and its checks."""
    preview_frames: int = 8
    """frames on the contact sheet (preview.png)."""
    person_confidence: float = 0.1
    """MediaPipe's minimum person-detection confidence (its default 0.5 misses 10-70% of the frames
    of ProciGen-Video clips with a carried object in front of the body; 0.1 misses under 10%)."""
    person_masks: Literal["full", "full+heavy"] = "full+heavy"
    """the pose models whose person probabilities make the person mask: MediaPipe's "full" model
    alone (the one whose landmarks are kept) or averaged with the "heavy" one (``prepare --setup``
    installs it; about twice full's time a frame). On ten ProciGen-Video test clips used as videos,
    person IoU 0.807 alone, 0.818 averaged (better on 9 of 10; docs/own-videos.md)."""
    track_back: bool = True
    """where the pose model found no one, run it again backwards from the next frame where it did
    (:func:`~intertrack.prepare.revisit.track_back`): on the test split's backpack carry it recovers 20 of the first 24
    frames (a bent-over person), mask IoU 0.8-0.9 there."""
    back_from_keyframes: bool = True
    """carry the object mask of every keyframe after the first (``--box-at``, ``--mask``, ``--click``
    on a later frame) backwards too, over the frames before it, until it agrees with the forward
    mask (:func:`~intertrack.prepare.revisit.propagate_back`): a correction fixes the frames where
    the error began, not only those after it."""
    learned_masks: bool = False
    """decide every frame's person and object masks again with a mask network
    (:mod:`intertrack.prepare.masks_learned`) of weights ``masks_weights``, from the frame and the
    masks the classical steps made. None is packaged: the best trained here (``intertrack train
    masks``, 14,576 synthetic frames) scored person 0.831 and object 0.778 on ten ProciGen-Video
    test clips against the classical 0.832 / 0.783 (docs/own-videos.md)."""
    masks_weights: Path | None = None
    """the mask network's weights (``intertrack train masks``; needed with ``learned_masks``)."""
    person_occluders: bool = True
    """re-decide the person mask by colour where the pose model calls a body part hidden away from
    the object (:func:`~intertrack.prepare.masks_human.refine_person`): its mask spreads over what
    stands in front of the body there; and drop, everywhere, the pixels it is not sure of that the
    frame's background colours explain better than the person's
    (:func:`~intertrack.prepare.masks_human.drop_background`)."""


PERSON_MASK_MODELS = {"full": (1,), "full+heavy": (1, 2)}
"""The pose models (MediaPipe's model complexities) of each ``PrepareConfig.person_masks``."""


def person_mask_models(name: str) -> tuple[int, ...]:
    """The model complexities of ``person_masks`` ``name``, or a UserError naming the choices."""
    if name not in PERSON_MASK_MODELS:
        raise UserError(f"--person-masks {name!r}: choose one of {', '.join(PERSON_MASK_MODELS)}")
    return PERSON_MASK_MODELS[name]


class PrepareQCError(UserError):
    """A per-frame check failed; the message names the frame and the ``--box-at`` that fixes it."""

    def __init__(self, message: str, frame: int, reason: str, picture: Path):
        super().__init__(message)
        self.frame, self.reason, self.picture = frame, reason, picture


@dataclass
class PrepareResult:
    path: Path
    num_frames: int
    intrinsics: Intrinsics
    fps: float
    """frames processed per second (the whole loop: decoding, pose, object, writing)."""
    timings_ms: dict[str, float]
    qc_failed: dict[int, str]
    person_missing: list[int]
    resumed_from: int


def _box_json(mask: np.ndarray) -> str:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return "?"
    return f"{xs.min()},{ys.min()},{xs.max() - xs.min() + 1},{ys.max() - ys.min() + 1}"


def _refind_between_hands(rgb: np.ndarray, mask: np.ndarray, prob: np.ndarray, pose, prop: ObjectPropagator,
                          cfg: PrepareConfig) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:  # fmt: skip
    """When the propagated ``mask`` has lost the object (under ``lost_area`` of the keyframe's area),
    the box segmentation of a box of the keyframe mask's size between the hands, if plausible; with
    the box. None when the mask is fine, there is no such box, or its segmentation is implausible."""
    pc = cfg.propagation
    if prop.key_area == 0 or mask.sum() >= pc.lost_area * prop.key_area:
        return None
    box = hands_box(pose.landmarks, rgb.shape[:2], prop.key_size)
    if box is None:
        return None
    r = segment_box(rgb, box, prob, pose.landmarks, iterations=pc.init_iterations, person_threshold=pc.person_threshold,
                    min_fragment=pc.min_fragment)  # fmt: skip
    return None if r.flag or r.mask.sum() < pc.lost_area * prop.key_area else (r.mask, box)


def _hint_flag(h: Hint) -> str:
    return "--box-at" if h.box is not None else "--click"


def _model_name(segmenter: object) -> str:
    info = getattr(segmenter, "info", None) or {}
    v = info.get("mediapipe")
    if not v:
        return type(segmenter).__name__
    names = {0: "lite", 1: "full", 2: "heavy"}
    masks = "+".join(names.get(c, str(c)) for c in info.get("mask_models", [1]))
    return f"mediapipe {v} pose (full) with segmentation ({masks})"


def _hint_key(h: Hint) -> dict:
    d = h.to_json()
    if h.mask is not None:
        st = os.stat(h.mask)
        d["stamp"] = [st.st_size, st.st_mtime_ns]
    return d


class _State:
    """``<out>/.prepare/``: settings, hints, frames done, per-frame checks and landmarks so far."""

    def __init__(self, out: Path, settings: dict):
        self.dir = out / ".prepare"
        self.path = self.dir / "state.json"
        self.settings = settings
        self.old: dict | None = None
        if self.path.is_file():
            try:
                d = json.loads(self.path.read_text())
            except json.JSONDecodeError:
                d = None
            if isinstance(d, dict) and d.get("settings") == settings:
                self.old = d

    def start_frame(self, hints: dict[int, Hint]) -> int:
        if self.old is None:
            return 0
        old, new = self.old.get("hints", {}), {str(k): _hint_key(h) for k, h in hints.items()}
        changed = [int(k) for k in set(old) | set(new) if old.get(k) != new.get(k)]
        return min([*changed, int(self.old.get("done", 0))])

    def arrays(self) -> dict[str, np.ndarray]:
        p = self.dir / "partial.npz"
        if self.old is None or not p.is_file():
            return {}
        with np.load(p) as z:
            return {k: z[k] for k in z.files}

    def save(self, hints: dict[int, Hint], done: int, qc: dict, missing: list[int], arrays: dict[str, np.ndarray],
             complete: bool) -> None:  # fmt: skip
        write_npz_atomic(self.dir / "partial.npz", **{k: v[:done] for k, v in arrays.items()})
        write_json_atomic(self.path, {"version": STATE_VERSION, "settings": self.settings, "done": done,
                                      "complete": complete, "hints": {str(k): _hint_key(h) for k, h in hints.items()},
                                      "qc": {str(k): v for k, v in qc.items() if k < done},
                                      "person_missing": [m for m in missing if m < done]})  # fmt: skip


def prepare_video(
    video: str | os.PathLike,
    out: str | os.PathLike,
    *,
    box: str | None = None,
    box_at: tuple[str, ...] = (),
    mask: str | os.PathLike | None = None,
    click: tuple[str, ...] = (),
    K: object | None = None,
    calib: str | os.PathLike | None = None,
    checkerboard: str | os.PathLike | None = None,
    board: tuple[int, int] = (9, 6),
    exif_photo: str | os.PathLike | None = None,
    fov: float | None = None,
    fps: float | None = None,
    category: str = "unknown",
    config: PrepareConfig | None = None,
    segmenter: HumanSegmenter | None = None,
    progress: bool = True,
) -> PrepareResult:
    """Prepare ``video`` into the sequence folder ``out`` (see the module docstring). ``box`` /
    ``box_at`` / ``mask`` / ``click`` are the object hints (:mod:`intertrack.prepare.hints`); ``K`` ...
    ``fov`` the intrinsics sources (:mod:`intertrack.prepare.intrinsics`); ``segmenter``
    defaults to MediaPipe in the tool environment."""
    from tqdm import tqdm

    try:
        import cv2  # noqa: F401
    except ImportError:
        raise UserError("intertrack prepare needs OpenCV: pip install 'intertrack[video]' "
                        "(opencv-python-headless)") from None  # fmt: skip
    cfg = config or PrepareConfig()
    out = Path(out)
    src = FrameSource(video, fps=fps)
    W, H = src.width, src.height
    if box is None and mask is None:
        pic = grid_picture(next(iter(src)), out / ".prepare" / "frame_000000_grid.png")
        raise UserError(f"no object hint for frame 0: give --box x,y,w,h, a box around the object in the first frame "
                        f"in pixels of the {W}x{H} video (read it off {pic}, frame 0 with a pixel grid), "
                        "or --mask PATH, a mask image of it")  # fmt: skip
    hints = parse_hints(W, H, box=box, box_at=box_at, mask=mask, click=click)
    if src.exact_count and max(hints) >= len(src):
        raise UserError(f"{_hint_flag(hints[max(hints)])} {max(hints)}: the clip has {len(src)} frames (0-{len(src) - 1})")
    if segmenter is None:
        from intertrack.body.mediapipe_pose import PoseWorker

        segmenter = PoseWorker(min_detection_confidence=cfg.person_confidence,  # finds the tool environment now, or says how to make it
                               mask_models=person_mask_models(cfg.person_masks))  # fmt: skip
    refiner = None
    if cfg.learned_masks:
        from intertrack.prepare.masks_learned import MaskRefiner

        if cfg.masks_weights is None:
            raise UserError("--learned-masks needs --masks-weights FILE, a mask network trained by `intertrack train "
                            "masks` (none is packaged; docs/training.md)")  # fmt: skip
        try:
            refiner = MaskRefiner(cfg.masks_weights)
        except FileNotFoundError as e:
            raise UserError(f"--masks-weights: {e}; train one with `intertrack train masks` (docs/training.md)") from None
    intr = resolve_intrinsics(W, H, K=K, calib=calib, checkerboard=checkerboard, board=board, exif_photo=exif_photo, fov=fov)
    if intr.assumed:
        log.warning(assumed_warning(intr, W, H))
    pw, ph = processing_size(W, H, cfg.max_side)
    s = pw / W
    state = _State(out, {"video": str(Path(video).resolve()), "size": [W, H], "processing": [pw, ph],
                         "propagation": dataclasses.asdict(cfg.propagation),
                         "person_confidence": cfg.person_confidence, "person_occluders": cfg.person_occluders,
                         "person_masks": cfg.person_masks, "track_back": cfg.track_back,
                         "back_from_keyframes": cfg.back_from_keyframes,
                         "learned_masks": refiner.id if refiner is not None else None})  # fmt: skip
    start = state.start_frame(hints)
    prev_obj_full = None
    needs_prev = start not in hints or (hints[start].box is None and hints[start].mask is None)  # clicks alone
    if start > 0 and needs_prev:
        p = out / "frames" / f"{start - 1:06d}" / "object_mask.png"
        prev_obj_full = read_mask(p) if p.is_file() else None
        if prev_obj_full is None or not prev_obj_full.any():
            start = 0
    qc_failed: dict[int, str] = {}
    missing: list[int] = []
    cap = max(len(src), max(hints) + 1, 1)
    arrays = {"image": np.full((cap, 33, 4), np.nan, np.float32), "world": np.full((cap, 33, 4), np.nan, np.float32),
              "found": np.zeros(cap, bool)}
    arrays_pnp = {"R_world_to_cam": (3, 3), "t_hips_cam": (3,)}
    qc_all: dict[int, dict] = {}
    if start > 0:
        old = state.old or {}
        qc_all = {int(k): v for k, v in old.get("qc", {}).items() if int(k) < start}
        qc_failed = {k: v["reason"] for k, v in qc_all.items() if not v.get("ok", True)}
        missing = [m for m in old.get("person_missing", []) if m < start]
        for k, v in state.arrays().items():
            if k in arrays:
                n = min(start, len(v))
                arrays[k][:n] = v[:n]
        log.info("resuming at frame %d (frames before it are kept from the last run)", start)
    (out / "sequence.json").unlink(missing_ok=True)
    meta = SequenceMeta(fps=float(src.fps), width=W, height=H, K=intr.K.tolist(), num_frames=10**9, category=category,
                        object_id="unknown", body_model="none", source=f"video:{Path(video).name}")  # fmt: skip
    writer = SequenceWriter(out, meta)
    prop = ObjectPropagator(cfg.propagation)
    pool = ThreadPoolExecutor(max_workers=1)
    pending: deque[Future] = deque()
    times = {"pose_wait": 0.0, "object": 0.0, "masks": 0.0, "write_wait": 0.0}
    done = start
    prev_rgb = None
    bar = tqdm(total=len(src) or None, initial=start, unit="frame", desc="prepare", disable=not progress, leave=False)

    def grow(i: int) -> None:
        nonlocal arrays
        if i >= len(arrays["found"]):
            arrays = {k: np.concatenate([v, np.full((max(64, i), *v.shape[1:]), np.nan if v.dtype.kind == "f" else 0, v.dtype)])
                      for k, v in arrays.items()}  # fmt: skip

    t_loop = time.perf_counter()
    try:
        with segmenter as seg:
            frames = ((i, rgb) for i, rgb in enumerate(src) if i >= start - (prev_obj_full is not None))
            nxt = next(frames, None)
            if nxt is not None and nxt[0] < start:  # the frame before a resumed start: its accepted mask
                prev_rgb = nxt[1]
                prop.reset(resize_rgb(prev_rgb, (pw, ph)), resize_mask(prev_obj_full, (pw, ph)))
                nxt = next(frames, None)
            if nxt is not None:
                nxt = (nxt[0], nxt[1], resize_rgb(nxt[1], (pw, ph)))
                seg.submit(nxt[2])
            while nxt is not None:
                i, rgb, proc = nxt
                nxt = next(frames, None)
                if nxt is not None:
                    nxt = (nxt[0], nxt[1], resize_rgb(nxt[1], (pw, ph)))
                    seg.submit(nxt[2])
                t0 = time.perf_counter()
                pose = seg.result()
                t1 = time.perf_counter()
                prob = pose.prob.astype(np.float32) / 255.0
                qc = None
                if i in hints:
                    h = hints[i]
                    clicks = [(int(cx * s), int(cy * s), positive) for cx, cy, positive in h.clicks]
                    clicks = [(min(cx, pw - 1), min(cy, ph - 1), positive) for cx, cy, positive in clicks]
                    what = "--box" if i == 0 else f"--box-at {i}:"
                    if h.box is not None:
                        x, y, bw, bh = h.box
                        b = (int(x * s), int(y * s), max(4, round(bw * s)), max(4, round(bh * s)))
                        cut = functools.partial(segment_box, proc, b, prob, pose.landmarks if pose.found else None,
                                                iterations=cfg.propagation.init_iterations,
                                                person_threshold=cfg.propagation.person_threshold,
                                                min_fragment=cfg.propagation.min_fragment)  # fmt: skip
                        seg_r = cut(clicks=clicks)
                        m = seg_r.mask
                        if clicks:  # the clicks correct the box's own cut only where they ask
                            prior = cut().mask
                            m = local_click_edit(prior, m, clicks, click_reach(b)) if prior.any() else m
                        key_info = {"keyframe": seg_r.to_json(), "ok": not seg_r.flag, "reason": seg_r.flag}
                        where = f"{what} {x},{y},{bw},{bh}"
                    else:
                        if h.mask is not None:
                            m = resize_mask(load_mask_hint(Path(h.mask), W, H), (pw, ph))
                            if not m.any():
                                raise UserError(f"{h.mask}: the mask vanishes at the processing size {pw}x{ph}; "
                                                "raise --max-side or paint a larger mask")  # fmt: skip
                            where = f"--mask {h.mask}"
                        else:  # clicks alone: they correct the mask propagated to this frame
                            m, _ = prop.step(proc, prob, pose.landmarks if pose.found else None)
                            where = f"the mask propagated to frame {i}"
                        m = refine_with_clicks(proc, m, clicks) if clicks else m
                        fill = float(m.sum() / max(pw * ph, 1))
                        key_info = {"keyframe": {"method": "clicks" if clicks else "mask", "fill_of_frame": round(fill, 6)},
                                    "ok": bool(m.any()), "reason": "" if m.any() else "the clicks left no object"}  # fmt: skip
                    if not m.any():
                        raise UserError(f"frame {i}: no object mask from {where}: {key_info['reason']}; add "
                                        f"--click {i}:X,Y,+ on the object (pixels of the {W}x{H} video), or give "
                                        f"{what}X,Y,W,H tightly around the whole object, or --mask PATH")  # fmt: skip
                    obj_full = resize_mask(m, (W, H))
                    if h.mask is not None and not clicks:
                        obj_full = load_mask_hint(Path(h.mask), W, H)
                    if key_info["reason"]:
                        pic = keyframe_picture(state.dir / f"key_{i:06d}.png", i, rgb, obj_full, key_info["reason"],
                                               box=h.box, clicks=h.clicks)  # fmt: skip
                        log.warning("frame %d: the object mask from %s is doubtful: it %s. Look at %s (the mask in "
                                    "green over a pixel grid) and, if it is wrong, rerun adding --click %d:X,Y,+ on a "
                                    "missed part of the object or --click %d:X,Y,- on a wrongly included part "
                                    "(repeatable; the run restarts at frame %d)", i, where, key_info["reason"], pic, i, i, i)  # fmt: skip
                    qc_all[i] = key_info
                    lm = pose.landmarks if pose.found else None
                    if h.box is not None and not clicks:  # a box's cut takes the hands on the object too
                        m = prop.key_without_hands(proc, m, prob, lm)
                        obj_full = resize_mask(m, (W, H))
                    else:
                        prop.reset(proc, m, prob, lm)
                else:
                    m, qc = prop.step(proc, prob, pose.landmarks if pose.found else None)
                    refound = _refind_between_hands(proc, m, prob, pose, prop, cfg) if pose.found else None
                    if refound is not None:
                        m, b = refound
                        log.warning("frame %d: the object mask shrank under %.0f%% of the keyframe's (%s); the "
                                    "object was found again in a box between the hands (%s at the processing size)",
                                    i, 100 * cfg.propagation.lost_area, qc.reason or "no check failed", b)  # fmt: skip
                        prop.reset(proc, m, prob, pose.landmarks)
                    if not m.any():
                        m = prop.prev_mask
                    obj_full = resize_mask(m, (W, H))
                    qc_all[i] = qc.to_json() | ({"refound_between_hands": list(refound[1])} if refound is not None else {})
                t2 = time.perf_counter()
                prob_full = resize_prob(pose.prob, (W, H))
                human_full = (prob_full > 127) & ~obj_full
                if not pose.found or not human_full.any():
                    missing.append(i)
                grow(i)
                px = landmarks_to_pixels(pose, W, H)
                arrays["image"][i], arrays["world"][i], arrays["found"][i] = px, pose.world, pose.found
                t3 = time.perf_counter()
                if i in hints and not qc_all[i]["ok"]:
                    qc_failed[i] = qc_all[i]["reason"]
                if qc is not None and not qc.ok:
                    qc_failed[i] = qc.reason
                    if cfg.qc == "stop":
                        pic = qc_picture(state.dir / f"qc_{i:06d}.png", i, prev_rgb, prev_obj_full, rgb, obj_full,
                                         human_full, qc.reason)  # fmt: skip
                        for f in pending:
                            f.result()
                        pending.clear()
                        state.save(hints, i, qc_all, missing, arrays, complete=False)
                        raise PrepareQCError(
                            f"frame {i}: object mask check failed: {qc.reason}. See {pic}. Rerun the same command adding "
                            f"--box-at {i}:X,Y,W,H (a box around the object in frame {i}, in pixels of the {W}x{H} video; "
                            f"in frame {i - 1} it was {_box_json(prev_obj_full)}), or --click {i}:X,Y,+ on the object "
                            f"(and --click {i}:X,Y,- on what is not) to correct the propagated mask: frames 0-{i - 1} "
                            "are kept and the run restarts there. Or add --qc warn to go on regardless.", i, qc.reason,
                            pic)  # fmt: skip
                    log.warning("frame %d: object mask check failed: %s (going on: --qc warn)", i, qc.reason)
                while len(pending) >= 4:
                    pending.popleft().result()
                refine = (proc, prob, pose.landmarks, m) if cfg.person_occluders and pose.found else None
                learned = (refiner, prob_full) if refiner is not None else None
                pending.append(pool.submit(write_frame, writer, i, rgb, human_full, obj_full, refine, learned,
                                           (prob_path(out, i), pose.prob)))  # fmt: skip
                t4 = time.perf_counter()
                times["pose_wait"] += t1 - t0
                times["object"] += t2 - t1
                times["masks"] += t3 - t2
                times["write_wait"] += t4 - t3
                prev_rgb, prev_obj_full = rgb, obj_full
                done = i + 1
                bar.update(1)
            for f in pending:
                f.result()
            pending.clear()
    finally:
        bar.close()
        pool.shutdown(wait=True)
    elapsed = time.perf_counter() - t_loop
    n = done
    if n == 0:
        raise UserError(f"{video}: no frames were read")
    if max(hints) >= n:
        raise UserError(f"{_hint_flag(hints[max(hints)])} {max(hints)}: the clip has {n} frames (0-{n - 1})")
    found = [i for i in range(n) if i not in set(missing)]
    if missing and found and cfg.track_back:
        t_back = time.perf_counter()
        back = track_back(segmenter, out, missing, n, (pw, ph), arrays, cfg.person_occluders, refiner)
        times["track_back"] = time.perf_counter() - t_back
        elapsed += times["track_back"]
        if back:
            log.info("the pose model, run backwards, found the person in %d of the %d frames it had missed",
                     len(back), len(set(missing)))  # fmt: skip
        missing = [m for m in missing if m not in set(back)]
        found = [i for i in range(n) if i not in set(missing)]
    if cfg.back_from_keyframes and len(hints) > 1:
        t_back = time.perf_counter()
        changed = back_from_keyframes(out, list(hints), start, n, (pw, ph), arrays, cfg.propagation,
                                      cfg.person_occluders, refiner)  # fmt: skip
        times["back_from_keyframes"] = time.perf_counter() - t_back
        elapsed += times["back_from_keyframes"]
        for i, q in changed.items():
            qc_all[i] = q
            qc_failed.pop(i, None)
        if changed:
            log.info("the object mask, carried backwards from the later keyframes, replaced %d earlier frames' (%s)",
                     len(changed), ", ".join(map(str, sorted(changed)[:10])) + (" ..." if len(changed) > 10 else ""))  # fmt: skip
    if not found:
        raise UserError(f"{video}: the pose model found no person in any of the {n} frames (too small, cropped, "
                        "or hidden?); the tracker needs the person visible")  # fmt: skip
    if missing:
        log.warning("no person found in %d of %d frames (%s%s): their person masks are copied from the nearest frame "
                    "with one; check preview.png", len(missing), n, ", ".join(map(str, missing[:10])),
                    " ..." if len(missing) > 10 else "")  # fmt: skip
        arr = np.asarray(found)
        for i in sorted(set(missing)):
            j = int(arr[np.argmin(np.abs(arr - i))])
            d = out / "frames"
            hm = read_mask(d / f"{j:06d}" / "human_mask.png") & ~read_mask(d / f"{i:06d}" / "object_mask.png")
            write_png_atomic(d / f"{i:06d}" / "human_mask.png", np.where(hm, 255, 0).astype(np.uint8))
    frames_done = n - start
    fps_run = frames_done / elapsed if frames_done and elapsed > 0 else 0.0
    timings = {k: 1000 * v / max(frames_done, 1) for k, v in times.items()}
    timings["total"] = 1000 * elapsed / max(frames_done, 1)
    arrays = {k: v[:n] for k, v in arrays.items()}
    arrays.update({k: np.full((n, *shape), np.nan, np.float32) for k, shape in arrays_pnp.items()})
    for i in np.flatnonzero(arrays["found"]):  # with the final K (a rerun may change it)
        arrays["R_world_to_cam"][i], arrays["t_hips_cam"][i] = pnp_hips(arrays["image"][i], arrays["world"][i], intr.K)
    write_npz_atomic(out / "pose" / "mediapipe.npz", **arrays, names=np.array(LANDMARK_NAMES),
                     K=np.asarray(intr.K, np.float32))  # fmt: skip
    meta.num_frames = n
    meta.extra = {
        "intrinsics": intr.to_json(),
        "prepare": {
            "video": str(video),
            "processing_size": [pw, ph],
            "hints": {str(k): h.to_json() for k, h in hints.items()},
            "qc_failed": {str(k): v for k, v in sorted(qc_failed.items())},
            "keyframes": {str(k): qc_all[k]["keyframe"] for k in sorted(hints) if "keyframe" in qc_all.get(k, {})},
            "person_missing": sorted(set(missing)),
            "human_model": _model_name(segmenter),
            "mask_network": refiner.path.name if refiner is not None else None,
            "landmarks": "pose/mediapipe.npz",
        },
    }
    writer.finish()
    state.save(hints, n, qc_all, missing, arrays, complete=True)
    contact_sheet(out, num=cfg.preview_frames)
    return PrepareResult(out, n, intr, fps_run, timings, dict(sorted(qc_failed.items())), sorted(set(missing)), start)
