"""The depth-map model: exact depth layers of meshes, back-projection, the network's shapes and
determinism, the points it gives, and the shared training loop (resume, two processes = one)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from intertrack.models.depthmaps import DepthMapNet, DepthMapNetConfig, DepthMapOutput, crop_rays
from intertrack.models.hdm import View
from intertrack.ops.raster import depth_layers
from intertrack.recon.depthmaps import backproject, maps_to_points, pixel_areas


def _slab(lo, hi, K, size):
    """Naive reference: entry / exit depth of each pixel centre's ray through an axis-aligned box."""
    h, w = size
    Kinv = np.linalg.inv(K)
    front = np.full(size, np.inf)
    back = np.full(size, -np.inf)
    for y in range(h):
        for x in range(w):
            d = Kinv @ np.array([x, y, 1.0])
            d = d / d[2]
            t0, t1 = -np.inf, np.inf
            for a in range(3):
                if d[a] == 0:
                    if not lo[a] <= 0 <= hi[a]:
                        t0, t1 = np.inf, -np.inf
                    continue
                ta, tb = sorted((lo[a] / d[a], hi[a] / d[a]))
                t0, t1 = max(t0, ta), min(t1, tb)
            if t1 >= t0:
                front[y, x], back[y, x] = t0, t1  # z = t since d_z = 1
    return front, back


@pytest.mark.parametrize("centre", [(0.0, 0.0, 2.0), (0.3, -0.2, 1.5)])
def test_box_depth_layers_match_the_analytic_values(centre):
    box = trimesh.creation.box(extents=[0.4, 0.3, 0.5])
    v = box.vertices + np.array(centre)
    K = np.array([[90.0, 0.0, 23.7], [0.0, 95.0, 24.2], [0.0, 0.0, 1.0]])
    front, back, cover = depth_layers(v, box.faces, K, (48, 50))
    ref_f, ref_b = _slab(v.min(0), v.max(0), K, (48, 50))
    hit = np.isfinite(ref_f)
    # pixel centres exactly on an edge may go either way; elsewhere the cover is exact
    assert (cover != hit).sum() <= 0.01 * hit.sum()
    both = cover & hit
    assert both.sum() > 100
    np.testing.assert_allclose(front[both], ref_f[both], atol=1e-5)
    np.testing.assert_allclose(back[both], ref_b[both], atol=1e-5)
    assert np.isinf(front[~cover]).all() and np.isinf(back[~cover]).all()


def test_depth_layers_of_a_large_triangle_and_errors():
    # one triangle covering the whole image: the largest bucket, depth of a plane z = 2 + 0.1 x
    v = np.array([[-10.0, -10.0, 2.0 - 1.0], [10.0, -10.0, 2.0 + 1.0], [0.0, 10.0, 2.0]])
    K = np.array([[20.0, 0, 15.5], [0, 20.0, 15.5], [0, 0, 1]])
    front, back, cover = depth_layers(v, np.array([[0, 1, 2]]), K, (32, 32))
    assert cover.all()
    np.testing.assert_allclose(front, back)
    assert front.min() > 1.0 and front.max() < 3.0
    with pytest.raises(ValueError, match="expected"):
        depth_layers(v[:, :2], np.array([[0, 1, 2]]), K, (32, 32))
    with pytest.raises(ValueError, match="positive"):
        depth_layers(v, np.array([[0, 1, 2]]), K, (0, 32))


def test_backproject_against_a_per_pixel_reference():
    K = torch.tensor([[100.0, 0.0, 30.0], [0.0, 110.0, 25.0], [0.0, 0.0, 1.0]])
    g = torch.Generator().manual_seed(0)
    u, v, z = torch.rand(50, generator=g) * 60, torch.rand(50, generator=g) * 50, 1 + torch.rand(50, generator=g) * 3
    p = backproject(u, v, z, K)
    Kinv = np.linalg.inv(K.numpy().astype(np.float64))
    for i in range(50):
        ref = z[i].item() * (Kinv @ np.array([u[i].item(), v[i].item(), 1.0]))
        np.testing.assert_allclose(p[i].numpy(), ref, rtol=1e-5, atol=1e-6)
        uvw = K.numpy() @ p[i].numpy()
        np.testing.assert_allclose(uvw[:2] / uvw[2], [u[i].item(), v[i].item()], atol=1e-3)


def _view(b: int, s: int, seed: int = 0) -> View:
    g = torch.Generator().manual_seed(seed)
    masks = torch.zeros(b, 2, s, s)
    masks[:, 0, s // 4 : s // 2, s // 4 : 3 * s // 4] = 1
    masks[:, 1, s // 2 : 3 * s // 4, s // 3 : 2 * s // 3] = 1
    K = torch.tensor([[s * 1.2, 0, (s - 1) / 2], [0, s * 1.2, (s - 1) / 2], [0, 0, 1.0]]).expand(b, 3, 3).clone()
    centre = torch.tensor([0.0, 0.0, 1.0]).expand(b, 3).clone()
    return View(torch.rand(b, 3, s, s, generator=g) * 2 - 1, masks, torch.rand(b, 2, s, s, generator=g), K, centre,
                torch.full((b,), s / (2 * s * 1.2)))  # fmt: skip


def test_network_shapes_order_and_determinism():
    torch.manual_seed(0)
    net = DepthMapNet(DepthMapNetConfig(image_size=32, width=8, levels=3)).eval()
    for p in net.head.parameters():  # a non-zero head, so that the maps vary
        torch.nn.init.normal_(p, std=0.5)
    view = _view(3, 32)
    with torch.no_grad():
        a, b = net(view), net(view)
    assert a.front.shape == a.back.shape == a.amodal.shape == (3, 2, 32, 32)
    assert a.log_scale.shape == (3,)
    assert (a.back >= a.front).all()
    assert torch.equal(a.front, b.front) and torch.equal(a.log_scale, b.log_scale)
    with pytest.raises(ValueError, match="32-px"):
        net(_view(1, 16))
    with pytest.raises(ValueError, match="divisible"):
        DepthMapNet(DepthMapNetConfig(image_size=30, levels=3))
    rays = crop_rays(view.K, 32)
    assert rays.shape == (3, 2, 32, 32)
    assert torch.allclose(rays[0, :, 16, 16], (torch.tensor([16.0, 16.0]) - 15.5) / (32 * 1.2))


def test_points_come_from_the_right_pixels_and_depths():
    s, b = 32, 2
    view = _view(b, s)
    front = torch.zeros(b, 2, s, s)
    back = torch.full((b, 2, s, s), 0.1)
    amodal = torch.full((b, 2, s, s), -10.0)
    amodal[:, 1, s // 4 : s // 2, s // 3 : 2 * s // 3] = 10.0  # the object's hidden part, behind the human
    out = DepthMapOutput(front, back, amodal, torch.zeros(b))
    d = torch.tensor([2.0, 3.0])
    g = torch.Generator().manual_seed(0)
    h, o = maps_to_points(out, view, d, 2000, generator=g)
    assert h.shape == o.shape == (b, 2000, 3)
    for i in range(b):
        z = h[i, :, 2]
        assert torch.isclose(z, d[i]).logical_or(torch.isclose(z, d[i] * 1.1)).all()
        uvw = h[i] @ view.K[i].T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        assert (u > s // 4 - 0.51).all() and (u < 3 * s // 4 - 0.49).all() and (v > s // 4 - 0.51).all() and (v < s // 2 - 0.49).all()
        ov = o[i] @ view.K[i].T
        rows = ov[:, 1] / ov[:, 2]
        assert (rows < s // 4 - 0.501).sum() == 0
        assert ((rows > s // 4) & (rows < s // 2)).any(), "the amodal pixels behind the human give object points"
    _, o_vis = maps_to_points(out, view, d, 2000, amodal=False, generator=g)
    rows = (o_vis[0] @ view.K[0].T)[:, 1] / (o_vis[0] @ view.K[0].T)[:, 2]
    assert (rows > s // 2 - 0.51).all(), "without amodal pixels only the object's own mask"


def _quad_area_ratio(n, d, K, x, y):
    """Naive reference: the area of the pixel (x, y)'s square on the plane n . p = d (its four corner
    rays intersected with the plane), over that of the same square on the plane z = its centre's depth."""
    Kinv = np.linalg.inv(K)

    def on_plane(u, v, normal, off):
        r = Kinv @ np.array([u, v, 1.0])
        return r * off / (normal @ r)

    def quad(normal, off):
        a, b, c, e = (on_plane(x + dx, y + dy, normal, off) for dx, dy in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)))
        return 0.5 * np.linalg.norm(np.cross(c - a, e - b))

    z = on_plane(x, y, n, d)[2]
    return quad(n, d) / quad(np.array([0.0, 0.0, 1.0]), z)


def test_pixel_areas_of_a_tilted_plane_against_a_per_pixel_reference():
    s = 24
    K = np.array([[40.0, 0.0, 11.0], [0.0, 44.0, 12.5], [0.0, 0.0, 1.0]])
    n = np.array([0.6, -0.3, 1.0])
    n = n / np.linalg.norm(n)
    d = 2.0 * n[2]
    Kinv = np.linalg.inv(K)
    z = np.array([[d / (n @ (Kinv @ np.array([x, y, 1.0]))) for x in range(s)] for y in range(s)])
    sel = np.zeros((s, s), bool)
    sel[3:20, 2:22] = True
    a = pixel_areas(torch.tensor(z), torch.tensor(sel), torch.tensor(K), clip=10.0).numpy()
    ref = np.array([_quad_area_ratio(n, d, K, x, y) for y, x in zip(*np.nonzero(sel), strict=True)])
    np.testing.assert_allclose(a[sel], ref, rtol=0.01)  # the border rows and columns: one-sided differences
    assert ref.min() < 1.1 < 1.25 < ref.max()  # the ratio varies over the plane (the rays' angle to it does)
    # clipped, and a lone pixel (no selected neighbour) counts as facing the camera
    lone = np.zeros((s, s), bool)
    lone[8, 8] = True
    assert pixel_areas(torch.tensor(z), torch.tensor(lone), torch.tensor(K), clip=10.0)[8, 8].item() == pytest.approx(1.0)
    assert pixel_areas(torch.tensor(z), torch.tensor(sel), torch.tensor(K), clip=1.1).max() <= 1.1 + 1e-6


def test_area_weighted_points_cover_a_sphere_uniformly():
    """A sphere's front and back depth maps (out to 0.97 of its outline): drawn per pixel, about a
    fifth of the points lie where the surface is within 60 degrees of grazing (|cos| < 0.5); drawn by
    area, as on the sphere itself, a third. On a sphere seen from far, a pixel ring at |cos| = c holds
    2c dc of the disc's area and 1 / c times as much surface (clipped at ``clip``)."""
    s, radius, dist = 96, 0.2, 20.0
    f = s * dist / (2.2 * radius)  # the sphere fills most of the crop, almost orthographic
    K = torch.tensor([[f, 0.0, (s - 1) / 2], [0.0, f, (s - 1) / 2], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:s, 0:s].astype(np.float64)
    rx, ry = (u - (s - 1) / 2) / f, (v - (s - 1) / 2) / f
    r2 = (rx**2 + ry**2) * dist**2
    inside = r2 < (0.97 * radius) ** 2
    half = np.sqrt(np.clip(radius**2 - r2, 0, None))
    front = torch.tensor(np.where(inside, (dist - half) / dist - 1, 0.0), dtype=torch.float32)
    back = torch.tensor(np.where(inside, (dist + half) / dist - 1, 0.0), dtype=torch.float32)
    masks = torch.zeros(1, 2, s, s)
    masks[0, 0] = torch.tensor(inside, dtype=torch.float32)
    masks[0, 1, :2, :2] = 1
    view = View(torch.zeros(1, 3, s, s), masks, torch.zeros(1, 2, s, s), K[None], torch.tensor([[0.0, 0.0, 1.0]]), torch.ones(1))
    out = DepthMapOutput(front[None, None].repeat(1, 2, 1, 1), back[None, None].repeat(1, 2, 1, 1), torch.full((1, 2, s, s), -10.0), torch.zeros(1))
    d = torch.tensor([dist])

    def grazing(clip):
        h, _ = maps_to_points(out, view, d, 20000, area_clip=clip, generator=torch.Generator().manual_seed(1))
        cos = ((h[0] - torch.tensor([0.0, 0.0, dist])) / radius)[:, 2].abs()
        return (cos < 0.5).float().mean().item()

    def expected(clip):
        c = np.linspace(np.sqrt(1 - 0.97**2), 1, 200001)
        dens = 2 * c * (1.0 if clip is None else np.minimum(1 / c, clip))
        return dens[c < 0.5].sum() / dens.sum()

    for clip in (None, 4.0):
        assert abs(grazing(clip) - expected(clip)) < 0.02, clip
    assert grazing(4.0) > grazing(None) + 0.1


# ----------------------------------------------------------------------------- packaged weights

HELD_OUT = Path(__file__).parent / "data" / "hdm_heldout.npz"  # frame 32 of eight test sequences (HDM's held-out set)


def _scores(net, cache, idx):
    from intertrack.eval.metrics import fscore

    view = cache.view(idx, "union")
    gh, go = cache.points(idx, None, None)
    d = torch.cat([gh, go], 1)[..., 2].mean(1)
    with torch.no_grad():
        out = net(view)
    h, o = maps_to_points(out, view, d, 2048, generator=torch.Generator().manual_seed(0))
    fh = fscore(h, gh.float(), 0.02).fscore.mean().item()
    fo = fscore(o, go.float(), 0.02).fscore.mean().item()
    scale = ((out.log_scale.exp() / view.radius) / d - 1).abs().mean().item()
    return {"human": fh, "object": fo, "scale_err": scale}


def test_packaged_weights_beat_an_untrained_model_on_unseen_frames():
    from intertrack.recon.depthmaps import load_depthmaps
    from intertrack.recon.hdm_data import HDMCache

    cache = HDMCache(HELD_OUT)
    idx = np.arange(len(cache))
    trained, meta = load_depthmaps()
    assert meta["model"] == "depthmaps" and meta["net"]["image_size"] == cache.image_size
    torch.manual_seed(0)
    untrained = DepthMapNet(DepthMapNetConfig.from_dict(meta["net"])).eval()
    a, b = _scores(trained, cache, idx), _scores(untrained, cache, idx)
    # these frames are of generator 0 (flat colours, noise backgrounds), which the weights never saw;
    # an untrained model's maps are flat at the crop's depth, inside the masks: a fair baseline
    # (measured: human 0.168 vs 0.119, object 0.328 vs 0.153 F@2cm, depth error 7.6% vs 10.1%)
    assert a["human"] > b["human"] + 0.03 and a["object"] > b["object"] + 0.1, (a, b)
    assert a["scale_err"] < b["scale_err"] - 0.01, (a, b)


def test_recon_depthmaps_on_a_sequence_without_gt(tmp_path):
    import shutil

    from intertrack.cli.main import main
    from intertrack.recon.points import PointsSeq

    from seq_fixture import write_seq

    seq = write_seq(tmp_path / "seq", t=3)
    shutil.rmtree(seq / "gt")  # as a user's own video: frames, masks and K only
    assert main(["recon", str(seq), "--out", str(tmp_path / "run"), "--recon", "depthmaps", "--depthmaps.num-points", "500"]) == 0
    p = PointsSeq.load(tmp_path / "run" / "recon" / "points.npz")
    assert p.source == "depthmaps" and p.human_points.shape == (3, 500, 3) and p.object_points.shape == (3, 500, 3)
    assert (p.human_points[..., 2] > 0).all() and len(p.info["depth_m"]) == 3
    # depth gt needs the GT
    assert main(["recon", str(seq), "--out", str(tmp_path / "run2"), "--recon", "depthmaps", "--depthmaps.depth", "gt"]) == 2


def test_gt_depth_points_are_the_learned_ones_moved_to_the_gt_depth(tmp_path):
    from dataclasses import replace

    from intertrack.data.sequence import read_sequence
    from intertrack.recon.depthmaps import DepthMapsConfig, depthmap_points, gt_depths

    from seq_fixture import push_gt_in_front, write_seq

    seq = read_sequence(push_gt_in_front(write_seq(tmp_path / "seq", t=3)))
    cfg = DepthMapsConfig(num_points=300)
    learned, gt = depthmap_points(seq, cfg, progress=False), depthmap_points(seq, replace(cfg, depth="gt"), progress=False)
    d = gt_depths(seq)
    np.testing.assert_allclose(gt.info["depth_m"], d, atol=1e-4)
    assert not np.allclose(learned.info["depth_m"], d, rtol=0.01)  # the learned depths differ
    moved = learned.at_depths(d)
    np.testing.assert_allclose(moved.human_points, gt.human_points, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(moved.object_points, gt.object_points, rtol=1e-4, atol=1e-5)


def test_cache_keeps_two_datasets_whose_sequences_share_a_name(tmp_path, monkeypatch):
    """`--data DS1 DS2` of two `intertrack synth` runs: their sequences have the same names (index,
    category, family); each gets its own cache file (one file would hold each in turn, the other's
    frames lost), a rerun builds nothing, and a name only one dataset has keeps its plain file."""
    import intertrack.recon.depthmaps_data as dd

    from seq_fixture import push_gt_in_front, write_seq

    for ds, name, t in (("a", "00000_box_carry", 2), ("b", "00000_box_carry", 3), ("b", "00001_box_carry", 2)):
        push_gt_in_front(write_seq(tmp_path / ds / "train" / name, t=t))
    built = []
    real = dd._sequence_arrays
    monkeypatch.setattr(dd, "_sequence_arrays", lambda s, *a: built.append(s) or real(s, *a))
    files = dd.build_cache([tmp_path / "a", tmp_path / "b"], "train", tmp_path / "cache", image_size=32, progress=False)
    assert len(files) == len(set(files)) == 3 and len(built) == 3
    assert files[2].name == "00001_box_carry.npz" and files[0].name.startswith("00000_box_carry-")
    frames = [len(np.load(f)["frame"]) for f in files]
    assert frames == [2, 3, 2]
    built.clear()
    assert dd.build_cache([tmp_path / "a", tmp_path / "b"], "train", tmp_path / "cache", image_size=32, progress=False) == files
    assert built == []


def test_mirrored_crops_pixel_by_pixel_and_the_mirrored_camera():
    """``mirror_arrays`` against a per-pixel loop; a pixel's ray through the mirrored crop's camera
    is the original ray with x negated (the mirrored scene), which is what training assumes."""
    from intertrack.recon.depthmaps import mirror_arrays

    rng = np.random.default_rng(0)
    b, s = 2, 6
    image = rng.integers(0, 255, (b, s, s, 3)).astype(np.uint8)
    masks = rng.integers(0, 2, (b, 2, s, s)).astype(np.uint8)
    dist = rng.integers(0, 255, (b, 2, s, s)).astype(np.uint8)
    K = np.array([[[40.0, 0.0, 2.2], [0.0, 41.0, 3.1], [0.0, 0.0, 1.0]]] * b)
    im2, m2, d2, K2 = mirror_arrays(image, masks, dist, K)
    for i in range(b):
        for y in range(s):
            for x in range(s):
                assert (im2[i, y, s - 1 - x] == image[i, y, x]).all()
                assert (m2[i, :, y, s - 1 - x] == masks[i, :, y, x]).all()
                assert (d2[i, :, y, s - 1 - x] == dist[i, :, y, x]).all()
    assert K[0, 0, 2] == 2.2  # the input is left as it was
    u, v, z = torch.tensor(1.0), torch.tensor(4.0), torch.tensor(2.5)
    p = backproject(u, v, z, torch.as_tensor(K[0]))
    q = backproject(s - 1 - u, v, z, torch.as_tensor(K2[0]))
    torch.testing.assert_close(q, p * torch.tensor([-1.0, 1.0, 1.0], dtype=p.dtype))


class _RampNet(torch.nn.Module):
    """A stand-in network: front = the pixel's column, back = the image's red channel (pointwise),
    amodal = the human mask, log scale = the column of the first masked pixel."""

    def forward(self, view):
        b, _, s, _ = view.masks.shape
        col = torch.arange(s, dtype=torch.float32).expand(b, 2, s, s)
        red = view.image[:, :1].expand(b, 2, s, s)
        first = view.masks[:, 0].amax(1).argmax(-1).float()
        return DepthMapOutput(col.clone(), red.clone(), view.masks[:, :1].expand(b, 2, s, s).clone(), first)


def test_mirror_average_keeps_what_is_mirror_symmetric_and_evens_out_what_is_not():
    from intertrack.recon.depthmaps import average_with_mirror
    from intertrack.recon.hdm_data import views_to_torch

    rng = np.random.default_rng(1)
    b, s = 2, 8
    arrays = (rng.integers(0, 255, (b, s, s, 3)).astype(np.uint8), rng.integers(0, 2, (b, 2, s, s)).astype(np.uint8),
              rng.integers(0, 255, (b, 2, s, s)).astype(np.uint8), np.array([[[40.0, 0, 3.0], [0, 40.0, 3.5], [0, 0, 1]]] * b))  # fmt: skip
    net = _RampNet()
    out = net(views_to_torch(*arrays))
    avg = average_with_mirror(net, out, *arrays)
    torch.testing.assert_close(avg.back, out.back)  # pointwise in the image: the mirror agrees
    torch.testing.assert_close(avg.amodal, out.amodal)
    torch.testing.assert_close(avg.front, torch.full_like(out.front, (s - 1) / 2))  # x and S - 1 - x
    masks = arrays[1][:, 0].max(1)
    last = np.array([s - 1 - np.flatnonzero(m)[-1] for m in masks], np.float32)  # the mirror's first column
    torch.testing.assert_close(avg.log_scale, (out.log_scale + torch.as_tensor(last)) / 2)
