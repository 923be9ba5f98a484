"""Result loader, overlay video / contact sheet and rerun recording on a tiny synthetic sequence."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from intertrack.data import read_sequence
from intertrack.data.files import FormatError
from intertrack.data.result import TrackResult
from intertrack.structures import ObjectGT

from seq_fixture import write_seq

T = 3
# body: a quad at z = 2 m covering u in [12.5, 22.5], v in [10, 20] of the 40x30 fixture (fx = 50)
QUAD = np.array([[-0.3, -0.2, 2.0], [0.1, -0.2, 2.0], [0.1, 0.2, 2.0], [-0.3, 0.2, 2.0]], np.float32)
QUAD_FACES = np.array([[0, 1, 2], [0, 2, 3]])
BODY_PX = (slice(12, 19), slice(14, 21))  # rows, cols well inside the quad
OBJ_PX = (slice(13, 18), slice(27, 31))  # around the object's centre, u = 28.75
FAR_PX = (slice(0, 5), slice(0, 6))  # top-left corner: nothing projects there


def make_result(*, obj: str | None = "points", rng_seed: int = 0) -> TrackResult:
    rng = np.random.default_rng(rng_seed)
    hv = np.stack([QUAD + np.array([0.01 * i, 0, 0]) for i in range(T)]).astype(np.float32)
    kw: dict = {}
    if obj is not None:
        g = np.linspace(-0.05, 0.05, 6)
        pts = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3).astype(np.float32)  # a 36-point sheet
        kw = dict(R=np.repeat(np.eye(3, dtype=np.float32)[None], T, 0), t=np.tile([0.35, 0.0, 1.8], (T, 1)).astype(np.float32),
                  scale=np.full(T, 1.5, np.float32), visibility=np.linspace(1, 0.5, T).astype(np.float32))  # fmt: skip
        if obj == "points":
            kw["object_points_canonical"] = pts
        else:
            kw["object_template_vertices"] = pts
            kw["object_faces"] = np.array([[0, 5, 35], [0, 35, 30]])
    return TrackResult(hv, QUAD_FACES, params={"transl": rng.normal(size=(T, 3)).astype(np.float32)}, **kw)


@pytest.fixture
def seq(tmp_path):
    return read_sequence(write_seq(tmp_path / "seq", t=T))


@pytest.fixture(scope="module")
def renderer(tmp_path_factory):
    """One offscreen renderer for the fixture camera (each new one compiles its shaders)."""
    from intertrack.viz.overlay import OverlayRenderer

    cam = read_sequence(write_seq(tmp_path_factory.mktemp("cam") / "seq", t=1)).camera
    with OverlayRenderer(cam) as r:
        yield r


# ------------------------------------------------------------------ loader
@pytest.mark.parametrize("obj", ["points", "template", None])
def test_result_round_trip(tmp_path, obj):
    res = make_result(obj=obj)
    res.extra["note"] = np.array("hello")
    p = res.save(tmp_path / "run" / "result.npz")
    back = TrackResult.load(p)
    np.testing.assert_array_equal(back.human_vertices, res.human_vertices)
    np.testing.assert_array_equal(back.human_faces, res.human_faces)
    np.testing.assert_array_equal(back.params["transl"], res.params["transl"])
    assert str(back.extra["note"]) == "hello"
    assert back.has_object == (obj is not None) and back.is_template == (obj == "template")
    if obj is not None:
        np.testing.assert_allclose(back.object_points_cam(), res.object_points_cam(), atol=1e-6)
        assert back.object_points_cam().shape == (T, 36, 3) and back.object_points_cam(1).shape == (36, 3)
    else:
        with pytest.raises(ValueError, match="no object"):
            back.object_points_cam()
    assert not list(p.parent.glob(".*tmp"))  # atomic write left no temp file


def test_object_points_cam_matches_gt_convention():
    res = make_result()
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    res.R = Rotation.random(T, random_state=2).as_matrix().astype(np.float32)
    res.t = rng.normal(size=(T, 3)).astype(np.float32)
    gt = ObjectGT(res.object_points_canonical, np.zeros((0, 3), int), res.R, res.t, res.scale)
    np.testing.assert_allclose(res.object_points_cam(), gt.vertices_cam(), atol=1e-5)


def test_result_errors_name_file_and_key(tmp_path):
    arrays = make_result().to_arrays()
    for drop, expect in [("human_faces", "human_faces"), ("R", "R"), ("object_points_canonical", "object_points_canonical")]:
        p = tmp_path / f"no_{drop}.npz"
        np.savez(p, **{k: v for k, v in arrays.items() if k != drop})
        with pytest.raises(FormatError, match=expect) as e:
            TrackResult.load(p)
        assert str(p) in str(e.value)
    p = tmp_path / "bad_scale.npz"
    np.savez(p, **{**arrays, "scale": np.ones(T + 1)})
    with pytest.raises(FormatError, match=r"bad_scale.npz: scale must be \(3,\)"):
        TrackResult.load(p)
    with pytest.raises(FormatError, match="missing"):
        TrackResult.load(tmp_path / "nothing.npz")
    with pytest.raises(FormatError, match="object_faces"):
        TrackResult(arrays["human_vertices"], arrays["human_faces"], object_template_vertices=arrays["object_points_canonical"],
                    R=arrays["R"], t=arrays["t"], scale=arrays["scale"])  # fmt: skip


# ------------------------------------------------------------------ overlay
@pytest.mark.parametrize("obj", ["points", "template"])
def test_overlay_frame_pixels(seq, renderer, obj):
    res = make_result(obj=obj)
    rgb = seq.frame(0).rgb
    out = renderer.render(rgb, res, 0)
    _, body, objm = renderer.render_layers(res, 0)
    diff = np.abs(out.astype(int) - rgb.astype(int)).sum(-1)
    assert body[BODY_PX].all() and not body[FAR_PX].any()
    assert objm[OBJ_PX].any() and not (body & objm).any()
    assert (diff[BODY_PX] > 0).mean() > 0.95 and (diff[FAR_PX] == 0).all()
    assert (diff[~(body | objm)] == 0).all()


def test_overlay_depth_order(renderer):
    """An object in front of the body hides it; behind it, the body wins."""
    res = make_result(obj="template")
    res.t[:] = [-0.1, 0.0, 1.5]  # centred on the quad, in front
    _, body, objm = renderer.render_layers(res, 0)
    assert objm[15, 16] and not body[15, 16]
    res.t[:] = [-0.1, 0.0, 2.5]  # behind
    _, body, objm = renderer.render_layers(res, 0)
    assert body[15, 16] and not objm[15, 16]


def test_overlay_video(seq, renderer, tmp_path):
    import imageio.v2 as iio

    from intertrack.viz.overlay import write_overlay

    res = make_result()
    p = write_overlay(seq, res, tmp_path / "run" / "overlay.mp4")
    with iio.get_reader(p, format="FFMPEG") as reader:
        frames = [np.asarray(f) for f in reader]
        fps = reader.get_meta_data()["fps"]
    assert len(frames) == T and frames[0].shape == (30, 40, 3) and fps == pytest.approx(15)
    luma = np.array([0.299, 0.587, 0.114])  # the codec subsamples chroma; luma is near lossless at CRF 10
    for i, f in enumerate(frames):
        raw = seq.frame(i).rgb
        want = renderer.render(raw, res, i)
        to_raw = np.abs((f.astype(float) - raw) @ luma)
        to_want = np.abs((f.astype(float) - want) @ luma)
        assert to_want.mean() < 6 and to_raw[FAR_PX].mean() < 6, (to_want.mean(), to_raw[FAR_PX].mean())
        assert to_want[BODY_PX].mean() < 0.4 * to_raw[BODY_PX].mean()  # the body is drawn
    assert not list(p.parent.glob(".*tmp"))


def test_overlay_sheet_and_human_only(seq, tmp_path):
    from intertrack.viz.overlay import write_overlay, write_overlay_sheet

    res = make_result(obj=None)
    p = write_overlay_sheet(seq, res, tmp_path / "sheet.png")
    with Image.open(p) as im:
        assert im.size == (3 * 40 + 2 * 2, 30)  # 3 frames in one row, 2 px gaps
    v = write_overlay(seq, res, tmp_path / "human_only.mp4", max_size=20)  # downscaled, even sizes
    import imageio.v2 as iio

    with iio.get_reader(v, format="FFMPEG") as reader:
        assert np.asarray(reader.get_data(0)).shape == (16, 20, 3)


def test_overlay_frame_count_mismatch(seq, tmp_path):
    from intertrack.viz.overlay import write_overlay

    res = make_result()
    res = TrackResult(res.human_vertices[:2], res.human_faces)
    with pytest.raises(ValueError, match="2 frames"):
        write_overlay(seq, res, tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()


# ------------------------------------------------------------------ recording
def _entity_frames(path) -> dict[str, set]:
    chunk = pytest.importorskip("rerun.chunk")
    out: dict[str, set] = {}
    for c in chunk.RrdReader(path).stream():
        s = out.setdefault(c.entity_path.lstrip("/"), set())
        if c.is_static:
            s.add("static")
        elif "frame" in c.timeline_names:
            s.update(c.to_record_batch().column("frame").to_pylist())
    return out


@pytest.mark.parametrize("obj", ["points", "template", None])
def test_recording(seq, tmp_path, obj, capfd):
    from intertrack.viz.recording import ENTITIES, write_recording

    gt = obj is not None  # the human-only run also checks gt=False
    p = write_recording(seq, make_result(obj=obj), tmp_path / "run" / "result.rrd", gt=gt)
    assert p.is_file() and p.stat().st_size > 1000
    assert not list(p.parent.glob(".*tmp"))
    ents = _entity_frames(p)
    frames = set(range(T))
    per_frame = ["rgb", "human_mask", "object_mask", "human"]
    per_frame += ["object", "visibility"] if obj else []
    per_frame += ["gt_human", "gt_object"] if gt else []
    for k in per_frame:
        assert frames <= ents.get(ENTITIES[k], set()), (k, ents)
    for k in ["human", *(["object"] if obj else []), *(["gt_human", "gt_object"] if gt else [])]:
        assert "static" in ents[ENTITIES[k]]  # faces / canonical shape logged once
    assert "static" in ents["camera"]
    if obj is None:
        assert ENTITIES["object"] not in ents and ENTITIES["gt_human"] not in ents
    err = capfd.readouterr()
    assert "rerun" not in (err.out + err.err).lower() and "warn" not in err.err.lower(), err
