"""HDM: diffusion closed forms, PointNet++ ops against naive loops, projection conditioning,
cross-attention symmetry, shapes/determinism, training resume, and the `recon` command."""

from __future__ import annotations

import importlib.util
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from intertrack.models.diffusion import NoiseSchedule, ddim_timesteps
from intertrack.models.hdm import (
    GeoCrossAttention,
    HDMNetConfig,
    HDMStage1,
    HDMStage2,
    View,
    project_conditioning,
)
from intertrack.ops.pointnet2 import farthest_point_sample, group_knn, three_nn_interpolate

from seq_fixture import tiny_track_weights, write_seq

SMALL = HDMNetConfig(image_size=32, width=8, feat_dim=8, centres=(32, 16, 8), k=4, seg_width=8, cross_dim=8,
                     train_points=128)  # fmt: skip


# --- diffusion ---------------------------------------------------------------------------------------
def test_schedule_closed_forms():
    s = NoiseSchedule()
    betas = np.linspace(1e-5, 8e-3, 1000)
    ab = np.cumprod(1 - betas)
    np.testing.assert_allclose(s.alpha_bar.numpy(), ab, rtol=1e-10)
    assert abs(float(s.alpha_bar[999]) - 0.018) < 1e-3 and abs(float(s.alpha_bar[499]) - 0.366) < 1e-3
    x0, eps = torch.randn(3, 5, 3, dtype=torch.float64), torch.randn(3, 5, 3, dtype=torch.float64)
    t = torch.tensor([0, 499, 999])
    xt = s.q_sample(x0, t, eps)
    for i in range(3):
        a = ab[t[i]]
        np.testing.assert_allclose(xt[i].numpy(), np.sqrt(a) * x0[i].numpy() + np.sqrt(1 - a) * eps[i].numpy())
    torch.testing.assert_close(s.predict_x0(xt, t, eps), x0)


def test_ddim_step_matches_ddpm_posterior_and_deterministic_limit():
    s = NoiseSchedule()
    x0, eps = torch.randn(2, 7, 3, dtype=torch.float64), torch.randn(2, 7, 3, dtype=torch.float64)
    t, tp = torch.tensor([300, 300]), torch.tensor([299, 299])
    xt = s.q_sample(x0, t, eps)
    # eta = 0 with the true noise lands exactly on q(x_{t'} | x0) along the same noise
    torch.testing.assert_close(s.ddim_step(xt, eps, t, tp, eta=0.0), s.q_sample(x0, tp, eps))
    torch.testing.assert_close(s.ddim_step(xt, eps, t, torch.tensor([-1, -1]), eta=0.0), x0)
    # eta = 1, one step: DDPM's posterior mean and variance
    ab_t, ab_p = s.alpha_bar[300], s.alpha_bar[299]
    beta = s.betas[300]
    mean = (ab_p.sqrt() * beta / (1 - ab_t)) * x0 + ((1 - beta).sqrt() * (1 - ab_p) / (1 - ab_t)) * xt
    var = (1 - ab_p) / (1 - ab_t) * beta
    z = torch.randn_like(x0)
    out = s.ddim_step(xt, eps, t, tp, eta=1.0, noise=z)
    torch.testing.assert_close(out, mean + var.sqrt() * z)
    with pytest.raises(ValueError, match="noise"):
        s.ddim_step(xt, eps, t, tp, eta=1.0)


def test_ddim_timesteps():
    ts = ddim_timesteps(25)
    assert ts[0] == 999 and ts[-1] == 0 and len(ts) == 25 and np.all(np.diff(ts) < 0)
    ts = ddim_timesteps(10, start=499)
    assert ts[0] == 499 and ts[-1] == 0 and len(ts) == 10
    assert len(ddim_timesteps(50, start=10)) == 11
    with pytest.raises(ValueError):
        ddim_timesteps(0)


# --- PointNet++ ops ----------------------------------------------------------------------------------
def test_fps_matches_naive(gen):
    p = torch.randn(2, 60, 3, generator=gen)
    idx = farthest_point_sample(p, 10)
    for b in range(2):
        chosen = [0]
        d = np.full(60, np.inf)
        pts = p[b].numpy()
        for _ in range(9):
            d = np.minimum(d, ((pts - pts[chosen[-1]]) ** 2).sum(-1))
            chosen.append(int(d.argmax()))
        assert idx[b].tolist() == chosen
    with pytest.raises(ValueError):
        farthest_point_sample(p, 61)


def test_fps_numpy_loop_gives_the_torch_loops_indices():
    """The CPU path (numpy) and the device path (torch, run here on the CPU) choose the same points,
    over scales, sizes, dtypes and start points."""
    from intertrack.ops.pointnet2 import _fps_torch

    for s in range(60):
        g = torch.Generator().manual_seed(s)
        dtype = torch.float64 if s % 4 == 0 else torch.float32
        p = (torch.randn(3, 50 + 7 * s, 3, generator=g) * 10.0 ** (s % 5 - 2)).to(dtype)
        m, start = 10 + s, s % 3
        assert torch.equal(farthest_point_sample(p, m, start=start), _fps_torch(p, m, start))


def test_group_knn_and_interpolation_match_naive(gen):
    c, p = torch.randn(1, 5, 3, generator=gen), torch.randn(1, 40, 3, generator=gen)
    idx = group_knn(c, p, 4, radius=0.8)
    d = torch.cdist(c, p)[0]
    for m in range(5):
        order = d[m].argsort()[:4]
        want = [int(j) if d[m, j] <= 0.8 else int(order[0]) for j in order]
        assert idx[0, m].tolist() == want
    f = torch.randn(1, 6, 40, generator=gen, dtype=torch.float64, requires_grad=True)
    out = three_nn_interpolate(c.double(), p.double(), f)
    d64 = torch.cdist(c.double(), p.double())[0]
    for m in range(5):
        j = d64[m].argsort()[:3]
        w = 1 / (d64[m, j] + 1e-8)
        torch.testing.assert_close(out[0, :, m], (f[0][:, j] * (w / w.sum())).sum(-1))
    torch.autograd.gradcheck(lambda x: three_nn_interpolate(c.double(), p.double(), x), (f,))


def test_nearest_k_trees_match_the_dense_search(gen):
    """On a CPU the grouping and interpolation search with k-d trees: the same neighbours, in the
    same order, as the dense distance matrix (random clouds: no ties)."""
    from intertrack.ops.pointnet2 import DENSE_PAIRS, _nearest_k

    assert 3000 * 200 > DENSE_PAIRS  # the tree path
    q, p = torch.randn(2, 3000, 3, generator=gen, dtype=torch.float64), torch.randn(2, 200, 3, generator=gen, dtype=torch.float64)
    d, idx = _nearest_k(q, p, 16)
    dd, want = torch.cdist(q, p).topk(16, dim=-1, largest=False)
    assert torch.equal(idx, want)
    torch.testing.assert_close(d, dd)


# --- conditioning ------------------------------------------------------------------------------------
def _view(b=1, s=32, f=40.0):
    K = torch.tensor([[f, 0, (s - 1) / 2], [0, f, (s - 1) / 2], [0, 0, 1]]).expand(b, 3, 3)
    return View(torch.zeros(b, 3, s, s), torch.zeros(b, 2, s, s), torch.ones(b, 2, s, s), K,
                torch.tensor([0.0, 0, 1]).expand(b, 3), torch.full((b,), s / (2 * f)))  # fmt: skip


def test_projection_reads_the_marked_pixel_and_respects_occlusion():
    v = _view()
    fmap = torch.zeros(1, 4, 32, 32)
    fmap[0, :, 20, 9] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    v.masks[0, 1, 20, 9] = 1
    v.dist[0, 1, 20, 9] = 0
    # a point on the ray of pixel (u=9, v=20) at depth 2, one behind it, one elsewhere
    ray = torch.tensor([(9 - 15.5) / 40, (20 - 15.5) / 40, 1.0])
    pts = torch.stack([2 * ray, 3 * ray, torch.tensor([0.2, -0.2, 2.0])])[None]
    c = project_conditioning(pts, v, fmap)
    assert c.shape == (1, 4 + 3 + 1 + 4, 3)
    torch.testing.assert_close(c[0, :4, 0], torch.tensor([1.0, 2.0, 3.0, 4.0]))
    assert c[0, 7, 0] == 1 and c[0, 7, 1] == 0  # the front point owns the pixel, the hidden one does not
    assert torch.all(c[0, :4, 1] == 0)
    assert c[0, 9, 1] == 1 and c[0, 11, 1] == 0  # masks and distance transforms are read for hidden points too
    # a point outside the crop: no feature, masks 0, distance 1
    out = project_conditioning(torch.tensor([[[5.0, 0, 1]]]), v, fmap)
    assert torch.all(out[0, :10, 0] == 0) and torch.all(out[0, 10:, 0] == 1)


def test_cross_attention_permutation_symmetry(gen):
    att = GeoCrossAttention(out_dim=6)
    own, other = torch.randn(2, 9, 3, generator=gen) * 0.3, torch.randn(2, 13, 3, generator=gen) * 0.3
    out = att(own, other, 1)
    assert out.shape == (2, 6, 9)
    po, pk = torch.randperm(9, generator=gen), torch.randperm(13, generator=gen)
    torch.testing.assert_close(att(own, other[:, pk], 1), out)
    torch.testing.assert_close(att(own[:, po], other, 1), out[:, :, po])


def test_stage_shapes_and_gradients(gen):
    torch.manual_seed(0)
    m1, m2 = HDMStage1(SMALL), HDMStage2(SMALL)
    v = _view(2)
    v.image.normal_(generator=gen)
    fmap, glob = m1.encode(v)
    x = torch.randn(2, 100, 3, generator=gen)
    t = torch.tensor([10, 900])
    eps = m1.eps(x, t, v, fmap)
    assert eps.shape == (2, 100, 3) and m1.segment(x, v, fmap).shape == (2, 100)
    assert m1.scale_head(glob).shape == (2, 1)
    fm = m2.encode((v, v))
    eh, eo = m2.eps((x, x[:, :50]), t, (v, v), fm, v)
    assert eh.shape == (2, 100, 3) and eo.shape == (2, 50, 3)
    (eh.square().sum() + eo.square().sum()).backward()
    assert all(p.grad is not None for p in m2.denoisers.parameters() if p.requires_grad)


# --- training and the command ------------------------------------------------------------------------
def _dataset(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    for split, seeds in (("train", (0, 1)), ("val", (2,))):
        for s in seeds:
            seq = write_seq(root / split / f"{s:05d}_box", t=3, seed=s)
            # the fixture's random GT straddles the camera; put it 3 m in front
            for name, key in (("human", "vertices"), ("object", "t")):
                with np.load(seq / "gt" / f"{name}.npz") as z:
                    d = dict(z)
                d[key] = d[key] + np.array([0, 0, 3.0], dtype=d[key].dtype)
                np.savez(seq / "gt" / f"{name}.npz", **d)
    return root


def test_train_resumes_and_writes_weights(tmp_path):
    from intertrack.recon.hdm_train import HDM_LOOP, HDMTask, HDMTrainConfig, train_hdm

    ds = _dataset(tmp_path)
    cfg = HDMTrainConfig(data=ds, out=tmp_path / "hdm", points=128, image_size=32, width=8, feat_dim=8, val_frames=2,
                         val_steps=2)  # fmt: skip
    loop = replace(HDM_LOOP, steps=2, batch=2, val_every=100, save_every=1)
    w = train_hdm(cfg, loop, progress=False)
    from intertrack.models.weights import load_state

    _, meta = load_state(w)
    assert meta["stage"] == 1 and meta["step"] == 2 and "combined" in meta["val"]
    assert meta["train"]["clip"] == "50.0" and meta["train"]["betas"] == "(0.95, 0.999)"
    train_hdm(cfg, replace(loop, steps=3), progress=False)
    assert load_state(w)[1]["step"] == 3
    lines = [json.loads(x) for x in (tmp_path / "hdm/stage1/log.jsonl").read_text().splitlines()]
    assert [x["val"]["step"] for x in lines if "val" in x] == [2, 3]
    w2 = train_hdm(replace(cfg, stage=2), loop, progress=False)
    assert load_state(w2)[1]["stage"] == 2
    # a batch is the same however it is split (each frame's randomness from its own seed)
    for stage in (1, 2):
        task = HDMTask(replace(cfg, stage=stage), progress=False)
        idx, seeds = np.array([0, 1, 1, 0]), np.array([5, 6, 7, 8])
        whole, _ = task.make_batch(idx, seeds)
        halves = [task.make_batch(idx[a : a + 2], seeds[a : a + 2])[0] for a in (0, 2)]
        for k, col in enumerate(whole):
            parts = [h[k] for h in halves]
            for key in ("image", "masks", "dist", "K", "centre", "radius") if hasattr(col, "image") else (None,):
                got = torch.cat([getattr(x, key) if key else x for x in parts])
                torch.testing.assert_close(got, getattr(col, key) if key else col, rtol=0, atol=0)
    # two datasets' train splits in one cache, every 2nd frame
    ds2 = _dataset(tmp_path / "second")
    w3 = train_hdm(replace(cfg, data=(ds, ds2), out=tmp_path / "two", frame_stride=2), replace(loop, steps=1), progress=False)
    meta = load_state(w3)[1]
    assert meta["train_frames"] == 4 * 2 and len(meta["sequences"]) == 4  # 4 sequences x frames 0, 2
    assert meta["train"]["data"] == f"{ds},{ds2}"


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    from intertrack.models.weights import save_state

    d = tmp_path_factory.mktemp("w")
    torch.manual_seed(0)
    p1 = save_state(d / "s1.safetensors", HDMStage1(SMALL), {"net": SMALL.to_dict(), "stage": 1, "step": 0})
    p2 = save_state(d / "s2.safetensors", HDMStage2(SMALL), {"net": SMALL.to_dict(), "stage": 2, "step": 0})
    return p1, p2


def test_hdm_points_determinism_and_errors(tmp_path, small_weights):
    from intertrack.data.sequence import read_sequence
    from intertrack.recon.hdm import HDMConfig, hdm_points, load_hdm

    seq = read_sequence(write_seq(tmp_path / "s", t=3, synthetic=False))
    cfg = HDMConfig(steps=2, stage2_steps=2, stage1_points=128, num_points=64, weights_stage1=small_weights[0],
                    weights_stage2=small_weights[1])  # fmt: skip
    a, b = hdm_points(seq, cfg, progress=False), hdm_points(seq, cfg, progress=False)
    assert a.human_points.shape == (3, 64, 3) and a.object_points.shape == (3, 64, 3) and a.source == "hdm"
    np.testing.assert_array_equal(a.human_points, b.human_points)
    c = hdm_points(seq, replace(cfg, seed=1), progress=False)
    assert not np.array_equal(a.human_points, c.human_points)
    assert hdm_points(seq, replace(cfg, stage2=False), progress=False).source == "hdm-stage1"
    assert len(a.info["depth_m"]) == 3 and all(d > 0 for d in a.info["depth_m"])  # metric depth from the scale head
    # snapping after sampling (without the in-step guidance, which already pulls most points in)
    snapped, raw = (hdm_points(seq, replace(cfg, guide=False, snap=s), progress=False) for s in (True, False))
    assert 0 < snapped.info["snapped_fraction"] < 1 and raw.info["snapped_fraction"] == 0.0  # untrained nets spill over
    moved = np.any(snapped.human_points != raw.human_points, axis=-1)
    np.testing.assert_allclose(snapped.human_points[..., 2], raw.human_points[..., 2])  # depths kept
    assert 0 < moved.mean() < 1
    with pytest.raises(ValueError, match="stage-2"):
        load_hdm(small_weights[0], 2)
    # the GT-depth run is the learned-depth one moved to the GT depth (one set of unit-depth samples)
    from intertrack.recon.hdm import gt_depths

    from seq_fixture import push_gt_in_front

    seq = read_sequence(push_gt_in_front(seq.root))
    g = hdm_points(seq, replace(cfg, depth="gt"), progress=False)
    moved_to_gt = a.at_depths(gt_depths(seq))
    np.testing.assert_allclose(moved_to_gt.human_points, g.human_points, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(moved_to_gt.object_points, g.object_points, rtol=1e-4, atol=1e-5)
    assert not np.allclose(a.human_points, g.human_points, atol=1e-3)  # the depths differ
    with pytest.raises(ValueError, match="depths must be"):
        a.at_depths([1.0])
    shutil.rmtree(seq.root / "gt")
    with pytest.raises(ValueError, match="needs gt"):
        hdm_points(read_sequence(seq.root), replace(cfg, depth="gt"), progress=False)
    with pytest.raises(ValueError, match="stage2_start"):
        HDMConfig(stage2_start=1000)


def test_several_samples_per_frame_match_separate_runs_and_pool_per_frame(gen):
    from intertrack.recon.hdm_sample import pool_samples, refine_stage2, repeat_view, sample_stage1

    torch.manual_seed(0)
    m1, m2 = HDMStage1(SMALL), HDMStage2(SMALL)
    v = _view(2)
    v.image.normal_(generator=gen)
    v.masks.bernoulli_(0.5, generator=gen)
    rep = repeat_view(v, 3)
    assert torch.equal(rep.image[3:], v.image[1:].expand(3, -1, -1, -1)) and rep.K.shape == (6, 3, 3)
    # K samples in one call (each image encoded once) = the frames repeated K times, one sample each
    a = sample_stage1(m1, v, 40, 3, samples=3, generator=torch.Generator().manual_seed(5))
    b = sample_stage1(m1, rep, 40, 3, generator=torch.Generator().manual_seed(5))
    assert a[0].shape == (6, 40, 3) and a[1].shape == (6, 40) and a[2].shape == (2,)
    torch.testing.assert_close(a[0], b[0])
    torch.testing.assert_close(a[1], b[1])
    torch.testing.assert_close(a[2], b[2][::3])
    parts = (rep.to_camera(a[0][:, :20]), rep.to_camera(a[0][:, 20:]))
    r2a = refine_stage2(m2, (v, v), v, parts, start=99, steps=2, samples=3, generator=torch.Generator().manual_seed(6))
    r2b = refine_stage2(m2, (rep, rep), rep, parts, start=99, steps=2, generator=torch.Generator().manual_seed(6))
    for x, y in zip(r2a, r2b, strict=True):
        assert x.shape == (6, 20, 3)
        torch.testing.assert_close(x, y)
    # pooling keeps each frame's own points: all of them when K x M = n
    pts = torch.arange(6 * 4 * 3, dtype=torch.float32).reshape(6, 4, 3)
    pooled = pool_samples(pts, 3, 12, torch.Generator().manual_seed(0))
    assert pooled.shape == (2, 12, 3)
    for f in range(2):
        mine = pts[3 * f : 3 * f + 3].reshape(-1, 3)
        assert torch.equal(pooled[f][pooled[f][:, 0].argsort()], mine[mine[:, 0].argsort()])
    assert pool_samples(pts, 3, 5).shape == (2, 5, 3)
    with pytest.raises(ValueError, match="whole number"):
        pool_samples(pts, 4, 8)
    with pytest.raises(ValueError, match="samples"):
        sample_stage1(m1, v, 40, 3, samples=0)


def test_hdm_points_pools_samples(tmp_path, small_weights):
    from intertrack.data.sequence import read_sequence
    from intertrack.recon.hdm import HDMConfig, hdm_points

    seq = read_sequence(write_seq(tmp_path / "s", t=3, synthetic=False))
    cfg = HDMConfig(steps=2, stage2_steps=2, stage1_points=128, num_points=64, samples=3, weights_stage1=small_weights[0],
                    weights_stage2=small_weights[1])  # fmt: skip
    a, b = hdm_points(seq, cfg, progress=False), hdm_points(seq, cfg, progress=False)
    assert a.human_points.shape == (3, 64, 3) and a.object_points.shape == (3, 64, 3)
    np.testing.assert_array_equal(a.object_points, b.object_points)
    one = hdm_points(seq, replace(cfg, samples=1), progress=False)
    assert not np.array_equal(a.human_points, one.human_points)
    unguided = hdm_points(seq, replace(cfg, guide=False), progress=False)
    assert unguided.human_points.shape == a.human_points.shape and not np.array_equal(a.human_points, unguided.human_points)
    with pytest.raises(ValueError, match="samples"):
        HDMConfig(samples=0)


def test_snap_to_silhouette_matches_a_naive_reference():
    from intertrack.recon.hdm import snap_to_silhouette

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    mask = np.zeros((48, 64), bool)
    mask[10:30, 20:40] = True  # 20 x 20 box: snap_max 0.25 -> 5 px
    rng = np.random.default_rng(0)
    uvz = np.stack([rng.uniform(-5, 70, 400), rng.uniform(-5, 53, 400), rng.uniform(1, 3, 400)], 1)
    pts = np.stack([(uvz[:, 0] - 32) * uvz[:, 2] / 100, (uvz[:, 1] - 24) * uvz[:, 2] / 100, uvz[:, 2]], 1)
    out, frac = snap_to_silhouette(pts, K, mask, 0.25)
    on = np.argwhere(mask)
    moved = 0
    for p, o, (u, v, _) in zip(pts, out, uvz, strict=True):
        ui, vi = round(u), round(v)
        inside = 0 <= ui < 64 and 0 <= vi < 48
        d = np.hypot(on[:, 1] - ui, on[:, 0] - vi) if inside else None
        if not inside or d.min() == 0 or d.min() > 5:
            np.testing.assert_allclose(o, p)  # in the mask, out of the image or too far: unchanged
            continue
        moved += 1
        assert o[2] == p[2]  # depth kept
        q = K @ o
        nu, nv = q[0] / q[2], q[1] / q[2]
        assert mask[round(nv), round(nu)]  # on the mask now, at its nearest pixel
        assert np.isclose(np.hypot(nu - ui, nv - vi), d.min())
    assert moved > 20 and np.isclose(frac, moved / len(pts))
    assert snap_to_silhouette(pts, K, np.zeros_like(mask), 0.25)[1] == 0.0
    with pytest.raises(ValueError, match="snap_max"):
        from intertrack.recon.hdm import HDMConfig

        HDMConfig(snap_max=-1)


def test_eps_from_x0_inverts_predict_x0():
    s = NoiseSchedule()
    xt, x0 = torch.randn(3, 5, 3, dtype=torch.float64), torch.randn(3, 5, 3, dtype=torch.float64)
    t = torch.tensor([0, 250, 999])
    eps = s.eps_from_x0(xt, t, x0)
    torch.testing.assert_close(s.predict_x0(xt, t, eps), x0)
    torch.testing.assert_close(s.q_sample(x0, t, eps), xt)


def test_cover_silhouette_matches_a_naive_reference():
    from intertrack.recon.hdm_sample import cover_silhouette

    K = np.array([[80.0, 0, 20], [0, 80.0, 16], [0, 0, 1]])
    mask = np.zeros((32, 40), bool)
    mask[6:26, 8:30] = True
    rng = np.random.default_rng(1)
    uv = rng.uniform([12, 10], [24, 20], (60, 2))  # the points cover the middle of the mask only
    z = rng.uniform(1, 2, 60)
    pts = np.stack([(uv[:, 0] - 20) * z / 80, (uv[:, 1] - 16) * z / 80, z], 1)
    pts = np.concatenate([pts, [[0.0, 0.0, -1.0]]])  # behind the camera: never moves
    out = cover_silhouette(pts, K, mask, radius_px=1.0)
    pull = {}
    for y, x in np.argwhere(mask):
        d = np.hypot(uv[:, 0] - x, uv[:, 1] - y)
        if d.min() > 1.0:
            pull.setdefault(int(d.argmin()), []).append((x, y))
    assert 5 < len(pull) < 60
    for i in range(60):
        q = K @ out[i]
        got = q[:2] / q[2]
        want = np.mean(pull[i], 0) if i in pull else uv[i]
        np.testing.assert_allclose(got, want, atol=1e-9)
        assert out[i, 2] == pts[i, 2]
    np.testing.assert_array_equal(out[60], pts[60])
    np.testing.assert_array_equal(cover_silhouette(pts, K, np.zeros_like(mask)), pts)


def test_silhouette_guidance_snaps_the_clean_estimate_in_the_crop(gen):
    from intertrack.recon.hdm_sample import (
        guide_x0,
        refine_stage2,
        sample_stage1,
        snap_to_silhouette,
    )

    v = _view(2)
    v.masks[0, 0, 8:20, 10:22] = 1  # frame 0: a human square
    v.masks[1, 1, 4:28, 4:12] = 1  # frame 1: an object bar
    x0 = torch.randn(2, 300, 3, generator=gen) * 2
    out = guide_x0(x0, v, 0.25)
    cam, got = v.to_camera(x0), v.to_camera(out)
    for b in range(2):
        ref, _ = snap_to_silhouette(cam[b].double().numpy(), v.K[b].double().numpy(), v.masks[b].amax(0).numpy() > 0.5, 0.25)
        np.testing.assert_allclose(got[b].numpy(), ref, atol=1e-5)
    assert not torch.allclose(out, x0)
    torch.testing.assert_close(got[..., 2], cam[..., 2])  # depths kept
    # guided sampling ends on its last guided estimate: no point is left just outside the masks
    m1 = HDMStage1(SMALL)
    x, _, _ = sample_stage1(m1, v, 200, 3, guide=0.25, generator=torch.Generator().manual_seed(1))
    again = guide_x0(x, v, 0.25)
    torch.testing.assert_close(again, x)
    plain, _, _ = sample_stage1(m1, v, 200, 3, generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(guide_x0(plain, v, 0.25), plain)
    # covering: channel c covers mask c only (frame 0 has no object pixels: nothing to cover there)
    snapped = guide_x0(x0, v, 0.25)
    torch.testing.assert_close(guide_x0(x0, v, 0.25, cover=1)[0], snapped[0])
    assert not torch.allclose(guide_x0(x0, v, 0.25, cover=0)[0], snapped[0])

    def bare(x):  # fraction of mask pixels (union) with no projected point within 1 px
        from scipy.spatial import cKDTree

        cam = v.to_camera(x)
        uv = (cam @ v.K.transpose(1, 2))[..., :2] / cam[..., 2:]
        fr = []
        for b in range(2):
            ys, xs = np.nonzero(v.masks[b].amax(0).numpy() > 0.5)
            fr.append((cKDTree(uv[b].numpy()).query(np.stack([xs, ys], 1))[0] > 1).mean())
        return np.mean(fr)

    covered, _, _ = sample_stage1(m1, v, 200, 3, guide=0.25, cover=True, generator=torch.Generator().manual_seed(1))
    assert bare(covered) < bare(x) - 0.05  # one pull per step: fewer bare pixels, not none
    m2 = HDMStage2(SMALL)
    parts = (v.to_camera(covered[:, :100]), v.to_camera(covered[:, 100:]))
    r = refine_stage2(m2, (v, v), v, parts, start=99, steps=2, guide=0.25, cover=True, generator=torch.Generator().manual_seed(2))
    assert r[0].shape == (2, 100, 3) and all(torch.isfinite(p).all() for p in r)


def test_recon_command_without_gt(tmp_path, small_weights):
    from intertrack.cli.main import main
    from intertrack.recon.points import PointsSeq

    root = write_seq(tmp_path / "s", t=3, synthetic=False)
    shutil.rmtree(root / "gt")
    args = ["recon", str(root), "--out", str(tmp_path / "run"), "--recon", "hdm", "--steps", "2", "--hdm.stage2-steps", "2",
            "--hdm.stage1-points", "128", "--hdm.num-points", "32", "--hdm.weights-stage1", str(small_weights[0]),
            "--hdm.weights-stage2", str(small_weights[1])]  # fmt: skip
    assert main(args) == 0
    pts = PointsSeq.load(tmp_path / "run/recon/points.npz")
    assert len(pts) == 3 and pts.source == "hdm" and pts.info["config"]["steps"] == 2
    assert main(["recon", str(root), "--out", str(tmp_path / "run2"), "--recon", "hdm", "--hdm.weights-stage1", str(tmp_path / "nope")]) == 2


def test_track_runs_end_to_end_from_hdm_without_gt(tmp_path, small_weights):
    from intertrack.human.optimize import HumanOptConfig
    from intertrack.human.stage import HumanStageConfig
    from intertrack.joint.optimize import JointOptConfig
    from intertrack.object.optimize import ObjectOptConfig
    from intertrack.object.stage import ObjectStageConfig
    from intertrack.pipeline import TrackConfig, run_track
    from intertrack.recon.hdm import HDMConfig

    corrae, topnet = tiny_track_weights(tmp_path)
    root = write_seq(tmp_path / "s", t=3, synthetic=False)
    shutil.rmtree(root / "gt")
    cfg = TrackConfig(
        recon="hdm",
        hdm=HDMConfig(steps=2, stage2_steps=2, stage1_points=128, num_points=200, weights_stage1=small_weights[0],
                      weights_stage2=small_weights[1]),
        human=HumanStageConfig(opt=HumanOptConfig(steps=2, num_points=100), corrae_weights=corrae),
        object=ObjectStageConfig(opt=ObjectOptConfig(steps=2, num_points=100, target_points=100, render_size=32),
                                 topnet_weights=topnet),
        joint=JointOptConfig(steps=1), overlay=False, recording=False)  # fmt: skip
    metrics = run_track(root, tmp_path / "run", cfg)
    assert (tmp_path / "run/result.npz").is_file() and "stage_seconds" in metrics
    with np.load(tmp_path / "run/recon/points.npz") as z:
        assert str(z["source"]) == "hdm"


def test_train_can_start_from_packaged_style_weights(tmp_path):
    from intertrack.models.training import learning_rate as _lr
    from intertrack.models.weights import load_state
    from intertrack.recon.hdm_train import HDM_LOOP, HDMTrainConfig, train_hdm

    ds = _dataset(tmp_path)
    cfg = HDMTrainConfig(data=ds, out=tmp_path / "a", points=128, image_size=32, width=8, feat_dim=8, val_frames=2,
                         val_steps=2)  # fmt: skip
    loop = replace(HDM_LOOP, steps=2, batch=2, val_every=100)
    w = train_hdm(cfg, loop, progress=False)
    w2 = train_hdm(replace(cfg, out=tmp_path / "b"), replace(loop, steps=3, init_from=w), progress=False)
    assert load_state(w2)[1]["step"] == 3
    with pytest.raises(ValueError, match="stage-1 weights"):
        train_hdm(replace(cfg, out=tmp_path / "c", stage=2), replace(loop, init_from=w), progress=False)
    # warm-up again after a restart from weights, then the cosine schedule
    big = replace(HDM_LOOP, steps=1000)
    assert _lr(big, 0) < _lr(big, 199) == pytest.approx(big.lr)
    assert _lr(big, 500, warm_from=500) < 0.01 * _lr(big, 500)
    assert _lr(big, 999) == pytest.approx(0.1 * big.lr, rel=0.01)


def test_background_and_mask_augmentation_match_training():
    """The removed background is 0 in the network's image range wherever a View is made (training's
    colour jitter always left it there), and the mask augmentation keeps image, masks and distance
    transforms consistent."""
    from intertrack.recon.hdm_data import _distance, masks_to_view, views_to_torch
    from intertrack.recon.hdm_train import _jitter_colour, mask_augmenter

    rng = np.random.default_rng(0)
    s = 32
    masks = np.zeros((2, 2, s, s), np.uint8)
    masks[:, 0, 4:20, 6:16] = 1
    masks[:, 1, 18:28, 10:26] = 1
    masks[:, 1, 18:20] = 0
    masks[:, 0] &= 1 - masks[:, 1]
    image = rng.integers(0, 256, (2, s, s, 3)).astype(np.uint8)  # background pixels not zeroed on purpose
    dist = np.stack([np.stack([_distance(m[0] > 0), _distance(m[1] > 0)]) for m in masks])
    K = np.tile(np.array([[40.0, 0, s / 2], [0, 40.0, s / 2], [0, 0, 1]]), (2, 1, 1))
    view = views_to_torch(image, masks, dist, K)
    fg = view.masks.amax(1, keepdim=True) > 0
    assert torch.all(view.image.masked_select(~fg.expand_as(view.image)) == 0)
    jittered = _jitter_colour(view, rng)
    assert torch.all(jittered.image.masked_select(~fg.expand_as(view.image)) == 0)  # as in training
    assert mask_augmenter(rng, 0.0) is None
    same = masks_to_view(image, masks, K)  # the transforms made from the masks: the view above
    assert all(torch.equal(getattr(same, k), getattr(view, k)) for k in ("image", "masks", "dist"))
    aug = masks_to_view(image, masks, K, mask_augmenter(np.random.default_rng(3), 2.0))
    assert aug.masks.shape == view.masks.shape and not torch.equal(aug.masks, view.masks)
    assert not (aug.masks[:, 0] * aug.masks[:, 1]).any()  # still disjoint
    for b in range(2):
        for k in range(2):
            want = _distance(aug.masks[b, k].numpy() > 0) / 255
            assert np.allclose(aug.dist[b, k].numpy(), want, atol=1e-6)
    new_fg = aug.masks.amax(1, keepdim=True) > 0
    assert torch.all(aug.image.masked_select(~new_fg.expand_as(aug.image)) == 0)
    keep = (new_fg & fg).expand_as(aug.image)
    assert torch.equal(aug.image[keep], view.image[keep])  # pixels in both masks untouched


@pytest.mark.skipif(importlib.util.find_spec("transformers") is None, reason="transformers not installed")
def test_dinov2_image_encoder_trains_its_head_and_reloads(tmp_path):
    """--image-encoder dinov2: a frozen DINOv2 from a local folder (here a tiny random one) under a
    trained head; the backbone is shared, frozen and not saved; training writes weights that load
    (the folder travels in the network config); a wrong folder is a clear error."""
    from transformers import Dinov2Config, Dinov2Model

    from intertrack.models.weights import load_state
    from intertrack.recon.hdm import load_hdm
    from intertrack.recon.hdm_train import HDM_LOOP, HDMTrainConfig, train_hdm

    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                             image_size=56, patch_size=14)).save_pretrained(tmp_path / "dino")  # fmt: skip
    cfg = replace(SMALL, image_encoder="dinov2", dinov2_path=str(tmp_path / "dino"), dinov2_size=56)
    m1, m2 = HDMStage1(cfg), HDMStage2(cfg)
    assert m2.encoders[0].backbone._backbone[0] is m2.encoders[1].backbone._backbone[0]  # one copy
    assert not any("_backbone" in k for k in m1.state_dict())
    v = _view(2)
    fmap, glob = m1.encode(v)
    assert fmap.shape == (2, 8, 16, 16) and glob.shape == (2, 32)
    x = torch.randn(2, 50, 3)
    m1.eps(x, torch.tensor([5, 500]), v, fmap).square().sum().backward()
    assert m1.encoder.proj[0].weight.grad is not None
    assert all(p.grad is None for p in m1.encoder.backbone._backbone[0].parameters())
    ds = _dataset(tmp_path)
    tcfg = HDMTrainConfig(data=ds, out=tmp_path / "hdm", points=128, image_size=32, width=8, feat_dim=8, val_frames=2,
                          val_steps=2, image_encoder="dinov2", dinov2_path=tmp_path / "dino")  # fmt: skip
    w = train_hdm(tcfg, replace(HDM_LOOP, steps=1, batch=2, val_every=100), progress=False)
    assert load_state(w)[1]["net"]["image_encoder"] == "dinov2"
    model, _ = load_hdm(w, 1)
    assert model.encoder.__class__.__name__ == "DinoFeatureEncoder"
    with pytest.raises(FileNotFoundError, match=r"config\.json"):
        HDMStage1(replace(cfg, dinov2_path=str(tmp_path / "missing")))
    with pytest.raises(ValueError, match="multiple of the patch size"):
        HDMStage1(replace(cfg, dinov2_size=50))


def test_compact_cache_gives_the_views_of_the_frames(tmp_path):
    """Cache version 2 keeps masks as bits and recomputes their distance transforms: its views are
    exactly those made from the frames."""
    from intertrack.data.sequence import read_sequence
    from intertrack.recon.hdm_data import HDMCache, build_cache, read_frame_views, views_to_torch

    ds = _dataset(tmp_path)
    cache = HDMCache(build_cache(ds, "train", tmp_path / "c.npz", image_size=32, progress=False))
    seq = read_sequence(ds / "train" / cache.names[int(cache.seq[1])], validate=False)
    fv = read_frame_views(seq, int(cache.frame[1]), 32)
    for j, which in enumerate(("union", "human", "object")):
        got, want = cache.view(np.array([1]), which), views_to_torch(fv.image[None, j], fv.masks[None, j], fv.dist[None, j], fv.K[None, j])
        for k in ("image", "masks", "dist", "K", "centre", "radius"):
            assert torch.equal(getattr(got, k), getattr(want, k)), (which, k)
    with np.load(tmp_path / "c.npz") as z:
        assert "dist" not in z.files and z["masks_bits"].dtype == np.uint8 and z["masks_bits"].shape[-1] == 32 * 32 // 8
