import json
import pickle

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from intertrack.body import load_body_model
from intertrack.data import (
    BehaveSequence,
    FormatError,
    VideoSequence,
    export_sequence,
    open_sequence,
    parse_intrinsics,
    read_sequence,
)
from intertrack.data.behave import BEHAVE_K1_INTRINSICS
from intertrack.ops import axis_angle_to_matrix

from seq_fixture import disc
from smpl_fixture import make_smpl_file

W, H = 64, 48  # BEHAVE's 2048x1536 aspect, shrunk


def make_behave(root, t=3, cams=(1,)):
    """A tiny sequence in BEHAVE's layout: frames, masks (JPEG, as BEHAVE ships), fits, template."""
    rng = np.random.default_rng(0)
    seq = root / "sequences" / "Date03_Sub04_boxsmall_hand"
    box = trimesh.creation.box(extents=(0.3, 0.2, 0.2))
    obj_dir = root / "objects" / "boxsmall"
    obj_dir.mkdir(parents=True)
    box.apply_translation([1.0, 2.0, 3.0])  # a template not centred: the reader centres it
    box.export(obj_dir / "boxsmall.obj")
    seq.mkdir(parents=True)
    (seq / "info.json").write_text(json.dumps({"cat": "boxsmall", "gender": "male"}))
    for i in range(t):
        d = seq / f"t{i:04d}.000"
        (d / "person" / "fit02").mkdir(parents=True)
        (d / "boxsmall" / "fit01").mkdir(parents=True)
        for k in cams:
            Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(d / f"k{k}.color.jpg")
            Image.fromarray((disc(20, 24, 8, W, H) * 255).astype(np.uint8)).save(d / f"k{k}.person_mask.jpg", quality=80)
            Image.fromarray((disc(44, 24, 6, W, H) * 255).astype(np.uint8)).save(d / f"k{k}.obj_rend_mask.png")
        pose = rng.normal(scale=0.1, size=156)
        with open(d / "person" / "fit02" / "person_fit.pkl", "wb") as f:
            pickle.dump({"pose": pose, "betas": rng.normal(size=10), "trans": np.array([0.0, 0.2, 2.5 + i * 0.1])}, f)
        with open(d / "boxsmall" / "fit01" / "boxsmall_fit.pkl", "wb") as f:
            pickle.dump({"angle": rng.normal(scale=0.5, size=3), "trans": np.array([0.3, 0.1, 2.4])}, f)
    return seq


@pytest.fixture
def behave(tmp_path, monkeypatch):
    seq = make_behave(tmp_path / "behave")
    make_smpl_file(tmp_path / "models" / "smplh" / "SMPLH_MALE.pkl", "smplh")
    monkeypatch.setenv("INTERTRACK_BODY_MODELS", str(tmp_path / "models"))
    return seq


def test_behave_frames_and_intrinsics(behave):
    s = open_sequence(behave)
    assert isinstance(s, BehaveSequence) and len(s) == 3
    assert s.meta.category == "boxsmall" and s.meta.body_model == "smplh"
    # BEHAVE's k1 intrinsics, scaled to the image width
    assert s.camera.K[0, 0] == pytest.approx(BEHAVE_K1_INTRINSICS["fx"] * W / 2048)
    f = s.frame(0)
    assert f.rgb.shape == (H, W, 3) and f.human_mask.dtype == bool
    # JPEG masks are thresholded, not rejected
    assert abs(int(f.human_mask.sum()) - int(disc(20, 24, 8, W, H).sum())) < 10
    half = BehaveSequence(behave, image_scale=0.5)
    assert half.frame(0).rgb.shape == (H // 2, W // 2, 3) and half.camera.K[0, 0] == pytest.approx(s.camera.K[0, 0] / 2)


def test_behave_gt(behave):
    s = BehaveSequence(behave)
    o = s.gt_object()
    assert np.allclose(o.canonical_vertices.mean(0), 0, atol=1e-6)  # template centred on its mean
    fit = pickle.load(open(behave / "t0001.000/boxsmall/fit01/boxsmall_fit.pkl", "rb"))
    R = axis_angle_to_matrix(torch.tensor(fit["angle"])).numpy()
    np.testing.assert_allclose(o.vertices_cam(1), o.canonical_vertices @ R.T + fit["trans"], atol=1e-5)
    h = s.gt_human()
    assert h.vertices.shape == (3, 6890, 3) and h.joints.shape == (3, 25, 3) and h.body_model == "smplh"
    pfit = pickle.load(open(behave / "t0002.000/person/fit02/person_fit.pkl", "rb"))
    m = load_body_model("smplh", gender="male")
    from intertrack.structures import BodyParams

    p = BodyParams(torch.tensor(pfit["pose"][None, :3]).float(), torch.tensor(pfit["pose"][3:]).float().reshape(1, 51, 3),
                   torch.tensor(pfit["betas"][None]).float(), torch.tensor(pfit["trans"][None]).float(), torch.ones(1))  # fmt: skip
    np.testing.assert_allclose(h.vertices[2], m(p).vertices[0].numpy(), atol=1e-5)


def test_behave_export_round_trip(behave, tmp_path):
    out = export_sequence(BehaveSequence(behave), tmp_path / "seq", progress=False)
    seq = read_sequence(out)
    assert len(seq) == 3 and seq.meta.source.startswith("behave:")
    assert seq.gt_human().vertices.shape == (3, 6890, 3)
    assert seq.gt_object().R.shape == (3, 3, 3)


def test_behave_other_camera_needs_calibration(tmp_path):
    root = tmp_path / "b"
    seq = make_behave(root, t=1, cams=(1, 2))
    with pytest.raises(FormatError, match="calibration"):
        BehaveSequence(seq, camera=2)
    (root / "calibs/intrinsics/2").mkdir(parents=True)
    (root / "calibs/intrinsics/2/calibration.json").write_text(json.dumps({"color": {"fx": 30, "fy": 30, "cx": 32, "cy": 24}}))
    with pytest.raises(FormatError, match="extrinsics"):
        BehaveSequence(seq, camera=2)
    (root / "calibs/Date03/config/2").mkdir(parents=True)
    Rw = axis_angle_to_matrix(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)).numpy()
    tw = np.array([1.0, 0.0, 0.5])
    (root / "calibs/Date03/config/2/config.json").write_text(json.dumps({"rotation": Rw.reshape(-1).tolist(), "translation": tw.tolist()}))
    s1, s2 = BehaveSequence(seq), BehaveSequence(seq, camera=2)
    assert s2.camera.K[0, 0] == 30
    o1, o2 = s1.gt_object(), s2.gt_object()
    # a point in camera 2's frame, taken to the world (k1) frame, is where camera 1 sees it
    np.testing.assert_allclose(o2.vertices_cam(0) @ Rw.T + tw, o1.vertices_cam(0), atol=1e-5)
    with pytest.raises(FormatError, match=r"k3\.color"):
        BehaveSequence(seq, camera=3)


def test_behave_bad_names(tmp_path):
    d = tmp_path / "sequences" / "oops"
    d.mkdir(parents=True)
    with pytest.raises(FormatError, match="Date"):
        BehaveSequence(d)
    with pytest.raises(FormatError, match="neither"):
        open_sequence(d)


def _video_dirs(tmp_path, n=4):
    rgb, hm, om = (tmp_path / x for x in ("rgb", "hm", "om"))
    for d in (rgb, hm, om):
        d.mkdir()
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        a = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        frames.append(a)
        Image.fromarray(a).save(rgb / f"{i:03d}.png")
        Image.fromarray((disc(20 + i, 24, 8, W, H) * 255).astype(np.uint8)).save(hm / f"mask_{i}.png")
        Image.fromarray((disc(44, 24, 6, W, H) * 255).astype(np.uint8)).save(om / f"o{i:02d}.png")
    return rgb, hm, om, frames


def test_video_from_image_folder(tmp_path):
    rgb, hm, om, frames = _video_dirs(tmp_path)
    v = VideoSequence(rgb, hm, om, K="60,60,32,24", fps=10)
    assert len(v) == 4 and v.meta.fps == 10 and v.camera.K[0, 0] == 60
    f = v.frame(2)
    assert np.array_equal(f.rgb, frames[2]) and np.array_equal(f.human_mask, disc(22, 24, 8, W, H))
    out = export_sequence(v, tmp_path / "seq", progress=False)
    s = read_sequence(out)
    assert np.array_equal(s.frame(3).rgb, frames[3]) and s.gt_human() is None


def test_video_file(tmp_path):
    import imageio.v3 as iio

    _, hm, om, frames = _video_dirs(tmp_path)
    iio.imwrite(tmp_path / "clip.mp4", np.stack(frames), fps=12, codec="libx264", quality=10)
    v = VideoSequence(tmp_path / "clip.mp4", hm, om, fov_x_deg=60)
    assert len(v) == 4 and v.meta.fps == pytest.approx(12)
    assert v.frame(0).rgb.shape == (H, W, 3)
    assert v.camera.K[0, 0] == pytest.approx(0.5 * W / np.tan(np.deg2rad(30)))


def test_video_errors(tmp_path):
    rgb, hm, om, _ = _video_dirs(tmp_path)
    with pytest.raises(ValueError, match="intrinsics"):
        VideoSequence(rgb, hm, om)
    (hm / "mask_3.png").unlink()
    with pytest.raises(FormatError, match="3 human masks for 4 frames"):
        VideoSequence(rgb, hm, om, K="60,60,32,24")
    with pytest.raises(FormatError, match="no such video"):
        VideoSequence(tmp_path / "missing.mp4", hm, om, K="60,60,32,24")
    with pytest.raises(FormatError, match="folder not found"):
        VideoSequence(rgb, tmp_path / "nomasks", om, K="60,60,32,24")


def test_parse_intrinsics(tmp_path):
    K = [[500.0, 0, 320], [0, 501, 240], [0, 0, 1]]
    (tmp_path / "k.json").write_text(json.dumps({"K": K}))
    (tmp_path / "k2.json").write_text(json.dumps({"fx": 500, "fy": 501, "cx": 320, "cy": 240}))
    np.save(tmp_path / "k.npy", np.array(K))
    np.savetxt(tmp_path / "k.txt", np.array(K))
    for p in ("k.json", "k2.json", "k.npy", "k.txt"):
        np.testing.assert_allclose(parse_intrinsics(str(tmp_path / p)), K)
    np.testing.assert_allclose(parse_intrinsics("500,501,320,240"), K)
    with pytest.raises(ValueError, match="fx,fy,cx,cy"):
        parse_intrinsics("500,501")
