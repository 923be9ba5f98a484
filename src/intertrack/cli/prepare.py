"""``intertrack prepare``: an own video into a sequence that ``intertrack track`` reads."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import tyro

from intertrack.cli.common import save_config
from intertrack.errors import UserError
from intertrack.models.training import LoopConfig
from intertrack.prepare.masks_train import MaskTrainConfig

__all__ = ["prepare", "train_masks"]


def prepare(
    video: tyro.conf.Positional[Path | None] = None,
    out: Path | None = None,
    box: str | None = None,
    box_at: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
    mask: Path | None = None,
    click: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
    K: Annotated[str | None, tyro.conf.arg(name="K")] = None,
    calib: Path | None = None,
    checkerboard: Path | None = None,
    board: str = "9x6",
    exif_photo: Path | None = None,
    fov: float | None = None,
    fps: float | None = None,
    category: str = "unknown",
    max_side: int = 640,
    qc: Literal["stop", "warn"] = "stop",
    preview_frames: int = 8,
    person_confidence: float = 0.1,
    person_occluders: bool = True,
    person_masks: Literal["full", "full+heavy"] = "full+heavy",
    track_back: bool = True,
    back_from_keyframes: bool = True,
    hands_to_person: bool = True,
    learned_masks: bool = False,
    masks_weights: Path | None = None,
    interactive: bool = False,
    port: int = 0,
    setup: bool = False,
    python: Path | None = None,
) -> None:
    """Turn a video into an intertrack sequence: per-frame person and object masks from one box on
    the first frame, intrinsics with their provenance, body landmarks; then a contact sheet
    (OUT/preview.png). Nothing is downloaded; the person masks need the one-time `--setup`.

    Args:
        video: video file (.mp4, .mov, ...), folder of frames, or a quoted image pattern ("f/*.jpg").
        out: output sequence folder (rerunning into it resumes: frames before a changed keyframe are kept).
        box: x,y,w,h of a box around the object in frame 0, in pixels of the full-size video.
        box_at: FRAME:x,y,w,h, a new box on a later frame (repeatable), e.g. where a check stopped.
        mask: an object mask image for frame 0 (white object on black) instead of --box.
        click: FRAME:x,y[,+|-], a point on the object (+, the default) or on something wrongly in
            its mask (-) in that frame (repeatable): the clicks constrain the mask there and the
            propagation restarts from it.
        K: intrinsics "fx,fy,cx,cy" in pixels (or a .json/.txt/.npy file with the 3x3 matrix).
        calib: calibration file (our K.json, OpenCV .yml/.xml with camera_matrix, .npy, .txt).
        checkerboard: clip or frame folder of a checkerboard filmed with the same camera and zoom.
        board: the checkerboard's inner corners, columns x rows.
        exif_photo: a photo taken with the same lens; its EXIF focal length gives K.
        fov: field of view in degrees across the long side, used when nothing better is given
            (default 60; an assumption: metric depth scales with its error).
        fps: frame rate (default: the video's, or 30 for frame folders).
        category: object category name recorded in sequence.json.
        max_side: processing size (long side in pixels); masks are written at full size.
        qc: on a failed object-mask check: stop with a message naming the frame and the --box-at
            that fixes it, or warn and go on.
        preview_frames: frames on the contact sheet.
        person_confidence: minimum person-detection confidence of the pose model (raise it if it
            finds a person where there is none).
        person_occluders: where the pose model calls a body part hidden away from the object,
            re-decide the person mask there by the frame's colours and edges (its mask spreads over
            a plant or furniture in front of the body), and drop the pixels it is unsure of that
            the frame's background colours explain better; --no-person-occluders keeps it as it is.
        person_masks: the pose models whose person probabilities make the person mask: "full"
            (MediaPipe's full model alone, whose landmarks are kept) or "full+heavy" (averaged with
            the heavy model, which --setup installs; person IoU 0.807 -> 0.818 on ten synthetic
            clips, about 1.5x the time a frame).
        track_back: where the pose model finds nobody, run it again backwards from the next frame
            where it found the person (it follows a person it has found into poses its detector
            misses); --no-track-back copies the nearest frame's mask instead.
        back_from_keyframes: carry the object mask of every later keyframe (--box-at, --click on a
            later frame) backwards too, over the frames before it, until it agrees with the mask
            carried forwards: a correction also fixes the frames where the error began;
            --no-back-from-keyframes corrects only from the keyframe on.
        hands_to_person: the hands in front of a held object go to the person by their skin colour
            (the face's, where it shows; docs/own-videos.md); --no-hands-to-person leaves them to
            the object's colour steps.
        learned_masks: decide every frame's person and object masks again with a mask network
            (--masks-weights; `intertrack train masks` trains one on synthetic clips prepared by
            the steps before it; none is packaged, docs/own-videos.md).
        masks_weights: the mask network's weights (with --learned-masks).
        interactive: after preparing, serve a page on 127.0.0.1 (the URL is printed) that shows
            every frame with its masks and takes clicks (shift-click or the toggle: negative); the
            clicks of a frame rerun the preparation as --click does, from that frame on; "done"
            ends the command and prints the --click flags that repeat the result. Implies --qc warn.
        port: with --interactive: the port to serve on (0: a free one).
        setup: create the mediapipe tool environment (one time; about 450 MB, under a minute from
            PyPI and, for the heavy pose model, the npm registry) and exit.
        python: with --setup: the interpreter to base the tool environment on (CPython 3.9-3.12).
    """
    import logging

    from intertrack.body.mediapipe_pose import setup_tool_env

    if setup:
        py = setup_tool_env(python)
        print(f"mediapipe tool environment ready: {py}")
        if video is None:
            return
    if video is None or out is None:
        raise UserError("give VIDEO and --out SEQ (or --setup to create the mediapipe tool environment)")
    try:
        cols, rows = (int(v) for v in board.lower().split("x"))
    except ValueError:
        raise UserError(f"--board {board!r}: expected COLUMNSxROWS of inner corners, e.g. 9x6") from None
    from intertrack.prepare.masks_object import PropagationConfig
    from intertrack.prepare.run import PrepareConfig, prepare_video

    inputs = dict(video=video, out=out, box=box, box_at=box_at, mask=mask, K=K, calib=calib, checkerboard=checkerboard,
                  board=board, exif_photo=exif_photo, fov=fov, fps=fps, category=category)  # fmt: skip
    settings = dict(max_side=max_side, qc=qc, preview_frames=preview_frames, person_confidence=person_confidence,
                    person_occluders=person_occluders, person_masks=person_masks, track_back=track_back,
                    back_from_keyframes=back_from_keyframes, learned_masks=learned_masks, masks_weights=masks_weights)  # fmt: skip
    save_config(out, "prepare", **inputs, click=click, **settings, hands_to_person=hands_to_person)
    prop = PropagationConfig() if hands_to_person else PropagationConfig(skin_margin=None)
    cfg = PrepareConfig(**(settings | {"qc": "warn" if interactive else qc}), propagation=prop)
    kwargs = dict(box=box, box_at=box_at, mask=mask, K=K, calib=calib, checkerboard=checkerboard, board=(cols, rows),
                  exif_photo=exif_photo, fov=fov, fps=fps, category=category, config=cfg)  # fmt: skip
    if interactive:
        from intertrack.prepare.interactive import PrepareServer

        if not 0 <= port <= 65535:
            raise UserError(f"--port {port}: expected 0-65535 (0: a free port)")
        server = PrepareServer(video, out, click=click, port=port, progress=False, **kwargs)  # binds the port first
        print(f"preparing {video}; then the page is at {server.url}", flush=True)
        r = server.prepare()
        print(f"open {server.url} to check the masks and click corrections ('done' there ends this command)", flush=True)
        server.serve()
        r, click = server.result, server.click_strings()
        save_config(out, "prepare", **inputs, click=click, **(settings | {"qc": "warn"}))
        if click:
            print("the same masks headless: the command without --interactive, with --qc warn and " + server.click_flags)
    else:
        r = prepare_video(video, out, click=click, progress=logging.getLogger().isEnabledFor(logging.INFO), **kwargs)
    flagged = f", {len(r.qc_failed)} frames failed a check" if r.qc_failed else ""
    missing = f", no person in {len(r.person_missing)}" if r.person_missing else ""
    print(f"wrote {out} ({r.num_frames} frames, {r.fps:.1f} frames/s, K from {r.intrinsics.source}{flagged}{missing}); "
          f"check {out / 'preview.png'}, then `intertrack track {out} --out RUN`")  # fmt: skip


def train_masks(cfg: Annotated["MaskTrainConfig", tyro.conf.arg(name="")],
                loop: Annotated["LoopConfig", tyro.conf.arg(name="")]) -> None:  # fmt: skip
    """Train the mask network of `intertrack prepare` (--learned-masks): every clip of the train split
    of a ProciGen-Video dataset is first prepared as a user's video would be (one box around the
    object in frame 0; its masks and the pose model's probabilities kept in <out>/train/prepared),
    then the network learns to turn those masks into the GT ones; held-out curve on the val split of
    --val-data. Resumable: rerun the same command (prepared clips, crops and <out>/checkpoint.pt are
    kept; --minutes stops early and saves). Data-parallel with `torchrun --nproc_per_node N
    --no-python intertrack train masks ...`. Writes <out>/masknet.safetensors (fp16 EMA weights)
    and <out>/log.jsonl. Needs the mediapipe tool environment (`intertrack prepare --setup`)."""
    from intertrack.prepare.masks_train import train_masks as run

    print(f"wrote {run(cfg, loop)}")
