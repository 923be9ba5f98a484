import numpy as np
import pytest
import torch

from intertrack.data import SequenceMeta, SequenceWriter, read_sequence
from intertrack.object.visibility import (
    visibility_from_masks,
    visibility_from_points,
    visibility_from_sequence_masks,
    visibility_sequence,
)

from seq_fixture import disc, write_seq

W, H = 160, 120
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])


def slab(x0, x1, y0, y1, z, step):
    xs, ys = np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], -1)


OBJECT = slab(-0.2, 0.2, -0.2, 0.2, 2.0, 0.4 / 29)  # 30 x 30 points, ~1 frame px apart


def human(x0, x1, z=1.5):
    return slab(x0, x1, -0.4, 0.4, z, 0.004)  # dense: covers every crop pixel it spans


def test_human_in_front_hides_everything():
    assert visibility_from_points(human(-0.4, 0.4), OBJECT, K, (W, H)) == pytest.approx(0.0, abs=0.01)


def test_human_beside_or_behind_hides_nothing():
    assert visibility_from_points(human(0.25, 0.65), OBJECT, K, (W, H)) == 1.0
    assert visibility_from_points(human(-0.4, 0.4, z=3.0), OBJECT, K, (W, H)) == 1.0


@pytest.mark.parametrize("edge", [-0.1, -0.05, 0.0, 0.05, 0.1])
def test_human_covering_part_of_the_object_leaves_the_rest_visible(edge):
    """A human slab from x = -0.5 to ``edge`` at z = 1.5 in front of the object (z = 2): the visible
    share is that of the object's points whose projection lies right of the projected edge (the pinhole
    geometry worked out here; measured within 0.005 of it)."""
    fx, cx = K[0, 0], K[0, 2]
    expected = float((cx + fx * OBJECT[:, 0] / 2.0 > cx + fx * edge / 1.5).mean())  # 5/6, 2/3, 1/2, 1/3, 1/6
    v = visibility_from_points(human(-0.5, edge), OBJECT, K, (W, H))
    assert v == pytest.approx(expected, abs=0.02)


def test_degenerate_cases_give_one():
    h = human(-0.4, 0.4)
    assert visibility_from_points(h, np.zeros((0, 3)), K, (W, H)) == 1.0  # no object points
    assert visibility_from_points(h, OBJECT * [1, 1, -1], K, (W, H)) == 1.0  # object behind the camera
    assert visibility_from_points(h, OBJECT + np.array([5.0, 0, 0]), K, (W, H)) == 1.0  # object out of the frame
    assert visibility_from_points(np.zeros((0, 3)), OBJECT, K, (W, H)) == 1.0  # no human


def test_out_of_frame_object_points_are_ignored():
    # the object runs past the right edge (u in [147.5, 177.5], W = 160); the human hides all of
    # its in-frame part: what is outside the frame counts neither as visible nor as hidden
    obj = OBJECT + np.array([1.1, 0.0, 0.0])
    h = slab(0.55, 0.8, -0.4, 0.4, 1.5, 0.004)  # u in [135, 160]
    assert visibility_from_points(h, obj, K, (W, H)) == pytest.approx(0.0, abs=0.05)
    assert visibility_from_points(h, obj, K, (W + 40, H)) > 0.5  # a wider frame sees the rest


def test_sequence_matches_frames_and_accepts_tensors():
    hs = [human(-0.4, 0.4), human(0.25, 0.65), human(-0.5, 0.0)]
    n = min(len(h) for h in hs)
    hs = np.stack([h[:n] for h in hs])  # truncated slabs: still three different occlusions
    objs = np.stack([OBJECT, OBJECT + np.array([0.01, 0, 0]), OBJECT])
    Ks = np.stack([K, K, K * [[1.1], [1.1], [1]]])
    seq = visibility_sequence(torch.from_numpy(hs).float(), objs, Ks, (W, H), progress=True)
    assert seq.shape == (3,) and seq.dtype == np.float32
    one = [visibility_from_points(hs[i], objs[i], Ks[i], (W, H)) for i in range(3)]
    np.testing.assert_allclose(seq, one, atol=1e-6)
    assert np.all((seq >= 0) & (seq <= 1))


def test_visibility_errors():
    h = human(-0.4, 0.4)
    with pytest.raises(ValueError, match="human_points"):
        visibility_from_points(h[:, :2], OBJECT, K, (W, H))
    with pytest.raises(ValueError, match="object_points"):
        visibility_from_points(h, OBJECT[None], K, (W, H))
    with pytest.raises(ValueError, match="object_points"):
        visibility_from_points(h, OBJECT * np.nan, K, (W, H))
    with pytest.raises(ValueError, match="K"):
        visibility_from_points(h, OBJECT, np.eye(4), (W, H))
    with pytest.raises(ValueError, match="image_size"):
        visibility_from_points(h, OBJECT, K, (W, 0))
    with pytest.raises(ValueError, match="frames"):
        visibility_sequence(np.zeros((2, 5, 3)), np.zeros((3, 5, 3)), K, (W, H))


def test_visibility_from_masks():
    full = np.zeros((10, 10), bool)
    full[2:6, 2:6] = True
    vis = full.copy()
    vis[2:4] = False
    assert visibility_from_masks(vis, full) == pytest.approx(0.5)
    assert visibility_from_masks(full, full) == 1.0
    assert visibility_from_masks(np.zeros_like(full), full) == 0.0
    noisy = vis.copy()
    noisy[8, 8] = True  # visible pixel outside the full mask: label noise, not counted
    assert visibility_from_masks(noisy, full) == pytest.approx(0.5)
    assert visibility_from_masks(vis, np.zeros_like(full)) == 0.0  # object out of view: nothing of it is seen
    assert visibility_from_masks(vis.astype(np.uint8) * 255, full.astype(np.uint8) * 255) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="object_full_mask"):
        visibility_from_masks(vis, full[:5])
    with pytest.raises(ValueError, match="object_mask"):
        visibility_from_masks(vis[None], full[None])


def test_visibility_from_sequence_masks(tmp_path):
    meta = SequenceMeta(fps=15, width=40, height=30, K=K.tolist(), num_frames=3, category="box",
                        object_id="proc-box-0", body_model="anny", source="test")  # fmt: skip
    w = SequenceWriter(tmp_path / "syn", meta)
    full = disc(24, 15, 6)
    for i, cx in enumerate([5, 20, 24]):  # person beside, over part of, over all of the object
        hm = disc(cx, 15, 8)
        rgb = np.zeros((30, 40, 3), np.uint8)
        w.write_frame(i, rgb, hm, full & ~hm, object_full_mask=full, depth=np.ones((30, 40), np.float32))
    seq = read_sequence(w.finish())
    got = visibility_from_sequence_masks(seq)
    assert got is not None and got.shape == (3,) and got.dtype == np.float32
    assert got[0] == 1.0 and 0 < got[1] < 1 and got[2] == 0.0
    for i in range(3):
        f = seq.frame(i)
        assert got[i] == pytest.approx((f.object_mask & f.object_full_mask).sum() / f.object_full_mask.sum())
    real = read_sequence(write_seq(tmp_path / "real", t=2, synthetic=False))
    assert visibility_from_sequence_masks(real) is None
    with pytest.raises(ValueError, match="seq"):
        visibility_from_sequence_masks("not a sequence")


def test_training_and_tracking_share_one_mask_visibility_as_the_object_leaves_the_frame(tmp_path):
    """The object (a 10 x 10 px square) slides out of the right edge while the person covers some
    of it: fully in view and half hidden (50 of 100 px), half out of the frame with 20 of its 50
    in-frame px hidden (0.6: the share of what is in the frame), and out of the frame (empty masks:
    0, no evidence of the object). TOPNet's training inputs (gt_visibility) and the tracker's
    --visibility masks (visibility_from_masks, visibility_from_sequence_masks) give those values."""
    from intertrack.object.topnet_data import gt_visibility

    meta = SequenceMeta(fps=15, width=40, height=30, K=K.tolist(), num_frames=3, category="box",
                        object_id="proc-box-0", body_model="anny", source="test")  # fmt: skip
    w = SequenceWriter(tmp_path / "exit", meta)
    for i, (x0, hidden_cols) in enumerate([(20, slice(20, 25)), (35, slice(35, 37)), (45, slice(0, 0))]):
        full = np.zeros((30, 40), bool)
        full[10:20, x0:x0 + 10] = True  # numpy clips the columns past the frame's edge
        hm = np.zeros((30, 40), bool)
        hm[5:25, 0:3] = True  # the person: somewhere in every frame
        hm[10:20, hidden_cols] = True
        w.write_frame(i, np.zeros((30, 40, 3), np.uint8), hm, full & ~hm, object_full_mask=full,
                      depth=np.ones((30, 40), np.float32))  # fmt: skip
    seq = read_sequence(w.finish())
    expected = np.array([50 / 100, 30 / 50, 0.0], np.float32)
    np.testing.assert_allclose(gt_visibility(seq), expected, rtol=1e-6)
    np.testing.assert_allclose(visibility_from_sequence_masks(seq), expected, rtol=1e-6)
    obj, _, full = seq.masks()  # what the object stage reads for --visibility masks
    assert [visibility_from_masks(o, f) for o, f in zip(obj, full, strict=True)] == pytest.approx(expected.tolist())
