"""The mask network of `intertrack prepare --learned-masks`: the crop and its inverse against a
per-pixel reference, the network's shapes, start and gradients, its loss, the refiner's guard, the
training cache's targets, the training task through the shared loop, and that training teaches it
to undo a systematic mistake of its input masks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from intertrack.models.masknet import MaskNet, MaskNetConfig
from intertrack.prepare.masks_learned import MaskRefiner, crop, crop_box, paste
from intertrack.prepare.masks_train import crop_frame, mask_loss

cv2 = pytest.importorskip("cv2")


def _disc(shape, cx, cy, r):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def test_crop_box_is_a_square_around_every_mask():
    h = np.zeros((60, 80), bool)
    o = np.zeros((60, 80), bool)
    h[10:50, 20:30] = True
    o[30:40, 28:60] = True
    prob = np.zeros((60, 80), np.float32)
    prob[5:8, 25:27] = 0.9
    x0, y0, side = crop_box(h, o, prob, margin=0.1)
    ys, xs = np.nonzero(h | o | (prob > 0.5))
    assert x0 <= xs.min() and y0 <= ys.min() and x0 + side >= xs.max() + 1 and y0 + side >= ys.max() + 1
    assert side == pytest.approx(max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) * 1.2)
    assert crop_box(np.zeros_like(h), np.zeros_like(o)) is None


def test_crop_matches_a_per_pixel_reference():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (50, 70)).astype(np.float32)
    box, size = (-6.0, 4.0, 40.0), 40  # scale 1: no prefilter; reaches past the left edge
    out = crop(img, box, size)
    for v in range(0, size, 7):
        for u in range(0, size, 5):
            x, y = box[0] + (u + 0.5) * box[2] / size - 0.5, box[1] + (v + 0.5) * box[2] / size - 0.5
            xi, yi = round(x), round(y)
            want = img[yi, xi] if 0 <= xi < 70 and 0 <= yi < 50 else 0.0
            assert out[v, u] == pytest.approx(want, abs=1e-5)


def test_paste_inverts_crop():
    m = _disc((120, 160), 70, 60, 25) | _disc((120, 160), 100, 40, 8)
    box = crop_box(m, np.zeros_like(m), margin=0.2)
    c = crop(m.astype(np.float32), box, 64)
    logits = np.stack([1 - c, c]) * 4
    back, (rows, cols) = paste(logits, box, m.shape)
    rec = np.zeros_like(m)
    rec[rows, cols] = back.argmax(0) == 1
    assert (rec & m).sum() / (rec | m).sum() > 0.93
    assert back.shape[1:] == (rows.stop - rows.start, cols.stop - cols.start)


def test_untrained_network_returns_its_input_masks_and_has_gradients():
    net = MaskNet(MaskNetConfig(image_size=32, width=8, levels=3))
    rgb = torch.rand(2, 3, 32, 32)
    human = torch.zeros(2, 32, 32)
    obj = torch.zeros(2, 32, 32)
    human[:, 4:20, 4:12] = 1
    obj[:, 10:28, 14:30] = 1
    out = net(rgb, human * 0.8, human, obj)
    assert out.shape == (2, 3, 32, 32)
    cls = out.argmax(1)
    assert torch.equal(cls == 1, human.bool()) and torch.equal(cls == 2, obj.bool())
    target = torch.zeros(2, 32, 32, dtype=torch.long)
    target[:, 4:20, 4:14] = 1
    loss, parts = mask_loss(out, target, 0.5)
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    assert set(parts) == {"ce", "dice_person", "dice_object"}
    with pytest.raises(ValueError, match="32-px"):
        net(torch.rand(1, 3, 16, 16), *torch.zeros(3, 1, 16, 16))


def test_mask_loss_prefers_the_right_answer():
    target = torch.zeros(1, 8, 8, dtype=torch.long)
    target[0, 2:6, 2:6] = 2
    right = torch.nn.functional.one_hot(target, 3).permute(0, 3, 1, 2).float() * 6
    wrong = right[:, [0, 2, 1]]
    assert mask_loss(right, target, 0.5)[0] < 0.1 < mask_loss(wrong, target, 0.5)[0]


def test_crop_frame_targets_follow_the_gt_masks():
    gh, go = _disc((90, 120), 40, 45, 20), _disc((90, 120), 75, 45, 15)
    gh &= ~go
    rgb = np.zeros((90, 120, 3), np.uint8)
    c = crop_frame(rgb, np.zeros((90, 120), np.float32), gh, go, 48, 0.1, (gh, go))
    assert c["rgb"].shape == (48, 48, 3) and c["masks"].shape == (3, 48, 48) and c["target"].shape == (48, 48)
    area = lambda m: m.sum() / m.size  # noqa: E731
    box = crop_box(gh, go, None, 0.1)
    s = (48 / box[2]) ** 2
    assert area(c["target"] == 1) * 48 * 48 == pytest.approx(gh.sum() * s, rel=0.1)
    assert area(c["target"] == 2) * 48 * 48 == pytest.approx(go.sum() * s, rel=0.1)
    assert crop_frame(rgb, np.zeros((90, 120), np.float32), np.zeros_like(gh), np.zeros_like(go), 48, 0.1) is None


def test_refiner_with_untrained_weights_keeps_the_masks(tmp_path):
    from intertrack.models.weights import save_state

    cfg = MaskNetConfig(image_size=32, width=8, levels=3)
    path = save_state(tmp_path / "m.safetensors", MaskNet(cfg), {"net": cfg.to_dict()})
    ref = MaskRefiner(path)
    h = _disc((120, 160), 60, 60, 30)
    o = _disc((120, 160), 95, 60, 14) & ~h
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    nh, no = ref(rgb, h * 0.9, h, o)
    assert (nh & h).sum() / (nh | h).sum() > 0.9 and (no & o).sum() / (no | o).sum() > 0.85
    assert not (nh & no).any()
    e = np.zeros_like(h)
    assert ref(rgb, e.astype(np.float32), e, e)[0].sum() == 0


def test_learned_step_keeps_the_classical_object_where_the_network_drops_it():
    from intertrack.prepare.revisit import learned_masks as _learned_masks

    h, o = _disc((40, 40), 15, 20, 8), _disc((40, 40), 30, 20, 5)
    o &= ~h
    drop = lambda rgb, prob, hm, om: (hm | om, np.zeros_like(om))  # noqa: E731
    nh, no = _learned_masks(np.zeros((40, 40, 3), np.uint8), h, o, (drop, np.zeros((40, 40), np.uint8)))
    assert np.array_equal(no, o) and not (nh & no).any() and np.array_equal(nh, h)
    assert _learned_masks(None, h, o, None) == (h, o)


def test_missing_weights_say_how_to_go_on(tmp_path):
    from intertrack.errors import UserError
    from intertrack.prepare.run import PrepareConfig, prepare_video
    from test_prepare import FakeSegmenter, _clip

    _clip(tmp_path / "c", n=2)
    for weights, msg in ((None, "needs --masks-weights"), (tmp_path / "none.safetensors", "train one with")):
        cfg = PrepareConfig(qc="warn", learned_masks=True, masks_weights=weights)
        with pytest.raises(UserError, match=msg):
            prepare_video(tmp_path / "c", tmp_path / "s", box="66,36,38,38", K="150,150,80,60", segmenter=FakeSegmenter(),
                          config=cfg, progress=False)  # fmt: skip


def test_downscaled_crop_matches_blurring_the_whole_frame():
    """The crop reads only its window: the same as blurring the whole frame and sampling it
    bilinearly at each crop pixel's centre (a NumPy reference)."""
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 1, (90, 120)).astype(np.float32)
    box, size = (20.3, 10.7, 64.0), 24  # scale 0.375: prefiltered
    out = crop(img, box, size)
    blur = cv2.GaussianBlur(img, (0, 0), 0.5 * box[2] / size, borderType=cv2.BORDER_REPLICATE)
    for v in range(size):
        for u in range(size):
            x, y = box[0] + (u + 0.5) * box[2] / size - 0.5, box[1] + (v + 0.5) * box[2] / size - 0.5
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            fx, fy = x - x0, y - y0
            want = ((1 - fx) * (1 - fy) * blur[y0, x0] + fx * (1 - fy) * blur[y0, x0 + 1]
                    + (1 - fx) * fy * blur[y0 + 1, x0] + fx * fy * blur[y0 + 1, x0 + 1])  # fmt: skip
            assert out[v, u] == pytest.approx(want, abs=2e-3)


def _toy_crops(n, size, seed):
    """Crops whose input object mask always takes a red "hand" disc beside the object too, as the
    classical propagation takes a hand over a held object: the target has the hand as person."""
    rng = np.random.default_rng(seed)
    rgb = np.zeros((n, size, size, 3), np.uint8)
    masks = np.zeros((n, 3, size, size), np.uint8)
    target = np.zeros((n, size, size), np.uint8)
    for k in range(n):
        rgb[k] = rng.integers(60, 120, (size, size, 3))
        cx, cy, r = rng.uniform(10, size - 10), rng.uniform(10, size - 10), rng.uniform(5, 8)
        obj = _disc((size, size), cx, cy, r)
        a = rng.uniform(0, 2 * np.pi)
        hand = _disc((size, size), cx + r * np.cos(a), cy + r * np.sin(a), 4.5) & ~obj
        rgb[k][obj] = (40, 160, 40)
        rgb[k][hand] = (200, 60, 60)
        masks[k, 2] = np.where(obj | hand, 255, 0)
        target[k][obj], target[k][hand] = 2, 1
    return {"rgb": rgb, "masks": masks, "target": target}


def test_training_teaches_it_to_give_the_hand_back(tmp_path, monkeypatch):
    """The training task through the shared loop (cache, batches, loss, validation, weights): on
    crops whose input object mask always holds the hand too, the trained network's object IoU on
    held-out crops rises well above its input's (what an untrained network returns)."""
    from intertrack.models.training import LoopConfig
    from intertrack.prepare import masks_train

    files = {}
    for split, seed, n in (("train", 0, 64), ("val", 1, 16)):
        f = tmp_path / f"{split}.npz"
        np.savez(f, key=np.array("k"), name=np.array(split), **_toy_crops(n, 32, seed))
        files[split] = [f]
    monkeypatch.setattr(masks_train, "build_mask_cache", lambda data, split, out, **kw: files[split])
    cfg = masks_train.MaskTrainConfig(data=(tmp_path,), out=tmp_path / "run", image_size=32, width=8, levels=3, grey_aug=0.0,
                                      margin=0.2)  # fmt: skip
    torch.manual_seed(0)
    path = masks_train.train_masks(cfg, LoopConfig(steps=150, batch=16, lr=3e-3, warmup=10, ema=0.0, val_every=150),
                                   progress=False)  # fmt: skip
    val = json.loads((tmp_path / "run" / "log.jsonl").read_text().strip().splitlines()[-1])["val"]
    assert val["input_iou_object"] < 0.8 and val["iou_object"] > val["input_iou_object"] + 0.1, val
    ref = MaskRefiner(path)
    assert ref.net.cfg.image_size == 32 and ref.cfg.margin == cfg.margin  # the training crop, from the header


def _drawn_dataset(root, names, empty_first=()):
    """A dataset folder (``root/train/NAME``) of drawn clips as ``intertrack synth`` lays them out:
    test_prepare's person rectangle and moving square, their GT masks (the square off the person)."""
    from PIL import Image

    from intertrack.data import SequenceMeta, SequenceWriter
    from test_prepare import _clip

    for name in names:
        frames = root / "frames_src" / name
        gts = _clip(frames, n=3, vanish_at=0 if name in empty_first else None)
        meta = SequenceMeta(fps=15, width=160, height=120, K=[[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]], num_frames=3,
                            category="box", object_id="x", body_model="none", source="test")  # fmt: skip
        w = SequenceWriter(root / "train" / name, meta)
        for i, gt in enumerate(gts):
            rgb = np.asarray(Image.open(frames / f"{i:04d}.png"))
            person = np.zeros_like(gt)
            person[20:110, 10:40] = True
            w.write_frame(i, rgb, person & ~gt, gt)
        w.finish()


def test_cache_prepares_each_clip_once_and_skips_what_prepare_cannot_run(tmp_path, monkeypatch):
    """build_mask_cache end to end on drawn clips (the pose model a stand-in): each clip prepared
    once (a rerun, and a rerun with a second dataset, prepare only what is new), its crops and
    targets cached, a clip with no object in frame 0 marked skipped, prepare's warnings kept quiet."""
    import logging

    import intertrack.body.mediapipe_pose as mp
    from intertrack.prepare import masks_train
    from test_prepare import FakeSegmenter

    calls = []
    monkeypatch.setattr(mp, "PoseWorker", lambda **kw: calls.append(kw) or FakeSegmenter())
    _drawn_dataset(tmp_path / "A", ["a0", "a1", "empty"], empty_first=("empty",))
    _drawn_dataset(tmp_path / "B", ["a0"])
    level = logging.getLogger("intertrack.prepare").level
    files = masks_train.build_mask_cache(tmp_path / "A", "train", tmp_path / "run", image_size=32, progress=False)
    assert len(files) == 2 and len(calls) == 2
    assert len(list((tmp_path / "run" / "prepared").glob("empty-*.skip"))) == 1
    assert logging.getLogger("intertrack.prepare").level == level
    z = np.load(files[0])
    assert z["rgb"].shape == (3, 32, 32, 3) and z["masks"].shape == (3, 3, 32, 32) and z["target"].shape == (3, 32, 32)
    assert set(np.unique(z["target"])) == {0, 1, 2}
    assert (z["masks"][:, 2] > 127).mean() > 0.05  # the prepared object mask is in the crop
    again = masks_train.build_mask_cache([tmp_path / "A", tmp_path / "B"], "train", tmp_path / "run", image_size=32,
                                         progress=False)  # fmt: skip
    assert len(again) == 3 and len(calls) == 3 and again[:2] == files  # only B's clip is new
