import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from intertrack.ops import (
    edge_distance_map,
    edge_loss,
    owned_points,
    silhouette_loss,
    soft_silhouette,
    soft_silhouette_naive,
    splat_target,
    zbuffer_owners,
)

from conftest import assert_close, gradcheck

H, W = 18, 22
K = [[20.0, 0.0, 10.5], [0.0, 21.0, 8.0], [0.0, 0.0, 1.0]]


def scene(gen, b=3, n=40, dtype=torch.float64):
    """Points around z = 2 spilling past the image border, some behind the camera."""
    p = torch.randn(b, n, 3, generator=gen, dtype=dtype) * torch.tensor([1.2, 1.0, 0.3], dtype=dtype)
    p[..., 2] += 2.0
    p[0, :4, 2] = -1.0  # behind the camera
    p[1, :2, 2] = 0.0  # on the camera plane
    return p


def _splat_loop(points: np.ndarray, K: list, radius: float) -> np.ndarray:
    """The documented splat written out point by point (its own pinhole projection, nothing shared
    with intertrack.ops.splat): a point in front of the camera covers the pixels (centres at integer
    coordinates) within ``radius`` of its projection with alpha = 1 - d^2 / r^2, and the silhouette
    is 1 - prod(1 - alpha (1 - 1e-6))."""
    (fx, s, cx), (_, fy, cy) = K[0], K[1]
    yy, xx = np.mgrid[:H, :W].astype(np.float64)
    out = []
    for frame in points:
        transmittance = np.ones((H, W))
        for x, y, z in frame:
            if z <= 0:
                continue
            u, v = fx * x / z + s * y / z + cx, fy * y / z + cy
            d2 = (xx - u) ** 2 + (yy - v) ** 2
            alpha = np.where(d2 < radius**2, 1 - d2 / radius**2, 0.0)
            transmittance *= 1 - alpha * (1 - 1e-6)
        out.append(1 - transmittance)
    return np.stack(out)


@pytest.mark.parametrize("radius", [0.5, 0.96, 1.0, 1.7, 3.2])
def test_soft_silhouette_matches_a_per_point_loop(radius, gen):
    p = scene(gen)
    Kt = torch.tensor(K, dtype=torch.float64)
    fast = soft_silhouette(p, Kt, (H, W), radius_px=radius)
    assert fast.shape == (3, H, W) and fast.dtype == torch.float64
    np.testing.assert_allclose(fast.numpy(), _splat_loop(p.numpy(), K, radius), atol=1e-12, rtol=0)
    assert fast.max() > 0.5  # the scene covers pixels (not an empty image matched by an empty one)
    # and the dense reference the other tests use agrees with the loop
    np.testing.assert_allclose(soft_silhouette_naive(p, Kt, (H, W), radius_px=radius).numpy(),
                               _splat_loop(p.numpy(), K, radius), atol=1e-12, rtol=0)  # fmt: skip


def test_soft_silhouette_batch_dims_per_frame_K_and_valid(gen):
    p = scene(gen, b=4).reshape(2, 2, 40, 3)
    Ks = torch.tensor(K, dtype=torch.float64).expand(2, 2, 3, 3).clone()
    Ks[1, 0, 0, 0] = 30.0
    valid = torch.rand(2, 2, 40, generator=gen) > 0.3
    fast = soft_silhouette(p, Ks, (H, W), valid=valid)
    ref = soft_silhouette_naive(p, Ks, (H, W), valid=valid)
    assert fast.shape == (2, 2, H, W)
    assert_close(fast, ref, atol=1e-12, rtol=0)
    # invalid points are the same as absent points
    one = soft_silhouette(p[1, 0][valid[1, 0]], Ks[1, 0], (H, W))
    assert_close(fast[1, 0], one, atol=1e-12, rtol=0)
    # unbatched
    assert soft_silhouette(p[0, 0], Ks[0, 0], (H, W)).shape == (H, W)


def test_soft_silhouette_single_point_profile():
    # a point at pixel (row 5, column 7), depth 2: alpha = 1 - d^2 / r^2 around it, zero beyond r
    Kt = torch.tensor(K, dtype=torch.float64)
    x = (7 - K[0][2]) * 2.0 / K[0][0]
    y = (5 - K[1][2]) * 2.0 / K[1][1]
    s = soft_silhouette(torch.tensor([[x, y, 2.0]], dtype=torch.float64), Kt, (H, W), radius_px=1.7)
    yy, xx = np.mgrid[:H, :W]
    d2 = (xx - 7.0) ** 2 + (yy - 5.0) ** 2
    expect = np.clip(1 - d2 / 1.7**2, 0, None) * (1 - 1e-6)
    np.testing.assert_allclose(s.numpy(), expect, atol=1e-12)
    assert int((s > 0).sum()) == 9  # the disc of radius 1.7 on the pixel grid


def test_soft_silhouette_behind_camera_and_outside_is_empty():
    Kt = torch.tensor(K)
    p = torch.tensor([[[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [100.0, 0.0, 1.0], [0.0, -50.0, 1.0]]])
    assert soft_silhouette(p, Kt, (H, W)).abs().max() == 0


def test_soft_silhouette_float32_matches_naive(gen):
    p = scene(gen, dtype=torch.float32)
    Kt = torch.tensor(K)
    assert_close(soft_silhouette(p, Kt, (H, W)), soft_silhouette_naive(p, Kt, (H, W)), atol=1e-5, rtol=1e-5)


def test_soft_silhouette_gradients_match_naive(gen):
    p = scene(gen).requires_grad_(True)
    Kt = torch.tensor(K, dtype=torch.float64)
    w = torch.rand(3, H, W, generator=gen, dtype=torch.float64)
    (g_fast,) = torch.autograd.grad((soft_silhouette(p, Kt, (H, W)) * w).sum(), p)
    (g_ref,) = torch.autograd.grad((soft_silhouette_naive(p, Kt, (H, W)) * w).sum(), p)
    assert_close(g_fast, g_ref, atol=1e-10, rtol=1e-8)
    assert g_fast[0, :4].abs().max() == 0  # behind the camera: no gradient
    assert torch.isfinite(g_fast).all() and g_fast.abs().max() > 0


def test_soft_silhouette_gradcheck(gen):
    p = torch.tensor([[[0.02, 0.01, 1.0], [0.05, -0.03, 1.1], [-0.04, 0.02, 0.9]]], dtype=torch.float64)
    p = p + 0.003 * torch.randn(p.shape, generator=gen, dtype=torch.float64)
    Kt = torch.tensor([[40.0, 0.0, 4.5], [0.0, 40.0, 4.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    gradcheck(lambda x: soft_silhouette(x, Kt, (9, 10), radius_px=1.7), p)
    gradcheck(lambda k: soft_silhouette(p, k, (9, 10), radius_px=1.7), Kt)


def test_soft_silhouette_errors():
    Kt = torch.tensor(K)
    p = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match="points_cam"):
        soft_silhouette(torch.zeros(2, 5, 2), Kt, (H, W))
    with pytest.raises(ValueError, match="points_cam"):
        soft_silhouette(torch.zeros(5, 3, dtype=torch.long), Kt, (H, W))
    with pytest.raises(ValueError, match="points_cam"):
        soft_silhouette(torch.full((2, 5, 3), math.nan), Kt, (H, W))
    with pytest.raises(ValueError, match="K"):
        soft_silhouette(p, torch.eye(4), (H, W))
    with pytest.raises(ValueError, match="K"):
        soft_silhouette(p, Kt.expand(3, 3, 3), (H, W))
    with pytest.raises(ValueError, match="size"):
        soft_silhouette(p, Kt, (H, 0))
    with pytest.raises(ValueError, match="size"):
        soft_silhouette(p, Kt, (H, W, 3))
    with pytest.raises(ValueError, match="radius_px"):
        soft_silhouette(p, Kt, (H, W), radius_px=0)
    with pytest.raises(ValueError, match="valid"):
        soft_silhouette(p, Kt, (H, W), valid=torch.ones(2, 4, dtype=torch.bool))


def test_silhouette_loss_ignores_person_only_pixels():
    s = torch.zeros(1, 4, 4, dtype=torch.float64)
    s[0, 0, :] = 1.0  # row 0 rendered
    obj = torch.zeros(1, 4, 4, dtype=torch.bool)
    obj[0, 1, :] = True  # row 1 is object
    hum = torch.zeros(1, 4, 4, dtype=torch.bool)
    hum[0, 0, :2] = True  # half of row 0 is person-only: the object may be hidden there
    hum[0, 1, :1] = True  # person over object pixels: still object pixels, kept
    loss = silhouette_loss(s, obj, hum)
    assert loss.shape == (1,) and loss.item() == pytest.approx(2 + 4)
    assert silhouette_loss(s, obj, hum, occlusion_aware=False).item() == pytest.approx(4 + 4)
    # float masks are thresholded at 0.5; the loss is differentiable in S
    s.requires_grad_(True)
    silhouette_loss(s, obj.double() * 0.9, hum.double()).sum().backward()
    assert s.grad[0, 0, :2].abs().max() == 0 and s.grad[0, 0, 2:].min() > 0


def test_splat_target_against_per_pixel_reference():
    rng = np.random.default_rng(3)
    m = np.zeros((2, 9, 11), bool)
    m[0, 2:6, 3:8] = True
    m[0, 7, 1] = True
    m[1] = rng.random((9, 11)) > 0.85
    reach = 0.6
    out = splat_target(m, reach)
    assert out.shape == m.shape and out.dtype == np.float32
    for b in range(2):
        on = np.argwhere(m[b])
        for i in range(9):
            for j in range(11):
                if m[b, i, j]:
                    want = 1.0
                else:
                    d = min(math.hypot(i - a, j - c) for a, c in on)
                    want = min(max(reach + 1.0 - d, 0.0), 1.0)
                assert out[b, i, j] == pytest.approx(want, abs=1e-6)
    assert np.array_equal(splat_target(m, 0.0), m.astype(np.float32))
    assert not splat_target(np.zeros((1, 4, 4), bool), 0.5).any()  # an empty mask stays empty
    with pytest.raises(ValueError, match="reach_px"):
        splat_target(m, -0.1)
    with pytest.raises(ValueError, match="B, H, W"):
        splat_target(m[0], 0.5)


def test_silhouette_term_optimum_is_the_outlined_surface():
    """A flat disc facing the camera, densely sampled and splatted as the human stage does: against
    its bare mask the loss is lowest for a smaller disc; against splat_target of the mask at the
    splat's overreach, for the disc itself."""
    f, size, r_px = 100.0, 48, 15.0
    K = torch.tensor([[f, 0.0, 23.5], [0.0, f, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    g = torch.linspace(-1, 1, 241, dtype=torch.float64)
    xy = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[(xy**2).sum(-1) <= 1]  # unit disc, 0.125 px apart at r_px
    yy, xx = np.mgrid[:size, :size]
    mask = ((xx - 23.5) ** 2 + (yy - 23.5) ** 2 <= r_px**2)[None]
    none = torch.zeros(1, size, size, dtype=torch.bool)

    def best(target):
        scales = np.linspace(0.9, 1.06, 17)
        losses = []
        for k in scales:
            p = torch.cat([xy * (k * r_px / f), torch.ones(len(xy), 1, dtype=torch.float64)], -1)[None]
            S = soft_silhouette(p, K, (size, size), radius_px=0.7)
            losses.append(silhouette_loss(S, torch.as_tensor(mask), none, target=target).item())
        return scales[int(np.argmin(losses))]

    assert best(None) <= 0.98
    assert abs(best(torch.as_tensor(splat_target(mask, 0.5))) - 1.0) <= 0.011


def test_silhouette_loss_with_target():
    s = torch.rand(2, 5, 6, dtype=torch.float64, requires_grad=True)
    obj = torch.zeros(2, 5, 6, dtype=torch.bool)
    obj[:, 1:4, 2:5] = True
    hum = torch.zeros(2, 5, 6, dtype=torch.bool)
    hum[:, 0, :] = True  # person-only row: left out
    goal = torch.as_tensor(splat_target(obj.numpy(), 0.5), dtype=torch.float64)
    want = (((s * (~(hum & ~obj)).double()) - goal) ** 2).sum((-2, -1))
    got = silhouette_loss(s, obj, hum, target=goal)
    assert_close(got, want)
    got.sum().backward()
    assert s.grad[:, 0].abs().max() == 0 and s.grad[:, 1:].abs().sum() > 0
    with pytest.raises(ValueError, match="target"):
        silhouette_loss(s, obj, hum, target=goal[:, :4])


def test_silhouette_loss_errors():
    s = torch.zeros(2, 4, 4)
    with pytest.raises(ValueError, match="object_mask"):
        silhouette_loss(s, torch.zeros(2, 4, 5), torch.zeros(2, 4, 4))
    with pytest.raises(ValueError, match="human_mask"):
        silhouette_loss(s, torch.zeros(2, 4, 4), torch.zeros(4, 4))
    with pytest.raises(ValueError, match="silhouette"):
        silhouette_loss(torch.zeros(4, 4), torch.zeros(4, 4), torch.zeros(4, 4))


def test_edge_distance_map_and_loss():
    m = np.zeros((30, 30), dtype=bool)
    m[10:20, 12:18] = True
    d = edge_distance_map(m)
    assert d.shape == m.shape and d.dtype == np.float32
    band = ndimage.binary_dilation(m, np.ones((7, 7), bool)) & ~m
    assert np.all(d[band] == 0) and np.all(d[~band] > 0)
    assert d[15, 15] == pytest.approx(np.sqrt(3.0))  # 3 px from the band (column 18)
    assert d[0, 0] == pytest.approx(np.sqrt(np.hypot(7 - 0, 9 - 0)), rel=1e-6)  # to band corner (7, 9)
    # empty band: no edge term
    assert not edge_distance_map(np.zeros((5, 5), bool)).any()
    assert not edge_distance_map(np.ones((5, 5), bool)).any()
    # the rendered outer band on the reference band costs nothing; shifted, it costs
    s = torch.from_numpy(m[None].astype(np.float64))
    assert edge_loss(s, d).item() == pytest.approx(0.0)
    shifted = torch.roll(s, 5, dims=-1)
    both = edge_loss(torch.cat([s, shifted]), torch.from_numpy(d))
    assert both.shape == (2,) and both[1] > 1.0
    with pytest.raises(ValueError, match="dist_map"):
        edge_loss(s, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="mask"):
        edge_distance_map(np.zeros((2, 3, 3), bool))


def zbuffer_loop(p, Kt, h, w, r, valid=None):
    """Brute force: every point, every pixel, nearest depth wins, ties to the smaller index."""
    owner = -np.ones((h, w), dtype=np.int64)
    depth = np.full((h, w), np.inf)
    for i, (x, y, z) in enumerate(p.tolist()):
        if z <= 1e-6 or (valid is not None and not valid[i]):
            continue
        u = Kt[0][0] * x / z + Kt[0][1] * y / z + Kt[0][2]
        v = Kt[1][1] * y / z + Kt[1][2]
        for row in range(h):
            for col in range(w):
                if (col - u) ** 2 + (row - v) ** 2 < r * r and z < depth[row, col]:
                    depth[row, col], owner[row, col] = z, i
    return owner


@pytest.mark.parametrize("radius", [0.6, 0.96, 1.7])
def test_zbuffer_matches_loop(radius, gen):
    p = scene(gen, b=2, n=60)
    p[1, 10:20, 2] = 2.0  # exact depth ties
    valid = torch.rand(2, 60, generator=gen) > 0.2
    got = zbuffer_owners(p, torch.tensor(K, dtype=torch.float64), (H, W), radius_px=radius, valid=valid)
    assert got.shape == (2, H, W) and got.dtype == torch.long
    for b in range(2):
        ref = zbuffer_loop(p[b].numpy(), K, H, W, radius, valid[b].numpy())
        np.testing.assert_array_equal(got[b].numpy(), ref)
    # coverage agrees with the soft silhouette's support
    s = soft_silhouette(p, torch.tensor(K, dtype=torch.float64), (H, W), radius_px=radius, valid=valid)
    assert torch.equal(got >= 0, s > 0)
    # unbatched; owned points
    one = zbuffer_owners(p[0], torch.tensor(K, dtype=torch.float64), (H, W), radius_px=radius)
    assert one.shape == (H, W)
    owned = owned_points(got, 60)
    assert owned.shape == (2, 60)
    for b in range(2):
        assert set(torch.nonzero(owned[b]).flatten().tolist()) == set(got[b][got[b] >= 0].unique().tolist())
    assert owned_points(got, 10).shape == (2, 10)


def test_zbuffer_nearest_wins():
    Kt = torch.tensor(K)
    far, near = [0.0, 0.0, 3.0], [0.0, 0.0, 1.5]
    o = zbuffer_owners(torch.tensor([far, near]), Kt, (H, W), radius_px=1.0)
    assert set(o.unique().tolist()) == {-1, 1}
    assert zbuffer_owners(torch.tensor([[0.0, 0.0, -1.0]]), Kt, (H, W)).max() == -1
