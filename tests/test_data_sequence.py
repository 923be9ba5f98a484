import json

import numpy as np
import pytest
from PIL import Image

from intertrack.data import (
    FormatError,
    SequenceMeta,
    SequenceWriter,
    read_sequence,
    validate_sequence,
)
from intertrack.data.files import atomic_path

from seq_fixture import H, W, disc, write_seq


def test_round_trip(tmp_path):
    root = write_seq(tmp_path / "s")
    seq = read_sequence(root)
    assert len(seq) == 3 and seq.meta.category == "box" and seq.meta.format == "intertrack-seq/1"
    assert seq.camera.K[0, 0] == 50.0 and (seq.camera.width, seq.camera.height) == (W, H)
    f = seq.frame(1)
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
    assert np.array_equal(f.human_mask, disc(11, 15, 6))
    assert np.array_equal(f.object_full_mask, disc(28, 15, 6))
    assert not (f.object_mask & ~f.object_full_mask).any()
    assert f.depth.dtype == np.float32 and 0.99 < f.depth.min() and f.depth.max() < 4.01
    # depth is stored in mm: round-off below 0.5 mm
    h, o = seq.gt_human(), seq.gt_object()
    assert h.vertices.shape == (3, 10, 3) and h.params["transl"].shape == (3, 3)
    v = o.vertices_cam()
    ref = np.stack([o.scale[i] * o.canonical_vertices @ o.R[i].T + o.t[i] for i in range(3)])
    np.testing.assert_allclose(v, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(o.vertices_cam(2), ref[2], rtol=1e-5, atol=1e-6)
    assert json.loads((root / "sequence.json").read_text())["num_frames"] == 3
    with pytest.raises(IndexError):
        seq.frame(3)


def test_same_inputs_same_bytes(tmp_path):
    a, b = write_seq(tmp_path / "a"), write_seq(tmp_path / "b")
    for rel in ["frames/000002/rgb.png", "frames/000000/object_mask.png", "frames/000001/depth.png", "sequence.json"]:
        assert (a / rel).read_bytes() == (b / rel).read_bytes()


def _expect(root, match):
    with pytest.raises(FormatError, match=match):
        read_sequence(root)


def test_missing_and_unfinished(tmp_path):
    _expect(tmp_path / "nope", "not a folder")
    (tmp_path / "half").mkdir()
    _expect(tmp_path / "half", "sequence.json: missing")
    root = write_seq(tmp_path / "s")
    (root / "sequence.json").write_text("{not json")
    _expect(root, "invalid JSON")


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("format", "other/2", "format"),
        ("K", [[1, 0, 0], [0, 1, 0]], "3x3"),
        ("K", [[-5, 0, 1], [0, 5, 1], [0, 0, 1]], "focal"),
        ("K", [[5, 0, 1], [0, 5, 1], [0, 1, 1]], "last row"),
        ("num_frames", 0, "num_frames"),
        ("fps", -1, "fps"),
    ],
)
def test_bad_metadata(tmp_path, field, value, match):
    root = write_seq(tmp_path / "s")
    d = json.loads((root / "sequence.json").read_text())
    d[field] = value
    (root / "sequence.json").write_text(json.dumps(d))
    _expect(root, match)


def test_missing_field(tmp_path):
    root = write_seq(tmp_path / "s")
    d = json.loads((root / "sequence.json").read_text())
    del d["K"]
    (root / "sequence.json").write_text(json.dumps(d))
    _expect(root, "missing field.*K")


def test_frame_problems_are_all_reported(tmp_path):
    root = write_seq(tmp_path / "s", t=4)
    import shutil

    shutil.rmtree(root / "frames/000003")
    (root / "frames/000001/rgb.png").unlink()
    Image.fromarray(np.zeros((H + 1, W), np.uint8)).save(root / "frames/000002/human_mask.png")
    with pytest.raises(FormatError) as e:
        read_sequence(root)
    msg = str(e.value)
    assert "missing frame folder(s) 000003" in msg
    assert "000001/rgb.png: missing" in msg
    assert "000002/human_mask.png: size 40x31" in msg


def test_extra_frames(tmp_path):
    root = write_seq(tmp_path / "s", t=2)
    (root / "frames/000005").mkdir()
    _expect(root, "beyond num_frames")


def test_non_binary_and_empty_masks(tmp_path):
    root = write_seq(tmp_path / "s", t=2)
    m = np.where(disc(10, 10, 5), 255, 0).astype(np.uint8)
    m[0, 0] = 128
    Image.fromarray(m).save(root / "frames/000000/human_mask.png")
    _expect(root, "not binary")
    root = write_seq(tmp_path / "e", t=2)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(root / "frames/000001/human_mask.png")
    _expect(root, "human_mask.png: mask is empty")
    # a hidden object is fine in synthetic data (the full mask tells it is there) ...
    root = write_seq(tmp_path / "o", t=2)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(root / "frames/000001/object_mask.png")
    validate_sequence(root)
    # ... but not in real data, where an empty mask is a broken mask
    root = write_seq(tmp_path / "r", t=2, synthetic=False)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(root / "frames/000001/object_mask.png")
    _expect(root, "object_mask.png: mask is empty")


def test_bad_gt(tmp_path):
    root = write_seq(tmp_path / "s")
    d = dict(np.load(root / "gt/object.npz"))
    d["t"][1, 0] = np.nan
    np.savez(root / "gt/object.npz", **d)
    _expect(root, "object.npz: t contains NaN")
    d["t"][1, 0] = 0
    d["R"][0] *= 2
    np.savez(root / "gt/object.npz", **d)
    _expect(root, "not a rotation")
    d = dict(np.load(root / "gt/object.npz"))
    d["R"] = d["R"][:2]
    np.savez(root / "gt/object.npz", **d)
    _expect(root, r"expected \(3,3,3\)")
    root = write_seq(tmp_path / "h")
    d = dict(np.load(root / "gt/human.npz"))
    del d["joints"]
    np.savez(root / "gt/human.npz", **d)
    _expect(root, "missing array.*joints")


def test_writer_rejects_bad_input(tmp_path):
    meta = SequenceMeta(fps=15, width=W, height=H, K=[[50, 0, 20], [0, 50, 15], [0, 0, 1]], num_frames=2)
    w = SequenceWriter(tmp_path / "w", meta)
    ok = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="rgb must be"):
        w.write_frame(0, ok[:, :-1], disc(5, 5, 3), disc(5, 5, 3))
    with pytest.raises(ValueError, match="human_mask must be"):
        w.write_frame(0, ok, disc(5, 5, 3)[:-1], disc(5, 5, 3))
    with pytest.raises(ValueError, match="outside"):
        w.write_frame(2, ok, disc(5, 5, 3), disc(5, 5, 3))
    with pytest.raises(ValueError, match="contains NaN"):
        w.write_gt_human(np.full((2, 3, 3), np.nan), np.array([[0, 1, 2]]), np.zeros((2, 25, 3)), {})
    assert not (tmp_path / "w/sequence.json").exists()


def test_atomic_write_leaves_nothing_on_crash(tmp_path):
    target = tmp_path / "x" / "file.npz"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed")
    assert not target.exists()
    assert list((tmp_path / "x").iterdir()) == []


def test_atomic_write_gives_the_usual_permissions(tmp_path):
    import os
    import stat

    from intertrack.data.files import write_json_atomic

    umask = os.umask(0o022)
    try:
        write_json_atomic(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644


def test_saved_weights_get_the_usual_permissions(tmp_path):
    import os
    import stat

    import torch

    from intertrack.models.weights import save_state

    umask = os.umask(0o022)
    try:
        p = save_state(tmp_path / "w.safetensors", torch.nn.Linear(2, 2), {"x": 1})
    finally:
        os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o644


def test_find_sequences_and_caches_over_several_datasets(tmp_path):
    from intertrack.data.sequence import dataset_cache, find_sequences

    for ds, names in (("a", ["s0", "s1"]), ("b", ["s0"])):
        for n in names:
            write_seq(tmp_path / ds / "train" / n, t=2)
    (tmp_path / "b" / "train" / "unfinished").mkdir()
    a, b = tmp_path / "a", tmp_path / "b"
    assert find_sequences([a, b], "train") == [a / "train/s0", a / "train/s1", b / "train/s0"]
    assert find_sequences(a, "train") == find_sequences([a], "train")
    seqs, key_ab, _ = dataset_cache([a, b], "train", tmp_path / "c.npz", {"v": 1})
    _, key_a, _ = dataset_cache(a, "train", tmp_path / "c.npz", {"v": 1})
    assert len(seqs) == 3 and key_ab != key_a  # another sequence list, another cache
    (tmp_path / "e" / "train").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no finished sequences"):
        dataset_cache([tmp_path / "e"], "train", tmp_path / "d.npz", {})
    with pytest.raises(FileNotFoundError, match="no such folder"):
        find_sequences([a, tmp_path / "missing"], "train")


def test_camera_poses_round_trip_fall_back_and_are_validated(tmp_path):
    from intertrack.data.files import write_npz_atomic

    root = write_seq(tmp_path / "s")
    seq = read_sequence(root)
    assert seq.gt_camera() is None  # neither gt/camera.npz nor a synthetic camera in sequence.json
    d = json.loads((root / "sequence.json").read_text())
    d.update(R_cam_from_world=np.eye(3).tolist(), camera_centre_world=[0.0, 1.0, 2.0])  # extras sit at the top level
    (root / "sequence.json").write_text(json.dumps(d))
    R, c = read_sequence(root).gt_camera()  # an older synthetic sequence: its one fixed camera
    assert R.shape == (3, 3, 3) and np.array_equal(R[2], np.eye(3)) and np.array_equal(c[1], [0.0, 1.0, 2.0])
    writer = SequenceWriter(root, read_sequence(root).meta)
    turn = np.array([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]] for a in (0.0, 0.01, 0.02)])
    writer.write_gt_camera(turn, np.arange(9.0).reshape(3, 3))
    R, c = read_sequence(root).gt_camera()
    np.testing.assert_array_equal(R, turn)
    np.testing.assert_array_equal(c, np.arange(9.0).reshape(3, 3))
    validate_sequence(root)
    with pytest.raises(ValueError, match=r"camera poses must be R \(3,3,3\)"):
        writer.write_gt_camera(turn[:2], np.zeros((2, 3)))
    write_npz_atomic(root / "gt" / "camera.npz", R_cam_from_world=2 * turn, camera_centre_world=np.zeros((3, 3)))
    with pytest.raises(FormatError, match="R_cam_from_world is not a rotation"):
        validate_sequence(root)
