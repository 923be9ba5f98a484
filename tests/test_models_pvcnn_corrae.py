import numpy as np
import pytest
import torch
import torch.nn.functional as F

from intertrack.models import CorrAE, CorrAEConfig, PVCNNEncoder, devoxelize, voxelize
from intertrack.models.corrae import load_corrae, normalize_points
from intertrack.models.weights import load_state, save_state

from conftest import gradcheck


def test_voxelize_averages_points_per_voxel_naive():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 200, 3, generator=g) * 2 - 1
    feat = torch.randn(2, 4, 200, generator=g)
    r = 5
    grid = voxelize(feat, pts, r)
    idx = ((pts + 1) * 0.5 * (r - 1)).round().long()
    for b in range(2):
        for i, j, k in [tuple(idx[b, n].tolist()) for n in range(0, 200, 37)]:
            sel = (idx[b] == torch.tensor([i, j, k])).all(-1)
            torch.testing.assert_close(grid[b, :, i, j, k], feat[b, :, sel].mean(-1))
    # empty voxels are zero
    occupied = torch.zeros(r, r, r, dtype=torch.bool)
    occupied[idx[0, :, 0], idx[0, :, 1], idx[0, :, 2]] = True
    assert (grid[0][:, ~occupied] == 0).all()


def test_devoxelize_matches_grid_sample_and_is_differentiable():
    g = torch.Generator().manual_seed(1)
    grid = torch.randn(2, 3, 6, 6, 6, generator=g)
    pts = torch.rand(2, 50, 3, generator=g) * 2 - 1
    ref = F.grid_sample(grid, pts.flip(-1)[:, :, None, None, :], mode="bilinear", align_corners=True)[..., 0, 0]
    torch.testing.assert_close(devoxelize(grid, pts), ref, atol=1e-5, rtol=1e-5)
    gradcheck(lambda gr, p: devoxelize(gr, p), grid[:1, :1, :3, :3, :3], pts[:1, :4] * 0.9)
    # the sparse path (CPU, points without gradient) by finite differences in the grid
    p64 = pts[:, :7].double() * 0.9
    torch.autograd.gradcheck(lambda gr: devoxelize(gr, p64), grid[:, :2, :4, :4, :4].double().requires_grad_(True),
                             eps=1e-6, atol=1e-5, rtol=1e-4)  # fmt: skip


def test_devoxelize_sparse_and_gather_paths_agree_and_are_deterministic():
    """Points without gradient take the sparse product, points with one the gathers: the same values
    and grid gradients (to rounding); the sparse path gives the same bytes run after run, with 1 or
    2 threads."""
    g = torch.Generator().manual_seed(2)
    grid = torch.randn(3, 16, 8, 8, 8, generator=g)
    pts = torch.rand(3, 500, 3, generator=g) * 2.2 - 1.1  # some outside the cube: clamped to the border
    out, grads = [], []
    for need in (False, True):
        gr, p = grid.clone().requires_grad_(True), pts.clone().requires_grad_(need)
        y = devoxelize(gr, p)
        (y * torch.linspace(-1, 1, y.numel()).reshape(y.shape)).sum().backward()
        out.append(y.detach())
        grads.append(gr.grad)
    torch.testing.assert_close(out[0], out[1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=1e-5)
    threads = torch.get_num_threads()
    try:
        runs = []
        for n in (1, 2, 2):
            torch.set_num_threads(n)
            gr = grid.clone().requires_grad_(True)
            devoxelize(gr, pts).square().sum().backward()
            runs.append((devoxelize(grid, pts), gr.grad))
    finally:
        torch.set_num_threads(threads)
    for y, gg in runs[1:]:
        assert torch.equal(y, runs[0][0]) and torch.equal(gg, runs[0][1])


def test_encoder_is_permutation_invariant():
    torch.manual_seed(0)
    enc = PVCNNEncoder(latent_dim=32).eval()
    pts = torch.rand(2, 128, 3) * 2 - 1
    perm = torch.randperm(128)
    with torch.no_grad():
        torch.testing.assert_close(enc(pts), enc(pts[:, perm]), atol=1e-5, rtol=1e-4)


def test_corrae_shapes_frame_and_errors():
    torch.manual_seed(0)
    m = CorrAE(CorrAEConfig(num_vertices=50, latent_dim=64)).eval()
    pts = torch.randn(3, 256, 3)
    with torch.no_grad():
        out = m(pts)
        assert out.shape == (3, 50, 3)
        # the output follows the input's placement and size (normalised internally)
        moved = m(pts * 2 + torch.tensor([1.0, 2.0, 3.0]))
    torch.testing.assert_close(moved, out * 2 + torch.tensor([1.0, 2.0, 3.0]), atol=1e-4, rtol=1e-4)
    x, _, _ = normalize_points(pts)
    assert torch.allclose(x.norm(dim=-1).amax(1), torch.ones(3))
    with pytest.raises(ValueError, match="points must be"):
        m(torch.zeros(3, 256))


def test_weights_round_trip_fp16(tmp_path):
    torch.manual_seed(0)
    m = CorrAE(CorrAEConfig(num_vertices=20, latent_dim=32))
    path = save_state(tmp_path / "w.safetensors", m, {"model": "corrae", "config": m.config.to_json()})
    _, meta = load_state(path)
    assert meta["config"]["num_vertices"] == 20
    m2 = load_corrae(str(path))
    for k, v in m.state_dict().items():
        torch.testing.assert_close(m2.state_dict()[k], v.half().float())
    with pytest.raises(FileNotFoundError):
        load_corrae(str(tmp_path / "missing.safetensors"))
    save_state(tmp_path / "other.safetensors", m, {"model": "topnet"})
    with pytest.raises(ValueError, match="not CorrAE"):
        load_corrae(str(tmp_path / "other.safetensors"))


def test_packaged_corrae_predicts_bodies():
    """The committed weights: camera-view bodies it never saw, within the model card's accuracy."""
    from intertrack.human.corrae_data import BodyPointSampler, view_rotations
    from intertrack.human.corrae_train import evaluate_corrae

    m = load_corrae()
    assert m.config.num_vertices == 1229
    s = BodyPointSampler()
    bank = s.bank(48, torch.Generator().manual_seed(123))
    pts, tgt = s.from_bank(*bank, 48, torch.Generator().manual_seed(124))
    ev = evaluate_corrae(m, pts, tgt)
    assert ev["v2v_cm"] < 12 and ev["chamfer_cm"] < 12, ev
    # and far better than an untrained network
    torch.manual_seed(0)
    assert ev["v2v_cm"] < 0.5 * evaluate_corrae(CorrAE().eval(), pts, tgt)["v2v_cm"]
    assert view_rotations(4, torch.Generator().manual_seed(0)).shape == (4, 3, 3)


def test_training_resumes_and_starts_from_given_weights(tmp_path):
    """`intertrack train corrae` (the shared loop): a run resumes from its checkpoint to the step
    count asked for; --init-from starts a new run from weights (what it writes after no step is
    those weights) and refuses weights of another model; a batch is the same however it is split."""
    import json
    from dataclasses import replace

    from intertrack.human.corrae_train import (
        CORRAE_LOOP,
        CorrAETask,
        CorrAETrainConfig,
        train_corrae,
    )

    small = CorrAETrainConfig(num_points=256, bank_size=4, val_bodies=2)
    loop = replace(CORRAE_LOOP, batch=2, save_every=1, val_every=1, threads=1)
    first = train_corrae(replace(small, out=tmp_path / "a"), replace(loop, steps=1), progress=False)
    more = train_corrae(replace(small, out=tmp_path / "a"), replace(loop, steps=2), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [r["val"]["step"] for r in rows if "val" in r] == [1, 2] and more == first
    start, meta = load_state(more)
    assert meta["model"] == "corrae" and meta["step"] == 2 and "v2v_cm" in meta["val_random_bodies"]
    assert meta["train"]["bank_size"] == 4 and meta["train"]["clip"] == "None" and meta["train"]["ema"] == "0.0"
    out = train_corrae(replace(small, out=tmp_path / "b"), replace(loop, steps=0, init_from=more), progress=False)
    state, meta = load_state(out)
    assert meta["train"]["init_from"] == str(more) and meta["step"] == 0
    for k, v in start.items():
        torch.testing.assert_close(state[k], v)
    m = CorrAE(CorrAEConfig(num_vertices=20, latent_dim=32))
    save_state(tmp_path / "small.safetensors", m, {"model": "corrae", "config": m.config.to_json()})
    with pytest.raises(ValueError, match="not CorrAE weights of this architecture"):
        train_corrae(replace(small, out=tmp_path / "c"), replace(loop, steps=1, init_from=tmp_path / "small.safetensors"),
                     progress=False)  # fmt: skip
    task = CorrAETask(replace(small, val_bodies=0), seed=0, progress=False)
    idx, seeds = np.array([3, 0, 1, 3]), np.array([11, 12, 13, 14])
    whole = task.make_batch(idx, seeds)
    halves = [task.make_batch(idx[a : a + 2], seeds[a : a + 2]) for a in (0, 2)]
    for k in range(2):
        torch.testing.assert_close(torch.cat([h[k] for h in halves]), whole[k], rtol=0, atol=0)
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            train_corrae(replace(small, out=tmp_path / "d"), replace(loop, steps=1, device="cuda"), progress=False)
    else:  # a GPU machine: the same run there
        assert load_state(train_corrae(replace(small, out=tmp_path / "d"), replace(loop, steps=1, device="cuda"),
                                       progress=False))[1]["train"]["device"] == "cuda"  # fmt: skip
