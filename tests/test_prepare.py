"""`intertrack prepare` without the mediapipe tool environment: intrinsics sources and their
provenance, hints and their errors, object-mask propagation and its checks, resume from a keyframe,
the CLI's one-line errors. The person segmenter is a stand-in (tests/test_prepare_mediapipe.py
runs the real one)."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from intertrack.body.mediapipe_pose import PoseFrame
from intertrack.data import FormatError, read_sequence
from intertrack.prepare.hints import parse_box, parse_hints
from intertrack.prepare.intrinsics import (
    assumed_warning,
    calibrate_checkerboard,
    intrinsics_from_exif,
    intrinsics_from_file,
    intrinsics_prior,
    resolve_intrinsics,
)
from intertrack.prepare.masks_object import ObjectPropagator, segment_box, segment_from_box
from intertrack.prepare.run import PrepareConfig, PrepareQCError, prepare_video

cv2 = pytest.importorskip("cv2")

W, H = 160, 120


class FakeSegmenter:
    """Person = a fixed rectangle; landmarks: a random point cloud
    seen from 3 m."""

    def __init__(self, box=(10, 20, 30, 90)):
        self.box, self.queue, self.info = box, [], {"fake": True}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def submit(self, rgb):
        h, w = rgb.shape[:2]
        prob = np.zeros((h, w), np.uint8)
        x, y, bw, bh = (round(v * w / W) for v in self.box)
        prob[y:y + bh, x:x + bw] = 255
        world = np.ones((33, 4), np.float32)  # hip-centred metres, seen from 3 m by fx = fy = 150
        world[:, :3] = np.random.default_rng(1).uniform(-0.5, 0.5, (33, 3))
        lm = np.ones((33, 5), np.float32)
        lm[:, 0] = (150 * world[:, 0] / (world[:, 2] + 3) + 80) / W
        lm[:, 1] = (150 * world[:, 1] / (world[:, 2] + 3) + 60) / H
        self.queue.append(PoseFrame(True, prob, lm, world))

    def result(self):
        return self.queue.pop(0)


def _background(seed=0):
    rng = np.random.default_rng(seed)
    bg = rng.integers(0, 256, (H // 8, W // 8, 3)).astype(np.uint8)
    bg = cv2.resize(bg, (W, H), interpolation=cv2.INTER_CUBIC)
    return np.clip(bg.astype(int) // 2 + 60 + rng.integers(-6, 7, (H, W, 3)), 0, 255).astype(np.uint8)


def _clip(folder, n=8, jump_at=None, vanish_at=None):
    """A textured background, a grey 'person' rectangle, and a saturated patterned square moving
    right 2 px a frame (jumping far at ``jump_at``, gone from ``vanish_at``). Returns GT masks."""
    folder.mkdir(parents=True, exist_ok=True)
    gts = []
    for i in range(n):
        im = _background().copy()
        im[20:110, 10:40] = (128, 128, 128)
        x = 70 + 2 * i + (60 if jump_at is not None and i >= jump_at else 0)
        gt = np.zeros((H, W), bool)
        if vanish_at is None or i < vanish_at:
            x0, x1 = min(x, W - 1), min(x + 30, W)
            yy, xx = np.mgrid[40:70, x0:x1]
            im[40:70, x0:x1] = np.where(((yy // 5 + xx // 5) % 2 == 0)[..., None], (230, 30, 30), (250, 200, 20))
            gt[40:70, x0:x1] = True
        Image.fromarray(im).save(folder / f"{i:04d}.png")
        gts.append(gt)
    return gts


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


# ---------------------------------------------------------------- intrinsics


def _render_board(K, R, t, cols, rows, square, size):
    """A checkerboard (cols x rows inner corners) rendered through K, [R|t] by a homography."""
    n_x, n_y, px = cols + 1, rows + 1, 20
    tex = np.kron((np.indices((n_y, n_x)).sum(0) % 2) * 255, np.ones((px, px))).astype(np.uint8)
    tex = np.pad(tex, px, constant_values=255)
    # texture pixel (u, v) -> board point ((u - px) / px - 1, ...) * square (first inner corner at the origin)
    A = np.array([[square / px, 0, -(px + px) * square / px], [0, square / px, -(px + px) * square / px], [0, 0, 1]])
    Hm = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    img = cv2.warpPerspective(tex, Hm, size, flags=cv2.INTER_AREA, borderValue=128)
    return np.repeat(img[..., None], 3, axis=2)


def test_checkerboard_calibration_recovers_K(tmp_path):
    K = np.array([[520.0, 0, 330.0], [0, 520.0, 235.0], [0, 0, 1]])
    rng = np.random.default_rng(0)
    folder = tmp_path / "board"
    folder.mkdir()
    for k in range(10):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2)])
        R = cv2.Rodrigues(rvec)[0]
        t = np.array([-0.1 + rng.uniform(-0.03, 0.03), -0.07 + rng.uniform(-0.03, 0.03), rng.uniform(0.45, 0.6)])
        Image.fromarray(_render_board(K, R, t, 9, 6, 0.025, (640, 480))).save(folder / f"{k:02d}.png")
    intr = calibrate_checkerboard(folder, (9, 6), 1280, 960)  # the video: same camera at twice the size
    assert intr.source == "checkerboard" and not intr.assumed and intr.extra["views"] >= 8
    assert intr.K[0, 0] == pytest.approx(2 * 520.0, rel=0.01) and intr.K[1, 1] == pytest.approx(2 * 520.0, rel=0.01)
    assert intr.K[0, 2] == pytest.approx(2 * 330.0, abs=8) and intr.K[1, 2] == pytest.approx(2 * 235.0, abs=8)
    assert intr.extra["rms_px"] < 0.5 and "rescaled from 640x480" in intr.detail
    with pytest.raises(FormatError, match="found the 7x5 checkerboard in 0 of"):
        calibrate_checkerboard(folder, (7, 5), 640, 480)


def test_exif_round_trip(tmp_path):
    photo = tmp_path / "photo.jpg"
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 26  # FocalLengthIn35mmFilm
    Image.new("RGB", (400, 300), (90, 90, 90)).save(photo, exif=exif)
    intr = intrinsics_from_exif(photo, 1920, 1440)
    f_photo = 26 * 500 / 43.27  # f35 * diagonal / 43.27 mm
    assert intr.source == "exif" and intr.K[0, 0] == pytest.approx(f_photo * 1920 / 400, rel=1e-6)
    assert intr.K[0, 2] == 960 and intr.K[1, 2] == 720
    assert intr.extra["fov_long_side_deg"] == pytest.approx(2 * math.degrees(math.atan(200 / f_photo)), rel=1e-6)
    # FocalLength + focal-plane resolution when the 35 mm equivalent is missing
    exif2 = Image.Exif()
    ifd = exif2.get_ifd(0x8769)
    ifd[0x920A], ifd[0xA20E], ifd[0xA210] = 4.0, 100.0, 4  # 4 mm lens, 100 px/mm
    Image.new("RGB", (400, 300)).save(tmp_path / "p2.jpg", exif=exif2)
    assert intrinsics_from_exif(tmp_path / "p2.jpg", 400, 300).K[0, 0] == pytest.approx(400.0)
    Image.new("RGB", (40, 30)).save(tmp_path / "bare.jpg")
    with pytest.raises(FormatError, match="no FocalLengthIn35mmFilm"):
        intrinsics_from_exif(tmp_path / "bare.jpg", 40, 30)


def test_prior_and_its_warning():
    intr = intrinsics_prior(1920, 1080)
    f = 960 / math.tan(math.radians(30))
    assert intr.assumed and intr.source == "prior" and intr.K[0, 0] == pytest.approx(f) and intr.K[1, 2] == 540
    portrait = intrinsics_prior(1080, 1920)  # across the long side, whatever the orientation
    assert portrait.K[0, 0] == pytest.approx(f)
    msg = assumed_warning(intr, 1920, 1080)
    assert "depth" in msg and "x1.8" in msg and "--K" in msg
    with pytest.raises(ValueError, match="between 1 and 179"):
        intrinsics_prior(100, 100, 200.0)


def test_calibration_files_and_precedence(tmp_path):
    K = np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]])
    fs = cv2.FileStorage(str(tmp_path / "cam.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", K)
    fs.release()
    intr = intrinsics_from_file(tmp_path / "cam.yml", 640, 360)
    assert intr.source == "calibration-file" and np.allclose(intr.K, np.diag([0.5, 0.5, 1]) @ K)
    (tmp_path / "K.json").write_text(json.dumps({"K": K.tolist(), "width": 1280, "height": 720}))
    assert np.allclose(intrinsics_from_file(tmp_path / "K.json", 1280, 720).K, K)
    with pytest.raises(FormatError, match="another aspect ratio"):
        intrinsics_from_file(tmp_path / "K.json", 1000, 1000)
    # --K wins over the others; the prior only when nothing is given
    r = resolve_intrinsics(1280, 720, K="700,700,640,360", calib=tmp_path / "K.json", fov=50.0)
    assert r.source == "K" and r.K[0, 0] == 700
    assert resolve_intrinsics(1280, 720, calib=tmp_path / "K.json").source == "calibration-file"
    assert resolve_intrinsics(1280, 720).source == "prior"


# ---------------------------------------------------------------- hints


def test_box_checks():
    assert parse_box("10,10,50,40", W, H) == (10, 10, 50, 40)
    assert parse_box("150,10,20,40", W, H) == (150, 10, 10, 40)  # a little past the edge: clipped
    with pytest.raises(ValueError, match="outside the 160x120 frame"):
        parse_box("500,10,50,40", W, H)
    with pytest.raises(ValueError, match="mostly outside"):
        parse_box("140,100,50,40", W, H)
    with pytest.raises(ValueError, match="x,y,w,h"):
        parse_box("10,10,50", W, H)
    with pytest.raises(ValueError, match="no object hint for frame 0"):
        parse_hints(W, H, box_at=("3:10,10,20,20",))
    with pytest.raises(ValueError, match="FRAME:x,y,w,h"):
        parse_hints(W, H, box="1,1,20,20", box_at=("10,10,20,20",))


# ---------------------------------------------------------------- masks


def test_grabcut_and_propagation_follow_the_object(tmp_path):
    gts = _clip(tmp_path / "c", n=10)
    frames = [np.asarray(Image.open(p)) for p in sorted((tmp_path / "c").glob("*.png"))]
    m = segment_from_box(frames[0], (66, 36, 38, 38))
    assert _iou(m, gts[0]) > 0.95
    # a pose mask spread over the whole held object says nothing about it
    assert _iou(segment_from_box(frames[0], (66, 36, 38, 38), np.ones((H, W), np.float32)), gts[0]) > 0.95
    # a person dressed in the object's colours beside it, the pose mask over most of the object
    # (under 60% of the box): as probable background it takes the object's colours with it, and
    # GrabCut keeps nothing; the retry without it keeps the object
    im = frames[0].copy()
    yy, xx = np.mgrid[20:110, 10:60]
    im[20:110, 10:60] = np.where(((yy // 5 + xx // 5) % 2 == 0)[..., None], (230, 30, 30), (250, 200, 20))
    person = np.zeros((H, W), np.float32)
    person[20:110, 10:60] = person[40:70, 70:95] = 1.0
    first = segment_box(im, (66, 36, 38, 38), person, methods=("colour",))
    assert _iou(first.mask, gts[0]) < 0.5 and first.flag
    r = segment_box(im, (66, 36, 38, 38), person)
    assert r.method == "colour-no-person" and not r.flag and _iou(r.mask, gts[0]) > 0.95
    prop = ObjectPropagator()
    prop.reset(frames[0], m)
    for f, gt in zip(frames[1:], gts[1:], strict=True):
        m, qc = prop.step(f)
        assert qc.ok, qc.reason
        assert _iou(m, gt) > 0.9


def _leg_frame(x):
    """A still green object and a red 'leg' (a pose mask 5 px wider) at column ``x``, in front of
    it; returns the frame, the object's visible GT, the leg and the pose probability."""
    im = _background().copy()
    yy, xx = np.mgrid[40:80, 70:105]
    im[40:80, 70:105] = np.where(((yy // 5 + xx // 5) % 2 == 0)[..., None], (30, 170, 40), (60, 210, 70))
    leg = np.zeros((H, W), bool)
    leg[20:115, x:x + 14] = True
    yy, xx = np.mgrid[20:115, x:x + 14]
    im[leg] = np.where(((yy // 4) % 2 == 0)[..., None], (200, 60, 60), (170, 40, 50)).reshape(-1, 3)
    gt = np.zeros((H, W), bool)
    gt[40:80, 70:105] = True
    prob = np.zeros((H, W), np.float32)
    prob[16:119, max(0, x - 5):x + 19] = 1.0
    return im, gt & ~leg, leg, prob


@pytest.mark.parametrize("with_colours", [True, False])
def test_propagation_gives_a_leg_in_front_of_the_object_back_to_the_person(with_colours):
    """The keyframe's colour models (object; the pose mask off the object) give back to the person
    what a propagated mask took of a leg passing in front of the object: a mask carried onto the
    leg loses it in the next step. Without the person's colours (no pose mask at the keyframe) the
    leg's part under the warped mask's core stays sure object."""
    import cv2

    im0, gt0, _, p0 = _leg_frame(40)
    prop = ObjectPropagator()
    prop.reset(im0, gt0, p0 if with_colours else None)
    assert ("person" in prop.colours) == with_colours
    im1, gt1, leg1, p1 = _leg_frame(80)
    # the state a step that carried the mask onto the leg leaves: the leg's rows over the object included
    prop.prev_gray = cv2.cvtColor(im1, cv2.COLOR_RGB2GRAY)
    prop.prev_mask = gt1 | (leg1 & (np.arange(H)[:, None] >= 40) & (np.arange(H)[:, None] < 80))
    m, _ = prop.step(im1, p1)
    if with_colours:
        assert not (m & leg1).any() and _iou(m, gt1) > 0.98
    else:
        assert (m & leg1).sum() > 300 and _iou(m, gt1) < 0.7
    # hands hold the object: near them the pose mask is not the person's, nothing is given back
    hands = np.full((33, 4), np.nan)
    hands[[15, 16, 17, 18, 19, 20, 21, 22], :2] = ((80 + 7) / W, 60 / H)
    prop.prev_gray, prop.prev_mask = cv2.cvtColor(im1, cv2.COLOR_RGB2GRAY), gt1 | (leg1 & (np.arange(H)[:, None] >= 40) & (np.arange(H)[:, None] < 80))
    m_hand, _ = prop.step(im1, p1, hands)
    if with_colours:
        assert (m_hand & leg1).sum() > (m & leg1).sum()


def test_a_lost_object_is_found_again_between_the_hands(tmp_path):
    """A held object that jumps 60 px between frames: the propagation loses it (its mask shrinks
    under a quarter of the keyframe's), and a box of the keyframe mask's size between the hand
    landmarks finds it again; without hands, or with the mask still whole, nothing is done."""
    from intertrack.prepare.masks_object import hands_box
    from intertrack.prepare.run import _refind_between_hands

    gts = _clip(tmp_path / "c", n=3, jump_at=1)
    frames = [np.asarray(Image.open(p)) for p in sorted((tmp_path / "c").glob("*.png"))]
    cfg = PrepareConfig()
    prop = ObjectPropagator(cfg.propagation)
    prop.reset(frames[0], gts[0])
    assert prop.key_area == gts[0].sum() and prop.key_size == (30, 30)
    m, _ = prop.step(frames[1])
    assert m.sum() < 0.25 * prop.key_area  # lost
    lm = np.full((33, 5), np.nan, np.float32)
    ys, xs = np.nonzero(gts[1])
    lm[[15, 16, 17, 18, 19, 20, 21, 22], 0] = (xs.mean() + np.array([-14, 14, -14, 14, -14, 14, -14, 14])) / W
    lm[[15, 16, 17, 18, 19, 20, 21, 22], 1] = ys.mean() / H
    pose = PoseFrame(True, np.zeros((H, W), np.uint8), lm, np.ones((33, 4), np.float32))
    found = _refind_between_hands(frames[1], m, np.zeros((H, W), np.float32), pose, prop, cfg)
    assert found is not None and _iou(found[0], gts[1]) > 0.9
    x, y, bw, bh = found[1]
    assert (bw, bh) == (30, 30) and x <= xs.min() + 2 and x + bw >= xs.max() - 2 and y <= ys.min() + 2
    # a whole mask is left alone; no hand landmarks: no box
    assert _refind_between_hands(frames[0], gts[0], np.zeros((H, W), np.float32), pose, prop, cfg) is None
    assert hands_box(np.full((33, 5), np.nan), (H, W), (30, 30)) is None
    # the box stays inside the frame, at most the frame's size
    lm[[15, 16, 17, 18, 19, 20, 21, 22], :2] = 0.99
    assert hands_box(lm, (H, W), (500, 20)) == (0, H - 20, W, 20)


def test_prepare_end_to_end_and_resume_from_a_keyframe(tmp_path):
    clip = tmp_path / "clip"
    gts = _clip(clip, n=8, jump_at=5)
    out = tmp_path / "seq"
    with pytest.raises(PrepareQCError) as e:
        prepare_video(clip, out, box="66,36,38,38", K="150,150,80,60", segmenter=FakeSegmenter(), progress=False)
    msg = str(e.value)
    assert e.value.frame == 5 and msg.startswith("frame 5: object mask check failed")
    assert "--box-at 5:X,Y,W,H" in msg and "frames 0-4 are kept" in msg and "--qc warn" in msg
    assert e.value.picture.is_file()
    assert not (out / "sequence.json").exists()  # unfinished
    # the fix the message names: a box on frame 5; frames 0-4 are kept
    r = prepare_video(clip, out, box="66,36,38,38", box_at=("5:126,36,34,38",), K="150,150,80,60",
                      segmenter=FakeSegmenter(), progress=False)  # fmt: skip
    assert r.resumed_from == 5 and r.num_frames == 8 and not r.qc_failed
    seq = read_sequence(out)  # validates
    assert seq.meta.extra["intrinsics"]["source"] == "K" and seq.meta.extra["intrinsics"]["assumed"] is False
    assert seq.meta.extra["prepare"]["hints"] == {"0": {"box": [66, 36, 38, 38]}, "5": {"box": [126, 36, 34, 38]}}
    for i in range(8):
        f = seq.frame(i)
        assert _iou(f.object_mask, gts[i]) > 0.9, i
        assert f.human_mask[60, 20] and not (f.human_mask & f.object_mask).any()
    pose = np.load(out / "pose" / "mediapipe.npz")
    assert pose["image"].shape == (8, 33, 4) and pose["found"].all()
    assert np.allclose(pose["t_hips_cam"], [0, 0, 3], atol=1e-3)  # PnP with the sequence's K
    assert (out / "preview.png").is_file()
    # unchanged rerun with another K: nothing recomputed, provenance updated
    r2 = prepare_video(clip, out, box="66,36,38,38", box_at=("5:126,36,34,38",), segmenter=FakeSegmenter(),
                       progress=False)  # fmt: skip
    assert r2.resumed_from == 8 and read_sequence(out).meta.extra["intrinsics"]["source"] == "prior"


def test_qc_warn_goes_on_and_records(tmp_path):
    clip = tmp_path / "clip"
    _clip(clip, n=6, vanish_at=3)
    r = prepare_video(clip, tmp_path / "seq", box="66,36,38,38", segmenter=FakeSegmenter(), progress=False,
                      config=PrepareConfig(qc="warn"))  # fmt: skip
    assert 3 in r.qc_failed
    meta = json.loads((tmp_path / "seq" / "sequence.json").read_text())
    assert "3" in meta["prepare"]["qc_failed"] and meta["intrinsics"]["assumed"] is True
    read_sequence(tmp_path / "seq")


def test_error_paths(tmp_path, caplog):
    clip = tmp_path / "clip"
    _clip(clip, n=2)
    with pytest.raises(ValueError, match="outside the 160x120 frame"):
        prepare_video(clip, tmp_path / "a", box="400,300,20,20", segmenter=FakeSegmenter(), progress=False)
    with pytest.raises(ValueError, match=r"no object hint for frame 0.*frame_000000_grid\.png"):
        prepare_video(clip, tmp_path / "a", segmenter=FakeSegmenter(), progress=False)
    assert (tmp_path / "a" / ".prepare" / "frame_000000_grid.png").is_file()
    # a box on a blank wall: no alternative separates anything; no dead end, but the keyframe is
    # flagged (saved with the masks, a picture to read click points off) and the warning names the fix
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(2):
        Image.new("RGB", (W, H), (128, 128, 128)).save(blank / f"{i}.png")
    with caplog.at_level(logging.WARNING, logger="intertrack.prepare.run"):
        r = prepare_video(blank, tmp_path / "b", box="66,36,38,38", segmenter=FakeSegmenter(), progress=False,
                          config=PrepareConfig(qc="warn"))  # fmt: skip
    assert "no alternative told the object apart" in r.qc_failed[0]
    warning = next(m for m in caplog.messages if m.startswith("frame 0: the object mask from --box 66,36,38,38"))
    assert "--click 0:X,Y,+" in warning and "key_000000.png" in warning
    assert (tmp_path / "b" / ".prepare" / "key_000000.png").is_file()
    info = read_sequence(tmp_path / "b").meta.extra["prepare"]
    assert "0" in info["qc_failed"] and info["keyframes"]["0"]["method"] == "ellipse"
    assert [t["method"] for t in info["keyframes"]["0"]["tried"]] == ["colour", "edges", "texture-core", "ellipse"]
    # negative clicks over the whole box leave nothing: the error names the frame and the flags
    with pytest.raises(ValueError, match=r"frame 0: no object mask from --box 66,36,38,38.*--click 0:X,Y,\+"):
        prepare_video(blank, tmp_path / "b2", box="66,36,38,38", click=tuple(f"0:{x},{y},-" for x in range(66, 106, 4)
                      for y in range(36, 76, 4)), segmenter=FakeSegmenter(), progress=False)  # fmt: skip
    Image.new("L", (W, H)).save(tmp_path / "empty.png")
    with pytest.raises(FormatError, match="the mask is empty"):
        prepare_video(clip, tmp_path / "c", mask=tmp_path / "empty.png", segmenter=FakeSegmenter(), progress=False)
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    with pytest.raises(FormatError, match="cannot decode this video"):
        prepare_video(bad, tmp_path / "d", box="1,1,20,20", segmenter=FakeSegmenter(), progress=False)
    with pytest.raises(ValueError, match="the clip has 2 frames"):
        prepare_video(clip, tmp_path / "e", box="66,36,38,38", box_at=("9:66,36,38,38",), segmenter=FakeSegmenter(),
                      progress=False)  # fmt: skip


def test_cli_errors_are_one_line(tmp_path, capsys, monkeypatch):
    from intertrack.cli.main import main

    monkeypatch.setenv("INTERTRACK_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("INTERTRACK_VIDEO_ENV", raising=False)
    clip = tmp_path / "clip"
    _clip(clip, n=2)
    assert main(["prepare", str(clip), "--out", str(tmp_path / "s"), "--box", "66,36,38,38", "--K", "150,150,80,60"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("intertrack: error:") and "intertrack prepare --setup" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert main(["prepare", str(tmp_path / "nothing.mp4"), "--out", str(tmp_path / "s2"), "--box", "1,1,9,9"]) == 2
    assert "no such video file" in capsys.readouterr().err


def test_video_file_input(tmp_path):
    import imageio.v3 as iio

    clip = tmp_path / "clip"
    gts = _clip(clip, n=6)
    frames = np.stack([np.asarray(Image.open(p)) for p in sorted(clip.glob("*.png"))])
    video = tmp_path / "clip.mp4"
    iio.imwrite(video, frames, fps=12, codec="libx264", quality=10, macro_block_size=8)
    r = prepare_video(video, tmp_path / "seq", box="66,36,38,38", K="150,150,80,60", segmenter=FakeSegmenter(),
                      progress=False)  # fmt: skip
    seq = read_sequence(tmp_path / "seq")
    assert r.num_frames == 6 and seq.meta.fps == pytest.approx(12) and (seq.meta.width, seq.meta.height) == (W, H)
    assert min(_iou(seq.frame(i).object_mask, gts[i]) for i in range(6)) > 0.85


# ---------------------------------------------------------------- box segmentation fallbacks and clicks

OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")


def _blotches(seed, lo=70, hi=170, cell=10):
    r = np.random.default_rng(seed)
    return cv2.resize(r.uniform(lo, hi, (H // cell + 1, W // cell + 1)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)


def _grey3(im):
    return np.repeat(np.clip(im, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def test_each_fallback_on_an_image_that_defeats_the_one_before():
    from intertrack.prepare.masks_object import BOX_METHODS

    yy, xx = np.mgrid[:H, :W]
    # grey disc whose inside has the background's tones, set off only by a dark outline: the colour
    # cut keeps the outline alone (a hollow ring, flagged); the watershed on edges finds the disc
    disc = np.hypot(xx - 80, yy - 60) <= 22
    im = _blotches(1)
    im[disc] = _blotches(2)[disc]
    im[disc & (np.hypot(xx - 80, yy - 60) > 20.5)] = 35
    box = (56, 36, 49, 49)
    colour = segment_box(_grey3(im), box, methods=("colour",))
    assert "hollow" in colour.flag and _iou(colour.mask, disc) < 0.3
    r = segment_box(_grey3(im), box)
    assert r.method == "edges" and not r.flag and _iou(r.mask, disc) > 0.8
    # a patch set apart only by its fine texture: colour and edges cut along no edge (flagged);
    # GrabCut on the feature image (local contrast) finds it
    sq = (abs(xx - 80) <= 18) & (abs(yy - 60) <= 18)
    im = _blotches(3, 90, 166, cell=12)
    im[sq] = (_blotches(4, 90, 166, cell=12) + np.where((yy // 2 + xx // 2) % 2 == 0, 25, -25))[sq]
    box = (60, 40, 41, 41)
    for m in ("colour", "edges"):
        assert "follows no edge" in segment_box(_grey3(im), box, methods=(m,)).flag
    r = segment_box(_grey3(im), box)
    assert r.method == "texture-core" and not r.flag and _iou(r.mask, sq) > 0.85
    assert [t["method"] for t in r.tried] == ["colour", "edges", "texture-core"]  # no person: no retry without it
    # a blank wall: the inscribed ellipse, always flagged
    r = segment_box(np.full((H, W, 3), 128, np.uint8), (66, 36, 38, 38))
    assert r.method == "ellipse" and "no alternative told the object apart" in r.flag
    assert r.mask.sum() == pytest.approx(np.pi * 19 * 19, rel=0.1) and r.mask.shape == (H, W)
    assert [t["method"] for t in r.tried] == [m for m in BOX_METHODS if m != "colour-no-person"]
    with pytest.raises(ValueError, match="unknown box method"):
        segment_box(np.full((H, W, 3), 128, np.uint8), (66, 36, 38, 38), methods=("magic",))


def test_fill_checks():
    from intertrack.prepare.masks_object import check_fill

    box = (10, 10, 40, 40)
    m = np.zeros((H, W), bool)
    assert check_fill(m, box) == (0.0, "found nothing")
    m[10:50, 10:50] = True
    fill, why = check_fill(m, box)
    assert fill == 1.0 and "fills 100% of the box" in why
    m[:] = False
    m[20:24, 20:24] = True
    assert "under 8%" in check_fill(m, box)[1]
    m[:] = False
    m[10:50, 28:34] = True  # a sliver: 15% of the box, 15% of its width
    assert check_fill(m, box)[1].startswith("spans 15% of the box's width")
    m[:] = False
    m[15:45, 15:45] = True
    assert check_fill(m, box) == (pytest.approx(900 / 1600), "")


@pytest.mark.skipif(not (OPENCV_DATA / "basketball1.png").is_file(), reason="needs Debian's opencv-doc (basketball1.png)")
def test_basketball_photo_with_a_tight_box():
    """OpenCV's grey basketball photo (opencv-doc; Apache-2.0 AND BSD-3-Clause), a 52x52 box inside
    the ball's outline: the colour cuts find nothing (the dead end this replaces); the chain gives a
    ball mask."""
    rgb = np.asarray(Image.open(OPENCV_DATA / "basketball1.png").convert("RGB"))
    yy, xx = np.mgrid[:480, :640]
    ball = np.hypot(xx - 151, yy - 125) <= 29.5  # fit by hand to the ball's outline
    box = (125, 99, 52, 52)
    assert not segment_box(rgb, box, methods=("colour", "colour-no-person")).mask.any()
    r = segment_box(rgb, box)
    assert r.method == "edges" and r.mask.any()
    assert _iou(r.mask, ball) > 0.6 and (r.mask & ~ball).sum() < 0.1 * r.mask.sum()


def test_click_parsing():
    from intertrack.prepare.hints import parse_click

    assert parse_click("3:10,20", W, H) == (3, 10, 20, True)
    assert parse_click("0: 10.4, 20 ,-", W, H) == (0, 10, 20, False)
    for bad in ("10,20", "x:1,2", "1:1", "1:1,2,*", "1:a,b"):
        with pytest.raises(ValueError, match=r"expected FRAME:x,y\[,\+\|-\]"):
            parse_click(bad, W, H)
    with pytest.raises(ValueError, match="outside the 160x120 frame"):
        parse_click("1:160,5", W, H)
    hints = parse_hints(W, H, box="66,36,38,38", click=("0:80,50", "0:70,40,-", "5:90,50"))
    assert hints[0].box == (66, 36, 38, 38) and hints[0].clicks == ((80, 50, True), (70, 40, False))
    assert hints[5].box is None and hints[5].mask is None and hints[5].clicks == ((90, 50, True),)
    assert hints[5].to_json() == {"clicks": [[90, 50, "+"]]}


def test_clicks_fix_a_wrong_mask():
    from intertrack.prepare.masks_object import refine_with_clicks

    frames = _clip_frames(1)
    gt = np.zeros((H, W), bool)
    gt[40:70, 70:100] = True
    # a distractor in the object's colours touching it: the box around both takes both
    im = frames[0].copy()
    im[40:70, 100:115] = (230, 30, 30)
    r = segment_box(im, (66, 36, 52, 38))
    assert r.mask[40:70, 100:115].mean() > 0.8
    fixed = segment_box(im, (66, 36, 52, 38), clicks=[(107, 55, False)])
    assert fixed.mask[40:70, 100:115].mean() < 0.1 and _iou(fixed.mask, gt) > 0.9
    # a mask that lost half the object: one positive click on the lost half brings it back
    half = gt.copy()
    half[:, 85:] = False
    assert _iou(refine_with_clicks(frames[0], half, [(92, 55, True)]), gt) > 0.9
    # a negative click on a wrongly included part takes it out
    grown = gt.copy()
    grown[40:70, 100:115] = True
    assert _iou(refine_with_clicks(im, grown, [(107, 55, False)]), gt) > 0.9
    with pytest.raises(ValueError, match="no object to refine"):
        refine_with_clicks(frames[0], np.zeros((H, W), bool), [(5, 5, False)])


def _clip_frames(n):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        _clip(Path(d), n=n)
        return [np.asarray(Image.open(p)) for p in sorted(Path(d).glob("*.png"))]


def test_click_on_a_later_frame_restarts_propagation_there(tmp_path):
    """The object jumps at frame 4 (the flow loses it); --click 4:x,y on its new place (and one off
    its old place) corrects the propagated mask there; frames 0-3 are kept from the first run."""
    gts = _clip(tmp_path / "c", n=7, jump_at=4)
    cfg = PrepareConfig(qc="warn")
    r = prepare_video(tmp_path / "c", tmp_path / "s", box="66,36,38,38", segmenter=FakeSegmenter(), progress=False, config=cfg)
    seq = read_sequence(tmp_path / "s")
    assert _iou(seq.frame(5).object_mask, gts[5]) < 0.5 and r.qc_failed
    before = [seq.frame(i).object_mask.copy() for i in range(4)]
    r = prepare_video(tmp_path / "c", tmp_path / "s", box="66,36,38,38", click=("4:143,55", "4:85,55,-"),
                      segmenter=FakeSegmenter(), progress=False, config=cfg)  # fmt: skip
    assert r.resumed_from == 4
    seq = read_sequence(tmp_path / "s")
    for i in range(4):
        assert (seq.frame(i).object_mask == before[i]).all()
    for i in range(4, 7):
        assert _iou(seq.frame(i).object_mask, gts[i]) > 0.8, i
    info = seq.meta.extra["prepare"]
    assert info["hints"]["4"] == {"clicks": [[143, 55, "+"], [85, 55, "-"]]} and info["keyframes"]["4"]["method"] == "clicks"


def test_a_later_keyframe_is_carried_backwards_until_the_forward_mask_agrees(tmp_path):
    """propagate_back from a right mask at frame 9: where the forward masks went wrong (from frame 3)
    it replaces them and stops where they agree again; where they are wrong all along, it replaces
    only the frames nearer to the later keyframe; a failed check stops it."""
    from intertrack.prepare.revisit import propagate_back

    gts = _clip(tmp_path / "c", n=10)
    frames = [np.asarray(Image.open(p)) for p in sorted((tmp_path / "c").glob("*.png"))]
    frame = lambda i: (frames[i], None, None)  # noqa: E731
    wrong = lambda i: np.roll(gts[i], 25, axis=0) | gts[i]  # noqa: E731  (drifted onto what is below the object)
    drifted = propagate_back(frame, lambda i: wrong(i) if i >= 3 else gts[i], 9, gts[9], 0)
    assert sorted(drifted) == [3, 4, 5, 6, 7, 8]
    for i, (m, qc) in drifted.items():
        assert qc.ok and _iou(m, gts[i]) > 0.9, i
    assert sorted(propagate_back(frame, wrong, 9, gts[9], 0)) == [5, 6, 7, 8]  # never agree: the nearer half
    assert propagate_back(frame, lambda i: gts[i], 9, gts[9], 0) == {}  # the forward masks were right
    assert propagate_back(frame, wrong, 9, gts[9], 8) == {}  # no frame between the keyframes
    # the object jumps between frames 6 and 7: going backwards, the step onto frame 6 fails its
    # checks and stops the pass there (not at the middle, 4.5)
    jump = _clip(tmp_path / "j", n=10, jump_at=7)
    frames_j = [np.asarray(Image.open(p)) for p in sorted((tmp_path / "j").glob("*.png"))]
    got = propagate_back(lambda i: (frames_j[i], None, None), lambda i: np.roll(jump[i], 25, axis=0), 9, jump[9], 0)
    assert sorted(got) == [7, 8]


def test_a_click_on_a_later_frame_also_fixes_the_frames_before_it(tmp_path):
    """The object jumps at frame 4 and the propagation loses it; one click on frame 6 (on the object)
    fixes frame 6, and, carried backwards, frames 4 and 5 too; frames 0-3 (the jump stops it) stay."""
    gts = _clip(tmp_path / "c", n=8, jump_at=4)
    cfg = PrepareConfig(qc="warn")
    prepare_video(tmp_path / "c", tmp_path / "s", box="66,36,38,38", segmenter=FakeSegmenter(), progress=False, config=cfg)
    seq = read_sequence(tmp_path / "s")
    before = [seq.frame(i).object_mask.copy() for i in range(8)]
    assert max(_iou(before[i], gts[i]) for i in (4, 5, 6)) < 0.5
    assert (tmp_path / "s" / ".prepare" / "prob" / "000005.png").is_file()
    r = prepare_video(tmp_path / "c", tmp_path / "s", box="66,36,38,38", click=("6:157,55", "6:95,55,-"),
                      segmenter=FakeSegmenter(), progress=False, config=cfg)  # fmt: skip
    assert r.resumed_from == 6
    seq = read_sequence(tmp_path / "s")
    for i in range(4):
        assert (seq.frame(i).object_mask == before[i]).all(), i
    for i in range(4, 8):
        assert _iou(seq.frame(i).object_mask, gts[i]) > 0.8, i
        assert not (seq.frame(i).human_mask & seq.frame(i).object_mask).any()
    qc = json.loads((tmp_path / "s" / ".prepare" / "state.json").read_text())["qc"]
    assert qc["4"]["propagated_back_from"] == 6 and qc["5"]["propagated_back_from"] == 6 and "propagated_back_from" not in qc["3"]
    assert "4" not in seq.meta.extra["prepare"]["qc_failed"]
    # off: the frames before the click keep the forward masks
    r = prepare_video(tmp_path / "c", tmp_path / "s2", box="66,36,38,38", click=("6:157,55", "6:95,55,-"),
                      segmenter=FakeSegmenter(), progress=False, config=PrepareConfig(qc="warn", back_from_keyframes=False))  # fmt: skip
    assert _iou(read_sequence(tmp_path / "s2").frame(5).object_mask, gts[5]) < 0.5


def test_grey_clip_end_to_end(tmp_path):
    """A grey video: no dead end at the box, and propagation (on the feature image) follows."""
    gts = _clip(tmp_path / "c", n=6)
    grey = tmp_path / "g"
    grey.mkdir()
    for p in sorted((tmp_path / "c").glob("*.png")):
        Image.open(p).convert("L").save(grey / p.name)
    r = prepare_video(grey, tmp_path / "s", box="66,36,38,38", segmenter=FakeSegmenter(), progress=False,
                      config=PrepareConfig(qc="warn"))  # fmt: skip
    seq = read_sequence(tmp_path / "s")
    assert r.num_frames == 6
    for i in range(6):
        assert _iou(seq.frame(i).object_mask, gts[i]) > 0.8, i


# ---------------------------------------------------------------- person masks with occluders


PLANT_TOP = 80


def _occluded_person(leg_visibility=0.3, rng_seed=0):
    """A person (red shirt, dark trousers) behind a plant (textured green, wider than the person)
    that hides the legs from y = PLANT_TOP down; the pose model's mask covers the whole body, plant
    included (as MediaPipe's does). Returns (rgb, prob, landmarks, visible person)."""
    rng = np.random.default_rng(rng_seed)
    im = np.clip(_background(rng_seed).astype(int) // 4 + (90, 50, 30), 0, 255).astype(np.uint8)  # brown floor
    im[:70] = np.clip(im[:70].astype(int) // 3 + (150, 160, 190), 0, 255)  # pale wall
    person = np.zeros((H, W), bool)
    person[20:60, 62:90] = True  # torso
    person[60:112, 64:74] = person[60:112, 78:88] = True  # legs
    yy, xx = np.mgrid[:H, :W]
    person |= (xx - 76) ** 2 + (yy - 13) ** 2 <= 36  # head
    im[person] = (200, 40, 50)
    im[60:112][person[60:112]] = (40, 40, 70)
    im[(xx - 76) ** 2 + (yy - 13) ** 2 <= 36] = (210, 160, 130)
    plant = (yy >= PLANT_TOP) & (np.abs(xx - 76) < 50)
    leaves = rng.integers(0, 2, (H, W)).astype(bool) | ~(((yy + xx) // 3) % 3 == 0)
    im[plant & leaves] = np.clip(np.array((40, 140, 40)) + rng.integers(-25, 26, (int((plant & leaves).sum()), 3)), 0, 255)
    im[plant & ~leaves] = (20, 80, 25)
    prob = np.zeros((H, W), np.float32)
    prob[person] = 1.0
    prob[(yy >= PLANT_TOP) & (yy < 114) & (xx >= 62) & (xx < 90)] = 1.0  # the pose mask spread over the plant
    lm = np.ones((33, 5), np.float32)
    pts = {0: (76, 13), 11: (64, 22), 12: (88, 22), 13: (60, 40), 14: (92, 40), 15: (62, 56), 16: (90, 56),
           23: (68, 60), 24: (84, 60), 25: (69, 86), 26: (83, 86), 27: (69, 108), 28: (83, 108)}  # fmt: skip
    for j in range(33):
        x, y = pts.get(j, pts[0] if j < 11 else pts[15] if j in (17, 19, 21) else pts[16] if j in (18, 20, 22)
                       else pts[27] if j in (29, 31) else pts[28])  # fmt: skip
        lm[j, :2] = x / W, y / H
    lm[25:33, 3] = leg_visibility
    return im, prob, lm, person & ~plant


def test_person_mask_behind_an_occluder():
    from intertrack.prepare.masks_human import refine_person

    rgb, prob, lm, visible = _occluded_person()
    base = prob > 0.5
    assert _iou(base, visible) < 0.65
    mask, zone = refine_person(rgb, prob, lm)
    assert zone.any() and _iou(mask, visible) > 0.85
    assert mask[25:55, 65:88].all()  # the torso (visible, inside the mask's core) is kept
    # every landmark visible: nothing is re-decided
    mask, zone = refine_person(rgb, prob, _occluded_person(leg_visibility=0.95)[2])
    assert not zone.any() and (mask == base).all()
    # the hidden legs are behind the object (a big box carried low): its mask takes them out, nothing else
    obj = np.zeros((H, W), bool)
    obj[40:116, 40:112] = True
    mask, zone = refine_person(rgb, prob, lm, obj)
    assert not zone.any() and (mask == (base & ~obj)).all()
    # no landmarks: the pose mask as it is
    assert (refine_person(rgb, prob, None)[0] == base).all()


def test_person_mask_loses_what_the_background_colours_explain():
    """The pose model unsure (0.7) where its mask spreads over the plant: those pixels go (the plant
    beside the person is background), the person's own pixels stay, even where unsure; pixels it
    is sure of are never dropped; too small a mask drops nothing."""
    from intertrack.prepare.masks_human import drop_background

    rgb, prob, _, visible = _occluded_person()
    spread = (prob > 0.5) & ~visible
    unsure = prob.copy()
    unsure[spread] = 0.7
    unsure[20:60, 62:64] = 0.7  # the torso's edge: unsure too, but coloured like the person
    drop = drop_background(rgb, unsure)
    assert _iou((unsure > 0.5) & ~drop, visible) > 0.9 and _iou(prob > 0.5, visible) < 0.65
    assert drop[spread].mean() > 0.8 and not (drop & visible).any()
    assert not drop_background(rgb, prob).any()  # sure everywhere: nothing goes
    tiny = np.zeros_like(prob)
    tiny[30:35, 70:75] = 0.7
    assert not drop_background(rgb, tiny).any()
    obj = np.zeros((H, W), bool)
    obj[PLANT_TOP:, :] = True  # an object mask over the spread: not the person's, left to the object
    assert not (drop_background(rgb, unsure, obj) & obj).any()


class OccludedSegmenter(FakeSegmenter):
    """The pose model of :func:`_occluded_person` on every frame."""

    def submit(self, rgb):
        _, prob, lm, _ = _occluded_person()
        self.queue.append(PoseFrame(True, (prob * 255).astype(np.uint8), lm, np.ones((33, 4), np.float32)))


def test_prepare_keeps_the_plant_out_of_the_person_mask(tmp_path):
    rgb, _, _, visible = _occluded_person()
    clip = tmp_path / "clip"
    clip.mkdir()
    for i in range(3):
        im = rgb.copy()
        im[5:25, 120 + i:140 + i] = (250, 220, 0)  # the object: a yellow box at the top right
        Image.fromarray(im).save(clip / f"{i}.png")
    for occluders, lo, hi in ((True, 0.85, 1.0), (False, 0.0, 0.65)):
        out = tmp_path / f"seq{occluders}"
        prepare_video(clip, out, box="116,2,28,26", segmenter=OccludedSegmenter(), progress=False,
                      config=PrepareConfig(qc="warn", person_occluders=occluders))  # fmt: skip
        seq = read_sequence(out)
        for i in range(3):
            assert lo < _iou(seq.frame(i).human_mask, visible) <= hi, (occluders, i)


class TrackingSegmenter(FakeSegmenter):
    """A pose model in video mode: it *detects* the person only in frames with a marker (a bright
    top-left pixel), and once it has, follows them through the frames that come after in its
    input, whatever they show; entering it again forgets the person."""

    def __enter__(self):
        self.tracking = False
        return self

    def submit(self, rgb):
        self.tracking = self.tracking or bool(rgb[0, 0, 0] > 128)
        super().submit(rgb)
        if not self.tracking:
            f = self.queue[-1]
            self.queue[-1] = PoseFrame(False, np.zeros_like(f.prob), np.full((33, 5), np.nan, np.float32),
                                       np.full((33, 4), np.nan, np.float32))  # fmt: skip


def _marker_clip(tmp_path, detectable):
    clip = tmp_path / "clip"
    clip.mkdir()
    for i, on in enumerate(detectable):
        im = np.full((H, W, 3), 90, np.uint8)
        im[40:70, 100:130] = (250, 220, 0)  # the object
        im[0, 0] = 255 if on else 0
        Image.fromarray(im).save(clip / f"{i}.png")
    return clip


@pytest.mark.parametrize("track_back", [True, False])
def test_person_found_later_is_followed_back(tmp_path, track_back):
    """A person the detector finds only from frame 3 on: run backwards from frame 3, the pose model
    follows them into frames 0-2 (their masks and landmarks come from that pass); without it those
    frames are missing and copy frame 3's mask."""
    clip = _marker_clip(tmp_path, [False, False, False, True, True])
    out = tmp_path / "seq"
    r = prepare_video(clip, out, box="96,36,38,38", segmenter=TrackingSegmenter(), progress=False,
                      config=PrepareConfig(qc="warn", track_back=track_back))  # fmt: skip
    pose = np.load(out / "pose" / "mediapipe.npz")
    seq = read_sequence(out)
    if track_back:
        assert r.person_missing == [] and pose["found"].all()
        assert np.isfinite(pose["t_hips_cam"]).all()
    else:
        assert r.person_missing == [0, 1, 2] and pose["found"].tolist() == [False, False, False, True, True]
    for i in range(5):  # a person mask in every frame either way (copied where missing), off the object
        m = seq.frame(i).human_mask
        assert m.sum() > 100 and not (m & seq.frame(i).object_mask).any()


def test_missing_runs_followed_by_a_found_frame():
    from intertrack.body.mediapipe_pose import missing_runs

    assert missing_runs([0, 1, 2, 5, 7, 8, 9], 10) == [(0, 2), (5, 5)]  # 7-9 end the clip: nothing after
    assert missing_runs([], 4) == [] and missing_runs([3, 1], 5) == [(1, 1), (3, 3)]


SKIN = (205, 150, 120)


def _held_box_frame(object_colour=(40, 70, 200), nose_visibility=1.0):
    """A person's face (skin, at (30, 30)) and a box held with one hand in front of it: the frame,
    the box's mask with the hand, the hand's mask, the pose model's probability (sure on the face
    and the body, 0.8 on the hand, 0.6 over the box: it spreads onto held objects) and normalised
    landmarks (nose and mouth on the face, every hand landmark on the hand)."""
    rng = np.random.default_rng(3)
    im = np.full((H, W, 3), (150, 160, 150), np.float64)
    yy, xx = np.mgrid[:H, :W]
    face = (xx - 30) ** 2 + (yy - 30) ** 2 <= 8**2
    im[face] = SKIN
    im[40:100, 18:42] = (60, 60, 60)  # the body
    box = np.zeros((H, W), bool)
    box[40:80, 70:110] = True
    im[box] = object_colour
    hand = np.zeros((H, W), bool)
    hand[50:62, 80:92] = True
    im[hand] = SKIN
    im = np.clip(im + rng.normal(0, 4, im.shape), 0, 255).astype(np.uint8)
    prob = np.zeros((H, W), np.float32)
    prob[box] = 0.6
    prob[40:100, 18:42] = 1.0
    prob[face] = 1.0
    prob[hand] = 0.8
    lm = np.full((33, 4), np.nan)
    lm[:, 2:] = (0.0, 1.0)  # depth, visibility
    lm[0, :2] = (30 / W, 28 / H)
    lm[9, :2], lm[10, :2] = (27 / W, 33 / H), (33 / W, 33 / H)
    lm[0, 3] = nose_visibility
    lm[[15, 16, 17, 18, 19, 20, 21, 22], :2] = (86 / W, 56 / H)
    return im, box, hand, prob, lm


def test_face_skin_model_reads_the_skin_between_nose_and_mouth():
    from intertrack.prepare.masks_object import face_skin_model

    im, box, _, prob, lm = _held_box_frame()
    model = face_skin_model(im, lm, prob, box)
    assert model is not None
    assert np.allclose(model[0, 5:8], SKIN[::-1], atol=4)  # OpenCV's BGR
    assert model[0, 0] == 1 and not model[0, 1:5].any()  # one component
    # a face turned away (the nose not visible), no landmarks, or a disc of hair (not one colour): none
    assert face_skin_model(im, _held_box_frame(nose_visibility=0.2)[4], prob, box) is None
    assert face_skin_model(im, None, prob, box) is None
    hair = im.copy()
    hair[20:40, 20:40] = np.where((np.indices((20, 20)).sum(0) % 2 == 0)[..., None], 10, 240)
    assert face_skin_model(hair, lm, prob, box) is None


def test_the_hand_in_front_of_a_held_object_goes_to_the_person():
    """The box's cut that takes the hand in front of it loses it on the keyframe; a propagated mask
    carried onto the hand loses it in the mask returned, while the one carried on keeps it; a
    skin-coloured box or a face turned away changes nothing."""
    im, box, hand, prob, lm = _held_box_frame()
    prop = ObjectPropagator()
    key = prop.key_without_hands(im, box, prob, lm)
    assert (key & hand).sum() < 0.1 * hand.sum() and _iou(key, box & ~hand) > 0.95
    assert prop.skin is not None and "object" in prop.colours
    prop.prev_gray, prop.prev_mask = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), box.copy()
    m, qc = prop.step(im, prob, lm)
    assert qc.ok and (m & hand).sum() < 0.1 * hand.sum() and _iou(m, box & ~hand) > 0.95
    assert (prop.prev_mask & hand).sum() > 0.9 * hand.sum()  # carried on with the hand
    # a box in the skin's colour: the skin model explains the box too, nothing goes
    im_s, box_s, _, prob_s, lm_s = _held_box_frame(object_colour=SKIN)
    assert (ObjectPropagator().key_without_hands(im_s, box_s, prob_s, lm_s) == box_s).all()
    # the face turned away: no skin model, nothing goes
    im_a, _, _, _, lm_a = _held_box_frame(nose_visibility=0.2)
    assert (ObjectPropagator().key_without_hands(im_a, box, prob, lm_a) == box).all()
    # off: PropagationConfig(skin_margin=None)
    from intertrack.prepare.masks_object import PropagationConfig

    assert (ObjectPropagator(PropagationConfig(skin_margin=None)).key_without_hands(im, box, prob, lm) == box).all()


def _flood(mask, x, y):
    """The 4-connected component of ``mask`` at (x, y), by a plain stack walk (reference)."""
    h, w = mask.shape
    out = np.zeros_like(mask)
    stack = [(y, x)]
    while stack:
        r, c = stack.pop()
        if 0 <= r < h and 0 <= c < w and mask[r, c] and not out[r, c]:
            out[r, c] = True
            stack += [(r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)]
    return out


def test_a_click_changes_only_the_part_it_asks_for():
    """local_click_edit against a flood-fill reference: a positive click adds the proposal's new part
    it touches (not another one elsewhere), a negative one removes the part it is on; a negative
    click whose cut would empty the mask removes only what lies within reach of it."""
    from intertrack.prepare.masks_object import local_click_edit

    prior = np.zeros((H, W), bool)
    prior[40:80, 40:80] = True
    proposal = prior.copy()
    proposal[40:80, 80:100] = True  # a missed part beside the object
    proposal[5:15, 5:15] = True  # something else the cut took
    proposal[40:50, 40:60] = False  # a part the cut dropped
    added = local_click_edit(prior, proposal, [(90, 60, True)], reach=10)
    assert (added == (prior | _flood(proposal & ~prior, 90, 60))).all() and not added[5:15, 5:15].any()
    removed = local_click_edit(prior, proposal, [(50, 45, False)], reach=10)
    assert (removed == (prior & ~_flood(prior & ~proposal, 50, 45))).all()
    # the cut emptied the mask: a negative click on a corner takes only what lies within reach
    yy, xx = np.ogrid[:H, :W]
    kept = local_click_edit(prior, np.zeros_like(prior), [(42, 42, False)], reach=10)
    assert (kept == (prior & ((xx - 42) ** 2 + (yy - 42) ** 2 > 100))).all()
