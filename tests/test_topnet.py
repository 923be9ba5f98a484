"""TOPNet: model variants, inputs, SO(3) window averaging, training (resume), weights."""

from __future__ import annotations

import importlib.util
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from intertrack.data import FormatError, read_sequence
from intertrack.data.files import write_npz_atomic
from intertrack.models.topnet import (
    CATEGORIES,
    TOPNet,
    TOPNetConfig,
    category_index,
    human_feature_dim,
)
from intertrack.models.training import LoopConfig
from intertrack.models.weights import load_state, save_state
from intertrack.object.rotation import (
    estimate_rotations,
    load_topnet,
    predict_rotations,
    window_starts,
)
from intertrack.object.topnet_data import (
    TopNetCache,
    TOPNetInputs,
    build_cache,
    crop_box,
    gt_visibility,
    human_features,
    render_crops,
    sequence_inputs,
    velocity_mask,
)
from intertrack.object.topnet_train import (
    TOPNET_LOOP,
    TopNetTask,
    TopNetTrainConfig,
    sample_batch,
    train_topnet,
)
from intertrack.ops.crop import mask_box, square_box
from intertrack.ops.rotations import (
    axis_angle_to_matrix,
    geodesic_distance,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    random_rotations,
    rotation_6d_to_matrix,
)
from intertrack.structures.body import BodyParams

from seq_fixture import disc, write_seq

TINY = dict(image_size=16, cnn_widths=(4, 8), cnn_double=(False, True), image_dim=8, human_dim=12, human_hidden=8,
            category_dim=4, pos_dim=8, d_model=16, layers=1, heads=2, ff_dim=16)  # fmt: skip


def _inputs(t: int, cfg: TOPNetConfig, seed: int = 0) -> TOPNetInputs:
    g = np.random.default_rng(seed)
    s = cfg.image_size
    return TOPNetInputs(g.integers(0, 255, (t, s, s, 3), dtype=np.uint8), np.full((t, s, s), 255, np.uint8),
                        g.normal(size=(t, cfg.human_dim)).astype(np.float32), g.uniform(size=t).astype(np.float32),
                        "box")  # fmt: skip


@pytest.mark.parametrize("variant", [{}, {"use_human": False}, {"temporal": False}])
def test_variants_shapes(variant):
    torch.manual_seed(0)
    cfg = TOPNetConfig(**TINY, **variant)
    m = TOPNet(cfg).eval()
    x = torch.randn(2, 5, 3, 16, 16)
    human = None if not cfg.use_human else torch.randn(2, 5, 12)
    out = m(x, human, torch.rand(2, 5), torch.tensor([0, len(CATEGORIES)]))
    assert out.shape == (2, 5, 6) and torch.isfinite(out).all()
    if cfg.use_human:
        with pytest.raises(ValueError, match="human features"):
            m(x, torch.randn(2, 5, 7), torch.rand(2, 5), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="images must be"):
        m(torch.randn(2, 5, 3, 8, 8), human, torch.rand(2, 5), torch.tensor([0, 1]))
    assert TOPNetConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg


def test_per_frame_model_ignores_other_frames():
    torch.manual_seed(0)
    m = TOPNet(TOPNetConfig(**TINY, temporal=False)).eval()
    x, h = torch.randn(1, 4, 3, 16, 16), torch.randn(1, 4, 12)
    v, c = torch.rand(1, 4), torch.tensor([2])
    x2 = x.clone()
    x2[:, 1:] = torch.randn(1, 3, 3, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(m(x, h, v, c)[:, 0], m(x2, h, v, c)[:, 0])
        m_t = TOPNet(TOPNetConfig(**TINY)).eval()
        assert not torch.allclose(m_t(x, h, v, c)[:, 0], m_t(x2, h, v, c)[:, 0])


def test_categories_match_synth():
    from intertrack.synth.objects.canonical import CATEGORIES as SYNTH

    assert tuple(SYNTH) == CATEGORIES
    cfg = TOPNetConfig()
    assert category_index(cfg, "chair") == 0 and category_index(cfg, "spaceship") == len(CATEGORIES)


@pytest.mark.parametrize("t", [1, 5, 70])
def test_predict_short_and_long_sequences(t):
    torch.manual_seed(0)
    m = TOPNet(TOPNetConfig(**TINY))
    R = predict_rotations(m, _inputs(t, m.config), window=64, batch=8)
    assert R.shape == (t, 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(t, 3, 3), atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(t), atol=1e-5)
    assert m.training  # the mode is restored


def test_window_starts_cover_every_frame():
    assert window_starts(5, 64) == [0]
    assert window_starts(10, 4) == list(range(7))
    assert window_starts(10, 4, stride=4) == [0, 4, 6]


class _Stub(TOPNet):
    """Known per-window outputs: frame features carry the frame index; a window starting at s
    predicts, for each of its frames, a rotation about z by ``angle(frame, s)``."""

    def __init__(self, angle, base=None):
        super().__init__(TOPNetConfig(**TINY))
        self.angle, self.base = angle, base if base is not None else torch.eye(3)

    def encode_frames(self, images, human, visibility, category):
        t = images.shape[1]
        self._offset = getattr(self, "_offset", 0)
        f = torch.arange(self._offset, self._offset + t, dtype=torch.float32)[None, :, None]
        self._offset += t
        return f

    def decode(self, frames, positions=None):
        idx = frames[..., 0].long()  # (B, w)
        s = idx[:, :1].expand_as(idx)
        a = self.angle(idx.double(), s.double())
        Rz = axis_angle_to_matrix(torch.stack([torch.zeros_like(a), torch.zeros_like(a), a], -1)).float()
        return matrix_to_rotation_6d(self.base @ Rz)


def test_window_average_constant_rotation_is_exact():
    base = random_rotations(1, generator=torch.Generator().manual_seed(3))[0]
    m = _Stub(lambda f, s: torch.zeros_like(f), base=base)
    R = predict_rotations(m, _inputs(20, m.config), window=6, batch=4)
    torch.testing.assert_close(R, base.expand(20, 3, 3), atol=1e-6, rtol=0)


def test_window_average_is_the_mean_over_covering_windows():
    # rotations about one axis: the chordal mean is the rotation by atan2(mean sin, mean cos)
    t, w = 12, 4
    m = _Stub(lambda f, s: 0.05 * f + 0.1 * torch.sin(3.0 * s + f))
    R = predict_rotations(m, _inputs(t, m.config), window=w, batch=3).double()
    for f in range(t):
        ss = torch.arange(max(0, f - w + 1), min(f, t - w) + 1).double()
        a = 0.05 * f + 0.1 * torch.sin(3.0 * ss + f)
        mean = torch.atan2(a.sin().mean(), a.cos().mean())
        assert math.isclose(float(torch.atan2(R[f, 1, 0], R[f, 0, 0])), float(mean), abs_tol=1e-5)


def test_window_average_of_noisy_copies_returns_the_truth():
    g = torch.Generator().manual_seed(0)
    truth = random_rotations(30, generator=g)
    noise = {}

    class Noisy(_Stub):
        def decode(self, frames, positions=None):
            idx = frames[..., 0].long()
            out = []
            for row in idx:
                key = int(row[0])
                if key not in noise:
                    noise[key] = axis_angle_to_matrix(0.15 * torch.randn(len(row), 3, generator=g))
                out.append(truth[row] @ noise[key])
            return matrix_to_rotation_6d(torch.stack(out))

    m = Noisy(None)
    R = predict_rotations(m, _inputs(30, m.config), window=10, batch=5)
    err = geodesic_distance(R, truth)
    single = torch.cat([geodesic_distance(truth[k : k + 10] @ n, truth[k : k + 10]) for k, n in noise.items()])
    assert err.mean() < 0.5 * single.mean()


# --- human features -------------------------------------------------------------------------------
def test_human_feature_layout_and_velocities():
    t, j, p, fps = 5, 25, 35, 15.0
    g = torch.Generator().manual_seed(0)
    ts = torch.arange(t, dtype=torch.float32)[:, None, None]
    a, b, c = torch.randn(1, j, 3, generator=g), torch.randn(1, j, 3, generator=g), torch.randn(1, j, 3, generator=g)
    joints = a + b * ts + c * ts**2
    go, pose = 0.3 * torch.randn(t, 3, generator=g), 0.3 * torch.randn(t, p, 3, generator=g)
    f = human_features(joints, go, pose, fps)
    assert f.shape == (t, human_feature_dim(p)) == (t, 366)
    assert human_feature_dim(23) == 294  # the paper's SMPL-H layout: 150 + 24 x 6
    per_joint = f[:, : 6 * j].reshape(t, j, 6)
    rel = joints - joints[:, :1]
    torch.testing.assert_close(per_joint[..., :3], rel)
    # by hand: central difference x fps / 2 of the relative positions; the ends copy their neighbour
    b_rel, c_rel = b - b[:, :1], c - c[:, :1]
    for i in range(t):
        k = min(max(i, 1), t - 2)
        expect = (b_rel + 2 * c_rel * k)[0] * fps  # exact for a quadratic
        torch.testing.assert_close(per_joint[i, :, 3:], expect, atol=1e-4, rtol=1e-4)
    assert (per_joint[:, 0] == 0).all()  # the pelvis is the origin
    rots = f[:, 6 * j :].reshape(t, 1 + p, 6)
    torch.testing.assert_close(rots[:, 0], matrix_to_rotation_6d(axis_angle_to_matrix(go)))
    torch.testing.assert_close(rots[:, 7], matrix_to_rotation_6d(axis_angle_to_matrix(pose[:, 6])))
    m = velocity_mask(j, f.shape[1])
    assert int(m.sum()) == 3 * j and m[3:6].all() and not m[:3].any() and not m[6 * j :].any()


# --- data path ------------------------------------------------------------------------------------
def test_crop_box_and_small_object_fallback():
    om, hm = disc(28, 15, 6), disc(10, 15, 6)
    assert crop_box(om, hm) == square_box(mask_box(om), scale=1.5)
    tiny = np.zeros_like(om)
    tiny[15, 28:33] = True  # 5 pixels < 30
    assert crop_box(tiny, hm) == square_box(mask_box(tiny | hm), scale=1.0)
    with pytest.raises(ValueError, match="neither"):
        crop_box(np.zeros_like(om), np.zeros_like(om))


def test_sequence_inputs_crops_and_visibility(tmp_path):
    root = write_seq(tmp_path / "s", t=3)
    seq = read_sequence(root)
    vis = gt_visibility(seq)
    for i in range(3):  # visible / unoccluded object pixels, by hand from the fixture's discs
        full = disc(28, 15, 6)
        assert math.isclose(vis[i], (full & ~disc(10 + i, 15, 6)).sum() / full.sum(), rel_tol=1e-6)
    human = np.zeros((3, 12), np.float32)
    inp = sequence_inputs(seq, human, vis, image_size=16)
    assert inp.rgb.shape == (3, 16, 16, 3) and inp.mask.shape == (3, 16, 16) and len(inp) == 3
    f0 = seq.frame(0)
    np.testing.assert_allclose(inp.boxes[0], crop_box(f0.object_mask, f0.human_mask))
    # the object (disc centre) is inside the mask; the crop corners (outside both discs) are not
    assert inp.mask[0, 8, 8] == 255 and inp.mask[0, 0, 15] == 0
    img = render_crops(torch.as_tensor(inp.rgb)[None], torch.as_tensor(inp.mask)[None], 16, inp.context)
    bg = (0 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(img[0, 0, :, 0, 15], bg)  # background zeroed before normalisation
    # one code path: a training crop with context renders (without jitter) exactly the test crop
    ctx = sequence_inputs(seq, human, vis, image_size=16, context=1.25)
    assert ctx.rgb.shape[1] == 20
    img_ctx = render_crops(torch.as_tensor(ctx.rgb)[None], torch.as_tensor(ctx.mask)[None], 16, ctx.context)
    torch.testing.assert_close(img_ctx, img, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="visibility"):
        sequence_inputs(seq, human, vis[:2], image_size=16)


def test_a_frame_with_no_mask_pixel_takes_the_nearest_frames_box(tmp_path):
    """Furniture can hide person and object in a frame: its crop is the nearest usable frame's box
    with an empty mask (nothing to see); no usable frame at all is a clear error."""
    from PIL import Image

    root = write_seq(tmp_path / "s", t=4)
    blank = np.zeros(np.asarray(Image.open(root / "frames/000001/human_mask.png")).shape, np.uint8)
    for name in ("human_mask.png", "object_mask.png"):
        Image.fromarray(blank).save(root / "frames/000001" / name)
    seq = read_sequence(root, validate=False)
    ref = sequence_inputs(write_seq(tmp_path / "ref", t=4), np.zeros((4, 12), np.float32), np.ones(4), image_size=16)
    inp = sequence_inputs(seq, np.zeros((4, 12), np.float32), np.ones(4), image_size=16)
    np.testing.assert_array_equal(inp.boxes[1], inp.boxes[0])  # frames 0 and 2 are equally near: the first
    assert (inp.mask[1] == 0).all() and inp.rgb[1].any()
    np.testing.assert_array_equal(inp.boxes[[0, 2, 3]], ref.boxes[[0, 2, 3]])
    for i in (0, 2, 3):
        for name in ("human_mask.png", "object_mask.png"):
            Image.fromarray(blank).save(root / f"frames/{i:06d}" / name)
    with pytest.raises(FormatError, match="in every frame"):
        sequence_inputs(read_sequence(root, validate=False), np.zeros((4, 12), np.float32), np.ones(4), image_size=16)


def test_sequence_without_object_masks_is_a_clear_error(tmp_path):
    root = write_seq(tmp_path / "s", t=2, synthetic=False)
    seq = read_sequence(root)
    with pytest.raises(FormatError, match="object_full_mask"):
        gt_visibility(seq)
    for p in root.glob("frames/*/object_mask.png"):
        p.unlink()
    with pytest.raises(FormatError, match=r"object_mask\.png"):
        sequence_inputs(read_sequence(root, validate=False), np.zeros((2, 12), np.float32), np.ones(2), image_size=16)


# --- training -------------------------------------------------------------------------------------
def _anny_seq(root: Path, t: int, seed: int) -> Path:
    """A fixture sequence whose gt/human.npz carries full Anny parameters (35 pose joints)."""
    write_seq(root, t=t, seed=seed)
    g = np.random.default_rng(seed)
    with np.load(root / "gt" / "human.npz") as z:
        d = {k: z[k] for k in ("vertices", "faces", "joints")}
    d.update(param_global_orient=g.normal(scale=0.3, size=(t, 3)).astype(np.float32),
             param_body_pose=g.normal(scale=0.1, size=(t, 35, 3)).astype(np.float32),
             param_shape=np.full((t, 6), 0.5, np.float32), param_transl=g.normal(size=(t, 3)).astype(np.float32),
             param_scale=np.ones(t, np.float32))  # fmt: skip
    write_npz_atomic(root / "gt" / "human.npz", **d)
    return root


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    ds = tmp_path_factory.mktemp("ds")
    _anny_seq(ds / "train" / "a", 8, 0)
    _anny_seq(ds / "train" / "b", 8, 1)
    _anny_seq(ds / "val" / "c", 6, 2)
    return ds


def _cfg(ds: Path, out: Path, **kw) -> TopNetTrainConfig:
    base = dict(data=ds, val_data=ds, out=out, window=4, image_size=16, val_window=4)
    return TopNetTrainConfig(**{**base, **kw})


def _loop(**kw) -> LoopConfig:
    return replace(TOPNET_LOOP, **{"steps": 5, "batch": 2, "val_every": 2, "save_every": 2, "warmup": 2, "threads": 1,
                                   "seed": 3, **kw})  # fmt: skip


def test_train_resume_equals_uninterrupted(tiny_dataset, tmp_path):
    full = train_topnet(_cfg(tiny_dataset, tmp_path / "full"), _loop(), progress=False)
    part = tmp_path / "part"
    train_topnet(_cfg(tiny_dataset, part), _loop(stop_step=3), progress=False)
    assert torch.load(part / "checkpoint.pt", weights_only=False)["step"] == 3
    resumed = train_topnet(_cfg(tiny_dataset, part), _loop(), progress=False)
    a, b = load_topnet(full).state_dict(), load_topnet(resumed).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(r) for r in (part / "log.jsonl").read_text().splitlines()]
    ref = [json.loads(r) for r in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    assert [r["val"]["step"] for r in ref if "val" in r] == [2, 4, 5]
    assert [r["val"]["step"] for r in rows if "val" in r] == [2, 3, 4, 5]  # the stop at 3 validates too
    assert "val_constant" in rows[0] and "chamfer_cm" in rows[1]["val"] and "deg" in rows[-1]["val"]
    meta = load_state(full)[1]
    assert meta["model"] == "topnet" and meta["complete"] and meta["train"]["betas"] == "(0.95, 0.999)"
    # --init-from: TOPNet weights of this configuration only
    more = train_topnet(_cfg(tiny_dataset, tmp_path / "more"), _loop(steps=6, init_from=full), progress=False)
    assert load_state(more)[1]["step"] == 6
    with pytest.raises(ValueError, match="not TOPNet weights of this configuration"):
        train_topnet(_cfg(tiny_dataset, tmp_path / "other", use_human=False), _loop(init_from=full), progress=False)


def test_a_batch_is_the_same_however_it_is_split(tiny_dataset, tmp_path):
    task = TopNetTask(_cfg(tiny_dataset, tmp_path), progress=False)
    idx, seeds = np.arange(task.train_size())[[0, 1, 1, 0]], np.array([5, 6, 7, 8])
    whole = task.make_batch(idx, seeds)
    halves = [task.make_batch(idx[a : a + 2], seeds[a : a + 2]) for a in (0, 2)]
    for k, v in whole.items():
        if k != "dropout_seed":
            torch.testing.assert_close(torch.cat([h[k] for h in halves]), v, rtol=0, atol=0)


def test_training_on_several_datasets_caches_their_train_splits_together(tiny_dataset, tmp_path):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(tiny_dataset / "train" / "a", other / "train" / "z")
    path = train_topnet(_cfg((tiny_dataset, other), tmp_path / "run", val_data=tiny_dataset), _loop(steps=2), progress=False)
    meta = load_state(path)[1]
    assert sorted(meta["train_sequences"]) == ["a", "b", "z"] and len(meta["train"]["data"]) == 2
    assert json.loads((tmp_path / "run" / "config.json").read_text())["data"] == [str(tiny_dataset), str(other)]


def test_time_reversal_flips_velocities(tiny_dataset, tmp_path):
    cfg = _cfg(tiny_dataset, tmp_path, human_noise=0.0, visibility_noise=0.0, augment=False, category_dropout=0.0,
               reverse_prob=0.0, roll_deg=0.0, body_error_deg=0.0)
    cache = TopNetCache(build_cache(tiny_dataset, "train", tmp_path / "c.npz", image_size=16, context=1.25, progress=False))
    starts = np.array([0])
    vm = velocity_mask(25, cache.human.shape[1])
    fwd = sample_batch(cache, starts, cfg, [4, 4], torch.Generator().manual_seed(0), vm, 10, batch=2)
    cfg.reverse_prob = 1.0
    bwd = sample_batch(cache, starts, cfg, [4, 4], torch.Generator().manual_seed(0), vm, 10, batch=2)
    torch.testing.assert_close(bwd["target"], fwd["target"].flip(1))
    torch.testing.assert_close(bwd["human"][..., ~vm], fwd["human"].flip(1)[..., ~vm])
    torch.testing.assert_close(bwd["human"][..., vm], -fwd["human"].flip(1)[..., vm])
    assert (fwd["category"] == 4).all()


def test_estimate_rotations_high_level(tiny_dataset, tmp_path):
    torch.manual_seed(0)
    m = TOPNet(TOPNetConfig(image_size=16, cnn_widths=(4, 8), cnn_double=(False, False), d_model=16, layers=1, heads=2))
    path = save_state(tmp_path / "w.safetensors", m, {"model": "topnet", "config": m.config.to_json()})
    seq = read_sequence(tiny_dataset / "val" / "c")
    params = BodyParams.from_numpy(seq.gt_human().params)
    R = estimate_rotations(seq, params, gt_visibility(seq), weights=path, window=4)
    assert R.shape == (6, 3, 3) and R.dtype == np.float32
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


# --- weights --------------------------------------------------------------------------------------
def test_weights_error_paths(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match=r"nope\.safetensors"):
        load_topnet(tmp_path / "nope.safetensors")
    import intertrack.models.weights as weights

    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="intertrack train topnet"):
        load_topnet()
    other = save_state(tmp_path / "x.safetensors", torch.nn.Linear(2, 2), {"model": "corrae"})
    with pytest.raises(ValueError, match="not TOPNet"):
        load_topnet(other)


PACKAGED = ["topnet", "topnet_nohuman", "topnet_frame"]
# 32 frames each of a chair and a box sequence of the ProciGen-Video val split (tests/test_topnet_heldout.py)
HELD_OUT = Path(__file__).parent / "data" / "topnet_heldout.npz"


def _held_out_degrees(model: TOPNet | torch.Tensor, category: str) -> float:
    """Mean rotation error (degrees) against the GT of the bundled held-out frames of ``category``
    of a model's rotations, or of one constant (3, 3) rotation for every frame."""
    with np.load(HELD_OUT) as d:
        inp = TOPNetInputs(d[f"{category}_rgb"], d[f"{category}_mask"], d[f"{category}_human"].astype(np.float32),
                           d[f"{category}_visibility"], category, context=float(d[f"{category}_context"]))  # fmt: skip
        R_gt = torch.from_numpy(d[f"{category}_R"]).double()
    R = model.expand_as(R_gt) if isinstance(model, torch.Tensor) else predict_rotations(model, inp).double()
    return float(torch.rad2deg(geodesic_distance(R, R_gt)).mean())


@pytest.mark.parametrize("name", PACKAGED)
def test_packaged_weights_load_and_beat_the_constant_predictor(name, tmp_path):
    """Each packaged variant, run now on held-out frames, beats the per-category constant rotation
    it was trained beside, and a variant that reads the body beats the one without it (the numbers
    its training recorded in the file are not what is checked)."""
    from intertrack.models.weights import WEIGHTS_DIR

    path = WEIGHTS_DIR / f"{name}.safetensors"
    if not path.is_file():
        pytest.skip(f"{path.name} not trained yet")
    assert path.stat().st_size < 5e6
    m = load_topnet(path)
    _, meta = load_state(path)
    nohuman = WEIGHTS_DIR / "topnet_nohuman.safetensors"
    for category in ("chair", "box"):
        err = _held_out_degrees(m, category)
        err_const = _held_out_degrees(torch.tensor(meta["category_mean_rotation"][category], dtype=torch.float64), category)
        # measured: with the body 2.3-4.6 deg, without it 14-15 deg; the constant 38-49 deg
        assert err < 0.5 * err_const, (category, err, err_const)
        if m.config.use_human and nohuman.is_file():
            err_blind = _held_out_degrees(load_topnet(nohuman), category)
            assert err < 10.0 and err < 0.6 * err_blind, (category, err, err_blind)
    root = write_seq(tmp_path / "s", t=3)
    rest = human_features(torch.zeros(3, 25, 3), torch.zeros(3, 3), torch.zeros(3, 35, 3), 15.0)  # a valid (rest) body
    inp = sequence_inputs(root, rest, np.ones(3), image_size=m.config.image_size)
    R = predict_rotations(m, inp)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3), atol=1e-4)


# a ProciGen-Video dataset with a val split (`intertrack synth --split val ...`), given by the user;
# CI checks the packaged weights on bundled frames instead (tests/test_topnet_heldout.py)
VAL_DATA = Path(os.environ["INTERTRACK_TOPNET_VAL"]) if os.environ.get("INTERTRACK_TOPNET_VAL") else None


def test_packaged_topnet_on_a_held_out_sequence(tmp_path):
    """Recomputes, with the current code, the packaged model's error on one held-out val sequence
    (a box: its canonical frame is well defined up to the box's symmetries) and requires it to
    beat the per-category constant predictor recorded at training."""
    from intertrack.models.weights import WEIGHTS_DIR, load_state

    path = WEIGHTS_DIR / "topnet.safetensors"
    seqs = sorted((VAL_DATA / "val").glob("*_box_*/sequence.json")) if VAL_DATA is not None and (VAL_DATA / "val").is_dir() else []
    if not path.is_file() or not seqs:
        pytest.skip("needs the packaged topnet weights and a ProciGen-Video val split ($INTERTRACK_TOPNET_VAL)")
    m = load_topnet(path)
    _, meta = load_state(path)
    seq = read_sequence(seqs[0].parent, validate=False)
    gh, go = seq.gt_human(), seq.gt_object()
    inp = sequence_inputs(seq, BodyParams.from_numpy(gh.params), gt_visibility(seq), image_size=m.config.image_size)
    R = predict_rotations(m, inp)
    R_gt = torch.from_numpy(go.R)
    const = torch.tensor(meta["category_mean_rotation"]["box"]).expand(len(R_gt), 3, 3)
    err, err_const = geodesic_distance(R, R_gt).mean(), geodesic_distance(const, R_gt).mean()
    assert err < 0.7 * err_const, (math.degrees(err), math.degrees(err_const))


@pytest.mark.skipif(importlib.util.find_spec("transformers") is None, reason="transformers not installed")
def test_dinov2_encoder_from_a_local_folder(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                             image_size=56, patch_size=14)).save_pretrained(tmp_path / "dino")  # fmt: skip
    cfg = TOPNetConfig(image_encoder="dinov2", dinov2_path=str(tmp_path / "dino"), image_size=56, d_model=16, heads=2)
    m = TOPNet(cfg)
    out = m(torch.randn(1, 3, 3, 56, 56), torch.randn(1, 3, 366), torch.rand(1, 3), torch.tensor([0]))
    assert out.shape == (1, 3, 6)
    assert not any(k.startswith("image_encoder._backbone") for k in m.state_dict())
    assert all(p.requires_grad for p in m.parameters())  # the frozen backbone is not a parameter
    with pytest.raises(FileNotFoundError, match=r"config\.json"):
        TOPNet(TOPNetConfig(image_encoder="dinov2", dinov2_path=str(tmp_path / "missing"), image_size=56))


def test_roll_augmentation_matches_a_rotated_camera():
    from intertrack.object.topnet_data import roll_rotations
    from intertrack.ops.crop import crop_intrinsics

    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    box, size = (50.0, 30.0, 90.0, 70.0), 40
    Kc = crop_intrinsics(K, box, size)
    ray = np.linalg.inv(K) @ np.array([70.0, 50.0, 1.0])
    ray /= np.linalg.norm(ray)
    p = 2 * ray + np.array([0.06, -0.04, 0.0])

    def project(q):
        uvw = Kc @ q
        return uvw[:2] / uvw[2]

    u, v = np.rint(project(p)).astype(int)
    rgb = np.zeros((1, 1, size, size, 3), np.uint8)
    rgb[0, 0, v - 1 : v + 2, u - 1 : u + 2] = 255
    mask = np.full((1, 1, size, size), 255, np.uint8)
    angle = torch.tensor([[0.4]])
    img = render_crops(torch.as_tensor(rgb), torch.as_tensor(mask), size, 1.0, roll=angle)[0, 0, 0]
    w = (img - img.min()).double()
    yy, xx = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64), indexing="ij")
    found = np.array([float((w * xx).sum() / w.sum()), float((w * yy).sum() / w.sum())])
    R = roll_rotations(torch.as_tensor(ray, dtype=torch.float64), angle[0, 0].double()).numpy()
    expect = project(R @ p) + (np.array([u, v]) - project(p))  # the dot was drawn at the rounded pixel
    assert np.abs(found - expect).max() < 0.6, (found, expect)


def test_rotate_human_features():
    from intertrack.object.topnet_data import rotate_human_features

    g = torch.Generator().manual_seed(0)
    joints, go, pose = torch.randn(4, 25, 3, generator=g), torch.randn(4, 3, generator=g), torch.randn(4, 35, 3, generator=g)
    R = random_rotations(1, generator=g)[0]
    a = rotate_human_features(human_features(joints, go, pose, 15.0), R.expand(4, 3, 3))
    b = human_features(joints @ R.T, matrix_to_axis_angle(R @ axis_angle_to_matrix(go)), pose, 15.0)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_body_relative_variant_starts_from_the_body_heading():
    torch.manual_seed(0)
    cfg = TOPNetConfig(**{**TINY, "human_dim": 366}, body_relative=True)
    m = TOPNet(cfg).eval()
    go = random_rotations(3, generator=torch.Generator().manual_seed(1))
    human = torch.zeros(1, 3, 366)
    human[0, :, 150:156] = matrix_to_rotation_6d(go)
    with torch.no_grad():
        torch.nn.init.zeros_(m.head[-1].weight)
        m.head[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0]))
        R = rotation_6d_to_matrix(m(torch.randn(1, 3, 3, 16, 16), human, torch.rand(1, 3), torch.tensor([0])))
    torch.testing.assert_close(R[0], go, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="body_relative needs use_human"):
        TOPNet(TOPNetConfig(**TINY, use_human=False, body_relative=True))
