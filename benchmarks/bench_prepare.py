"""`intertrack prepare` on ProciGen-Video sequences used as plain videos, and on real footage: a
failure analysis, step by step.

Test sequences: only rgb.png goes in, with one box on frame 0 (the GT object mask's box grown by
5% + 3 px, as a user would draw it; the object is at least half visible there in every test
sequence); the GT masks score the result. Per sequence and step:

- **keyframe**: the box segmentation of frame 0 (:func:`intertrack.prepare.masks_object.segment_box`):
  the alternative that made it, whether it was flagged, its IoU; the share of the box the GT object
  fills (thin and see-through objects fill little), the overlap of the object's and the surround's
  colour histograms (Bhattacharyya coefficient: 1 = the same colours), and the same keyframe on the
  frame turned grey;
- **propagation**: the mean object IoU over all frames, the last frame's, the first frame under
  0.5, the frames failing a check (and the first stop under ``--qc stop`` with ``--stops``);
- **person**: the pose model's own mask (probability > 0.5) and the final person mask (minus the
  object mask) against the GT person; the shares of the pose mask on neither the person nor the
  object (occluders, background), of the GT person it misses, and of the GT object it covers;
- **fails at**: the weakest step and the likeliest reason, from the numbers above.

``--alternatives`` adds a table: the keyframe IoU of each alternative of
:data:`~intertrack.prepare.masks_object.BOX_METHODS` alone and of the chain, in colour and grey:
what each alternative buys.

Real footage (``--real DIR``, default Debian's ``opencv-doc`` examples folder: OpenCV's sample data,
Apache-2.0 AND BSD-3-Clause): ``basketball1.png`` + ``basketball2.png`` (640x480 grey, a man catching
a basketball at chest height) as a two-frame clip with a tight 52x52 box and a looser 70x70 one
around the ball (and the tight one with one click on the ball in the second photo), scored against a disc fit by hand to the ball's outline in each photo (the fingers
in front of the ball count as ball); and frames 528-579 of ``vtest.avi`` (768x576, a man carrying a
leaflet; no GT: the checks that fire and the keyframe's flag).

Run: ``python benchmarks/bench_prepare.py --dataset DS/test [--per-category 1] [--alternatives]
[--stops] [--keep DIR] [--record]``; ``--keep DIR`` keeps each prepared clip and the pose model's
raw output (``pose_frames.npz``: probability, landmarks, found) for looking at. ``--record`` writes the means into docs/results.md (benchmarks/common.py).

``--clicks N`` adds a simulated user: up to N clicks a clip, one at a time, each on the worst
frame (frame 0 while its IoU is under 0.9) at the pixel deepest inside the largest wrong region
(positive on a missed part, negative on a wrongly taken one), kept only if the clip's mean object
IoU rises; the clip is rerun from the click's frame each time, as ``--click`` does for a user.

``--track RUNS`` goes on from the clip to the tracked result: each prepared sequence (the clip's
masks, the GT K) gets the GT of its source for scoring and is tracked by ``intertrack track``
(HDM points, all stages) into ``RUNS/<name>/prepared``; the source with its GT masks is tracked
into ``RUNS/<name>/gt-masks``. A second table gives F@1cm (normalized) of both: what the
front-end's masks cost the tracker.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from intertrack.prepare.hints import box_around
from intertrack.prepare.masks_human import RecordingSegmenter
from intertrack.prepare.revisit import mask_iou
from intertrack.prepare.run import PERSON_MASK_MODELS, PrepareConfig, person_mask_models

OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")
BALL_DISCS = {"basketball1.png": (151.0, 125.0, 29.5), "basketball2.png": (166.5, 110.5, 29.5)}
"""(x, y, radius) of the ball in each photo, fit by hand to its outline."""
VTEST = {"frames": (528, 580), "box": "360,485,32,25"}


PERSON_MASKS = PrepareConfig.person_masks
"""``--person-masks``: the pose models of the person masks (``PrepareConfig.person_masks``)."""


LEARNED_MASKS = PrepareConfig.learned_masks
"""``--learned-masks``: the mask network after the classical steps (``PrepareConfig.learned_masks``)."""


MASKS_WEIGHTS: Path | None = None
"""``--masks-weights``: the mask network's weights (``intertrack train masks``; with ``--learned-masks``)."""


BACK_FROM_KEYFRAMES = PrepareConfig.back_from_keyframes
"""``--no-back-from-keyframes``: clicks on a later frame correct only from there on."""


def _config(**kw) -> PrepareConfig:
    return PrepareConfig(person_masks=PERSON_MASKS, learned_masks=LEARNED_MASKS, masks_weights=MASKS_WEIGHTS,
                         back_from_keyframes=BACK_FROM_KEYFRAMES, **kw)  # fmt: skip


def _recording(confidence: float = 0.1, masks: str = PrepareConfig.person_masks):
    """The real pose worker, keeping each frame's :class:`~intertrack.body.mediapipe_pose.PoseFrame`."""
    from intertrack.body.mediapipe_pose import PoseWorker

    return RecordingSegmenter(PoseWorker(min_detection_confidence=confidence, mask_models=person_mask_models(masks)))


def _colour_overlap(rgb: np.ndarray, obj: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Bhattacharyya coefficient of the object's and the surround's (the box grown by half its size,
    minus the object) colour histograms, 8 bins a channel."""
    x, y, w, h = box
    m = max(w, h) // 2
    ring = np.zeros_like(obj)
    ring[max(0, y - m):y + h + m, max(0, x - m):x + w + m] = True
    ring &= ~obj
    q = (rgb // 32).astype(np.int32)
    idx = q[..., 0] * 64 + q[..., 1] * 8 + q[..., 2]
    a = np.bincount(idx[obj], minlength=512).astype(float)
    b = np.bincount(idx[ring], minlength=512).astype(float)
    return float(np.sqrt(a / max(a.sum(), 1) * b / max(b.sum(), 1)).sum())


def _grey(rgb: np.ndarray) -> np.ndarray:
    g = (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).round().astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def simulated_click(pred: np.ndarray, gt: np.ndarray) -> tuple[int, int, bool] | None:
    """Where a user would click to fix ``pred`` against ``gt``: the pixel deepest inside (farthest
    from its outline) the largest wrong region, positive where the object was missed, negative
    where something else was taken; None when nothing is wrong."""
    from scipy import ndimage

    best = None
    for wrong, positive in ((gt & ~pred, True), (pred & ~gt, False)):
        lab, n = ndimage.label(wrong)
        if not n:
            continue
        sizes = ndimage.sum(wrong, lab, range(1, n + 1))
        k = int(np.argmax(sizes)) + 1
        if best is None or sizes[k - 1] > best[0]:
            depth = ndimage.distance_transform_edt(lab == k)
            y, x = np.unravel_index(int(np.argmax(depth)), depth.shape)
            best = (sizes[k - 1], (int(x), int(y), positive))
    return None if best is None else best[1]


def _with_clicks(d: Path, gt, out: Path, boxs: str, args, ious: list[float]) -> tuple[list[float], list[str]]:
    """A user's clicks, one at a time up to ``--clicks``: each on the worst frame (frame 0 while the
    keyframe is under 0.9), at :func:`simulated_click`, kept only if the clip's mean object IoU
    rises (a user undoes a click that does not help). Returns the per-frame IoUs and the clicks."""
    from intertrack.data import read_sequence
    from intertrack.prepare.run import prepare_video

    clicks: list[str] = []
    for _ in range(args.clicks):
        f = 0 if ious[0] < 0.9 else int(np.argmin(ious))
        p = read_sequence(out, validate=False)
        c = simulated_click(p.frame(f).object_mask, gt.frame(f).object_mask)
        if c is None:
            break
        trial = [*clicks, f"{f}:{c[0]},{c[1]},{'+' if c[2] else '-'}"]
        dest = out.parent / f"clicks{len(trial)}"
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(out, dest)  # the run so far: the click's frame restarts it
        prepare_video(f"{d}/frames/*/rgb.png", dest, box=boxs, click=tuple(trial), fps=gt.meta.fps, progress=False,
                      K=gt.meta.K, config=_config(qc="warn", max_side=args.max_side))  # fmt: skip
        q = read_sequence(dest, validate=False)
        new = [mask_iou(q.frame(i).object_mask, gt.frame(i).object_mask) for i in range(len(gt))]
        if np.mean(new) <= np.mean(ious):
            break
        clicks, ious, out = trial, new, dest
    return ious, clicks


def _keyframe(rgb, box, pose, methods=None):
    from intertrack.prepare.masks_object import BOX_METHODS, segment_box

    prob = pose.prob.astype(np.float32) / 255.0 if pose is not None else None
    lm = pose.landmarks if pose is not None and pose.found else None
    return segment_box(rgb, box, prob, lm, methods=methods or BOX_METHODS)


def _why(row: dict) -> str:
    """The weakest step and its likeliest reason."""
    key, prop, raw = row["key_iou"], row["obj_iou"], row["pose_iou"]
    steps = []
    if key < 0.75:
        if row["gt_fill"] < 0.25:
            r = f"thin or see-through (the object fills {row['gt_fill']:.0%} of its box)"
        elif row["pose_on_obj"] > 0.3:
            r = f"the pose mask covers {row['pose_on_obj']:.0%} of the object"
        elif row["colour_overlap"] > 0.5:
            r = f"coloured like its surround (overlap {row['colour_overlap']:.2f})"
        else:
            r = "GrabCut's colour models"
        steps.append((key, f"keyframe ({row['key_method']}): {r}"))
    if prop < key - 0.1:
        lost = row["lost_at"]
        steps.append((prop, "propagation drifts" + (f" (IoU < 0.5 from frame {lost})" if lost is not None else "")))
    if row["person_iou"] < 0.8:
        if row["pose_extra"] > 0.2:
            r = f"{row['pose_extra']:.0%} of the pose mask on occluders or background"
        elif row["pose_missed"] > 0.2:
            r = f"the pose mask misses {row['pose_missed']:.0%} of the person"
        elif row["pose_on_obj"] > 0.3:
            r = f"the pose mask covers {row['pose_on_obj']:.0%} of the object, the object mask does not take it back"
        else:
            r = "pose mask coarse at the edges"
        steps.append((min(raw, row["person_iou"]), f"person: {r}"))
    if not steps:
        return "-"
    return "; ".join(t for _, t in sorted(steps))


def _run_sequence(d: Path, args, tmp: Path) -> dict:
    from intertrack.data import read_sequence
    from intertrack.prepare.frames import resize_mask, resize_prob
    from intertrack.prepare.run import PrepareQCError, prepare_video

    gt = read_sequence(d, validate=False)
    f0 = gt.frame(0)
    box = box_around(f0.object_mask)
    boxs = ",".join(map(str, box))
    out = tmp / d.name
    stop = "-"
    if args.stops:
        try:
            prepare_video(f"{d}/frames/*/rgb.png", out / "stop", box=boxs, fps=gt.meta.fps, progress=False, K=gt.meta.K,
                          config=_config(max_side=args.max_side))  # fmt: skip
        except PrepareQCError as e:
            stop = str(e.frame)
    seg = _recording(masks=PERSON_MASKS)
    t0 = time.perf_counter()
    r = prepare_video(f"{d}/frames/*/rgb.png", out / "warn", box=boxs, fps=gt.meta.fps, progress=False, K=gt.meta.K,
                      segmenter=seg, config=_config(qc="warn", max_side=args.max_side))  # fmt: skip
    wall = time.perf_counter() - t0
    p = read_sequence(out / "warn")
    W, H = gt.meta.width, gt.meta.height
    hi, oi, raw, extra, missed, on_obj = [], [], [], [], [], []
    for i in range(len(gt)):
        g, q = gt.frame(i), p.frame(i)
        hi.append(mask_iou(q.human_mask, g.human_mask))
        oi.append(mask_iou(q.object_mask, g.object_mask))
        pose = resize_prob(seg.frames[i].prob, (W, H)) > 127
        raw.append(mask_iou(pose, g.human_mask))
        extra.append((pose & ~g.human_mask & ~g.object_mask).sum() / max(pose.sum(), 1))
        missed.append((g.human_mask & ~pose).sum() / max(g.human_mask.sum(), 1))
        on_obj.append((pose & g.object_mask).sum() / max(g.object_mask.sum(), 1))
    info = p.meta.extra["prepare"]["keyframes"]["0"]
    # the keyframe alone, at the processing size (the clips are under 640 px: full size)
    pw, ph = p.meta.extra["prepare"]["processing_size"]
    assert (pw, ph) == (W, H), "the analysis keyframe runs at full size"
    key_grey = _keyframe(_grey(f0.rgb), box, seg.frames[0])
    lost = next((i for i, v in enumerate(oi) if v < 0.5), None)
    row = {"name": d.name, "category": gt.meta.category, "box": box, "key_method": info["method"], "key_flag": info["flag"],
           "key_iou": oi[0], "key_grey_iou": mask_iou(resize_mask(key_grey.mask, (W, H)), f0.object_mask),
           "key_grey_method": key_grey.method, "gt_fill": float(f0.object_mask.sum() / (box[2] * box[3])),
           "colour_overlap": _colour_overlap(f0.rgb, f0.object_mask, box), "obj_iou": float(np.mean(oi)),
           "obj_last": oi[-1], "lost_at": lost, "qc_failed": len(r.qc_failed), "stop": stop,
           "person_iou": float(np.mean(hi)), "pose_iou": float(np.mean(raw)), "pose_extra": float(np.mean(extra)),
           "pose_missed": float(np.mean(missed)), "pose_on_obj": float(np.mean(on_obj)), "fps": r.fps,
           "fps_startup": len(gt) / wall, "frames": len(gt)}  # fmt: skip
    if args.clicks:
        ci, row["clicks"] = _with_clicks(d, gt, out / "warn", boxs, args, oi)
        row["obj_iou_clicks"] = float(np.mean(ci))
    if args.alternatives:
        from intertrack.prepare.masks_object import BOX_METHODS

        alt = {}
        for kind, rgb in (("colour", f0.rgb), ("grey", _grey(f0.rgb))):
            for m in (*BOX_METHODS, "chain"):
                k = _keyframe(rgb, box, seg.frames[0], None if m == "chain" else (m,))
                alt[(kind, m)] = (mask_iou(k.mask, f0.object_mask), bool(k.flag), k.method)
        row["alternatives"] = alt
    if args.track:
        row["tracked"] = _track_both(d, out / "warn", args.track / d.name)
    if args.keep:  # the prepared clip and the pose model's raw output, for looking at
        dest = args.keep / d.name
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(out / "warn", dest)
        np.savez_compressed(dest / "pose_frames.npz", prob=np.stack([f.prob for f in seg.frames]),
                            landmarks=np.stack([f.landmarks for f in seg.frames]),
                            found=np.array([f.found for f in seg.frames]))  # fmt: skip
    return row


def _real_footage(folder: Path, tmp: Path, args) -> list[dict]:
    """The basketball photos as a two-frame clip (two boxes) and a stretch of vtest.avi."""
    from PIL import Image

    from intertrack.prepare.run import PrepareQCError, prepare_video

    rows = []
    photos = [folder / n for n in BALL_DISCS]
    if all(p.is_file() for p in photos):
        clip = tmp / "basketball"
        clip.mkdir(exist_ok=True)
        for k, p in enumerate(photos):
            Image.open(p).convert("RGB").save(clip / f"{k:02d}.png")
        yy, xx = np.mgrid[:480, :640]
        discs = [np.hypot(xx - cx, yy - cy) <= r for cx, cy, r in BALL_DISCS.values()]
        cx, cy, _ = BALL_DISCS["basketball1.png"]
        cx2, cy2, _ = BALL_DISCS["basketball2.png"]
        for side, click in ((52, ()), (70, ()), (52, (f"1:{cx2:.0f},{cy2:.0f}",))):
            box = f"{round(cx - side / 2)},{round(cy - side / 2)},{side},{side}"
            name = f"basketball, {side}x{side} box" + (f", --click {click[0]}" if click else "")
            t0 = time.perf_counter()
            try:
                r = prepare_video(clip, tmp / f"bb{side}{len(click)}", box=box, click=click, fov=60.0, progress=False,
                                  segmenter=_recording(masks=PERSON_MASKS), config=_config(qc="warn", max_side=args.max_side))  # fmt: skip
            except ValueError as e:
                rows.append({"name": name, "error": str(e)})
                continue
            from intertrack.data import read_sequence

            s = read_sequence(tmp / f"bb{side}{len(click)}")
            info = s.meta.extra["prepare"]
            ious = [mask_iou(s.frame(i).object_mask, discs[i]) for i in range(2)]
            rows.append({"name": name, "box": box, "key_method": info["keyframes"]["0"]["method"],
                         "key_flag": info["keyframes"]["0"]["flag"], "obj_ious": ious,
                         "qc_failed": len(r.qc_failed), "person_found": 2 - len(r.person_missing),
                         "fps": 2 / (time.perf_counter() - t0)})  # fmt: skip
    avi = folder / "vtest.avi"
    if avi.is_file():
        import cv2

        clip = tmp / "vtest"
        clip.mkdir(exist_ok=True)
        cap = cv2.VideoCapture(str(avi))
        a, b = VTEST["frames"]
        cap.set(cv2.CAP_PROP_POS_FRAMES, a)
        for k in range(b - a):
            ok, bgr = cap.read()
            if not ok:
                break
            cv2.imwrite(str(clip / f"{k:04d}.png"), bgr)
        cap.release()
        stop = "-"
        try:
            prepare_video(clip, tmp / "vt-stop", box=VTEST["box"], fov=60.0, fps=10.0, progress=False,
                          config=_config(max_side=args.max_side))  # fmt: skip
        except PrepareQCError as e:
            stop = str(e.frame)
        r = prepare_video(clip, tmp / "vt", box=VTEST["box"], fov=60.0, fps=10.0, progress=False,
                          config=_config(qc="warn", max_side=args.max_side))  # fmt: skip
        from intertrack.data import read_sequence

        info = read_sequence(tmp / "vt").meta.extra["prepare"]
        rows.append({"name": f"vtest.avi frames {a}-{b - 1}, box {VTEST['box']}", "key_method": info["keyframes"]["0"]["method"],
                     "key_flag": info["keyframes"]["0"]["flag"], "qc_failed": len(r.qc_failed), "stop": stop,
                     "frames": r.num_frames, "person_found": r.num_frames - len(r.person_missing), "fps": r.fps})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True, help="a folder of sequences (e.g. DS/test)")
    ap.add_argument("--per-category", type=int, default=1, help="sequences per category")
    ap.add_argument("--names", default=None, help="only these comma-separated sequence names")
    ap.add_argument("--max-side", type=int, default=640)
    ap.add_argument("--stops", action="store_true", help="also run with --qc stop: the first frame that stops")
    ap.add_argument("--alternatives", action="store_true", help="the keyframe IoU of each box alternative alone")
    ap.add_argument("--real", type=Path, default=OPENCV_DATA, help="folder with basketball1/2.png and vtest.avi")
    ap.add_argument("--record", action="store_true", help="write the means into docs/results.md")
    ap.add_argument("--keep", type=Path, default=None, help="keep each prepared clip and the raw pose output here")
    ap.add_argument("--track", type=Path, default=None, help="also track each prepared clip and its source into this folder")
    ap.add_argument("--person-masks", default=PrepareConfig.person_masks, choices=sorted(PERSON_MASK_MODELS),
                    help="the pose models of the person masks (prepare --person-masks)")
    ap.add_argument("--learned-masks", action="store_true", help="the mask network after the classical steps (prepare --learned-masks)")
    ap.add_argument("--masks-weights", type=Path, default=None, help="the mask network's weights (prepare --masks-weights)")
    ap.add_argument("--clicks", type=int, default=0, help="a simulated user's clicks per clip, at most (each kept if it helps)")
    ap.add_argument("--no-back-from-keyframes", action="store_true",
                    help="a click on a later frame corrects only from there on (prepare --no-back-from-keyframes)")
    args = ap.parse_args()
    global PERSON_MASKS, LEARNED_MASKS, MASKS_WEIGHTS, BACK_FROM_KEYFRAMES
    BACK_FROM_KEYFRAMES = not args.no_back_from_keyframes
    PERSON_MASKS = args.person_masks
    LEARNED_MASKS = args.learned_masks
    MASKS_WEIGHTS = args.masks_weights
    logging.basicConfig(level=logging.ERROR)
    from intertrack.data import read_sequence

    seqs, seen = [], defaultdict(int)
    for d in sorted(p for p in args.dataset.iterdir() if (p / "sequence.json").is_file()):
        cat = read_sequence(d, validate=False).meta.category
        if args.names and d.name not in args.names.split(","):
            continue
        if seen[cat] < args.per_category:
            seen[cat] += 1
            seqs.append(d)
    rows = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for d in seqs:
            rows.append(_run_sequence(d, args, Path(tmp)))
            print(f"{d.name}: done", file=sys.stderr, flush=True)
        real = _real_footage(args.real, Path(tmp), args) if args.real.is_dir() else []
    if not rows:
        return
    n_frames = sum(r["frames"] for r in rows)
    print("\nKeyframe (frame 0, box from the GT mask):\n")
    print("| sequence | method (flag) | object IoU | grey frame: IoU (method) | GT fill of box | colour overlap |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['key_method']}{' (flagged)' if r['key_flag'] else ''} | {r['key_iou']:.3f} | "
              f"{r['key_grey_iou']:.3f} ({r['key_grey_method']}) | {r['gt_fill']:.2f} | {r['colour_overlap']:.2f} |")  # fmt: skip
    print("\nPer step, all frames (`--qc warn`):\n")
    print("| sequence | keyframe object IoU | object IoU | last frame | under 0.5 from | frames failing a check | "
          "first stop | pose mask IoU | person IoU | pose on occluders/bg | person missed | object under pose | fails at | frames/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['key_iou']:.3f} | {r['obj_iou']:.3f} | {r['obj_last']:.3f} | "
              f"{'-' if r['lost_at'] is None else r['lost_at']} | {r['qc_failed']} | {r['stop']} | {r['pose_iou']:.3f} | "
              f"{r['person_iou']:.3f} | {r['pose_extra']:.0%} | {r['pose_missed']:.0%} | {r['pose_on_obj']:.0%} | "
              f"{_why(r)} | {r['fps']:.1f} ({r['fps_startup']:.1f} with start-up) |")  # fmt: skip
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("key_iou", "key_grey_iou", "obj_iou", "pose_iou", "person_iou", "fps")}
    print(f"| **mean of {len(rows)}** | **{mean['key_iou']:.3f}** | **{mean['obj_iou']:.3f}** | | | | | "
          f"{mean['pose_iou']:.3f} | **{mean['person_iou']:.3f}** | | | | | {mean['fps']:.1f} |")
    if args.clicks:
        print(f"\nWith a simulated user's clicks (at most {args.clicks} a clip, each kept only if it helps):\n")
        print("| sequence | object IoU, no click | with clicks | clicks |")
        print("|---|---|---|---|")
        for r in rows:
            print(f"| {r['name']} | {r['obj_iou']:.3f} | {r['obj_iou_clicks']:.3f} | {' '.join(r['clicks']) or '-'} |")
        print(f"| **mean of {len(rows)}** | **{mean['obj_iou']:.3f}** | **{np.mean([r['obj_iou_clicks'] for r in rows]):.3f}** | |")
    if args.alternatives:
        from intertrack.prepare.masks_object import BOX_METHODS

        cols = (*BOX_METHODS, "chain")
        print("\nKeyframe object IoU of each alternative alone (* flagged), colour / grey frame:\n")
        print("| sequence | " + " | ".join(cols) + " |")
        print("|---" * (len(cols) + 1) + "|")
        for r in [*rows, None]:
            if r is None:
                cells = [" / ".join(f"{np.mean([q['alternatives'][(k, m)][0] for q in rows]):.3f}" for k in ("colour", "grey")) for m in cols]
                print("| **mean** | " + " | ".join(cells) + " |")
                break
            alt = r["alternatives"]
            cells = [" / ".join(f"{alt[(k, m)][0]:.2f}{'*' if alt[(k, m)][1] else ''}" for k in ("colour", "grey")) for m in cols]
            print(f"| {r['name']} | " + " | ".join(cells) + " |")
    if real:
        print("\nReal footage (OpenCV's sample data, Apache-2.0 AND BSD-3-Clause):\n")
        print("| clip | keyframe method | flag | object IoU per frame (hand-fit disc) | frames failing a check | first stop | person found | frames/s |")
        print("|---|---|---|---|---|---|---|---|")
        for r in real:
            if "error" in r:
                print(f"| {r['name']} | dead end: {r['error']} | | | | | | |")
                continue
            ious = " / ".join(f"{v:.3f}" for v in r["obj_ious"]) if "obj_ious" in r else "no GT"
            print(f"| {r['name']} | {r['key_method']} | {r['key_flag'][:80] or '-'} | {ious} | {r['qc_failed']} | "
                  f"{r.get('stop', '-')} | {r['person_found']} | {r['fps']:.1f} |")  # fmt: skip
    tracked = [(r["name"], *r["tracked"]) for r in rows if "tracked" in r]
    if tracked:
        print("\nTracked (HDM points, all stages; F@1cm normalized, human / object / combined):\n")
        print("| sequence | GT masks: per-frame | GT masks: tracked | prepared: per-frame | prepared: tracked |")
        print("|---|---|---|---|---|")
        mean_t = ("**mean**", *(np.mean([t[k] for t in tracked], 0) for k in (1, 2)))
        for name, g, p in [*tracked, mean_t]:
            print(f"| {name} | " + " | ".join("/".join(f"{x:.3f}" for x in v) for v in (g[:3], g[3:], p[:3], p[3:])) + " |")
    if args.record:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from common import record

        bb = " / ".join(f"{r['name'].split(', ', 1)[1]} {np.mean(r['obj_ious']):.2f}" for r in real if "obj_ious" in r)
        ms = 1000 * (time.perf_counter() - t_all) / max(n_frames, 1)
        record([("prepare (ms per frame, whole benchmark)",
                 f"{len(rows)} seqs of {args.dataset.name}, one box{', learned masks' if args.learned_masks else ''}: person {mean['person_iou']:.3f} / object "
                 f"{mean['obj_iou']:.3f}, keyframe {mean['key_iou']:.3f} (grey {mean['key_grey_iou']:.3f}), "
                 f"{mean['fps']:.1f} frames/s"
                 + (f"; object with at most {args.clicks} clicks{'' if BACK_FROM_KEYFRAMES else ' (no back pass)'} "
                    f"{np.mean([r['obj_iou_clicks'] for r in rows]):.3f}" if args.clicks else "")
                 + (f"; basketball photos {bb}" if bb else ""), ms, None)])  # fmt: skip


def _scores(metrics: dict) -> np.ndarray:
    """(input human, object, combined, tracked human, object, combined) F@1cm, normalized."""
    return np.array([metrics[run]["normalized"][part]["fscore@0.01"] for run in ("input_points", "tracked")
                     for part in ("human", "object", "combined")])  # fmt: skip


def _track_both(source: Path, prepared: Path, runs: Path) -> tuple[np.ndarray, np.ndarray]:
    """Track the source (GT masks) and the prepared clip (its own masks, the source's GT copied in
    for scoring); their F-scores."""
    from intertrack.pipeline import TrackConfig, run_track

    seq = runs / "prepared-seq"
    if seq.exists():
        shutil.rmtree(seq)
    shutil.copytree(prepared, seq)
    shutil.copytree(source / "gt", seq / "gt")
    meta = json.loads((seq / "sequence.json").read_text())
    meta["body_model"] = json.loads((source / "sequence.json").read_text()).get("body_model", "anny")
    (seq / "sequence.json").write_text(json.dumps(meta, indent=1))
    cfg = TrackConfig(overlay=False, recording=False, protocols=("normalized",))
    return (_scores(run_track(source, runs / "gt-masks", cfg)), _scores(run_track(seq, runs / "prepared", cfg)))


if __name__ == "__main__":
    main()
