import pytest
import torch

from intertrack.ops import (
    acceleration,
    face_areas,
    face_normals,
    sample_surface,
    velocity,
    vertex_normals,
)

from conftest import assert_close, gradcheck


def test_acceleration_of_quadratic_is_constant():
    t = torch.arange(10, dtype=torch.float64)
    x = torch.stack([3 * t**2, -t**2 + t, torch.ones_like(t)], dim=-1)  # (T, 3)
    a = acceleration(x)
    assert a.shape == (8, 3)
    assert_close(a, torch.tensor([6.0, -2.0, 0.0], dtype=torch.float64).expand(8, 3))
    assert_close(velocity(x)[0], x[1] - x[0])


def test_acceleration_along_other_dim_matches_naive(gen):
    x = torch.randn(2, 7, 4, generator=gen, dtype=torch.float64)
    ref = torch.stack([x[:, i + 1] - 2 * x[:, i] + x[:, i - 1] for i in range(1, 6)], dim=1)
    assert_close(acceleration(x, dim=1), ref)
    gradcheck(lambda y: acceleration(y, dim=1), x[:, :4])


def test_acceleration_too_short():
    with pytest.raises(ValueError, match="at least 3"):
        acceleration(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="at least 2"):
        velocity(torch.zeros(1, 3))


def _cube():
    import trimesh

    m = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    return torch.tensor(m.vertices, dtype=torch.float64), torch.tensor(m.faces, dtype=torch.long)


def test_areas_normals_of_box():
    v, f = _cube()
    assert face_areas(v, f).sum().item() == pytest.approx(2 * (2 + 3 + 6))
    n = face_normals(v, f)
    centroids = v[f].mean(1)
    assert torch.all((n * centroids).sum(-1) > 0)  # outward
    vn = vertex_normals(v, f)
    assert torch.all((vn * v).sum(-1) > 0)


def test_sample_surface_on_box(gen):
    v, f = _cube()
    s = sample_surface(v.expand(2, -1, -1), f, 5000, generator=gen)
    assert s.points.shape == (2, 5000, 3) and s.face_idx.shape == (2, 5000)
    p = s.points
    half = torch.tensor([0.5, 1.0, 1.5], dtype=torch.float64)
    # every sample lies on a face of the box
    on_face = ((p.abs() - half).abs() < 1e-9).any(-1)
    assert on_face.all()
    # area-uniform: share of samples on the two 2x3 faces (x = +-0.5) is 12/22
    share = ((p[..., 0].abs() - 0.5).abs() < 1e-9).double().mean().item()
    assert share == pytest.approx(12 / 22, abs=0.02)


def test_sample_surface_is_differentiable_and_seeded(gen):
    v, f = _cube()
    v = v.clone().requires_grad_(True)
    s = sample_surface(v, f, 100, generator=torch.Generator().manual_seed(3))
    s.points.sum().backward()
    # every sample's barycentrics sum to one, so d(sum)/dv sums to the number of samples per axis
    assert_close(v.grad.sum(0), torch.full((3,), 100.0, dtype=torch.float64))
    s2 = sample_surface(v.detach(), f, 100, generator=torch.Generator().manual_seed(3))
    assert torch.equal(s.points.detach(), s2.points)


def test_mesh_errors():
    v, f = _cube()
    with pytest.raises(ValueError, match="face indices"):
        face_areas(v[:3], f)
    with pytest.raises(ValueError, match="num_samples"):
        sample_surface(v, f, 0)
    with pytest.raises(ValueError, match="zero surface"):
        sample_surface(torch.zeros_like(v), f, 10)


def test_barycentric_map_is_interpolate_barycentric_as_one_sparse_product(gen):
    import warnings

    from intertrack.ops import BarycentricMap, interpolate_barycentric

    v, f = _cube()
    s = sample_surface(v, f, 300, generator=gen)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no sparse-tensor warnings on the console
        m = BarycentricMap(f, s.face_idx, s.bary, len(v))
    vals = torch.randn(2, 4, len(v), 3, dtype=torch.float64, generator=gen)  # any batch shape
    assert_close(m(vals), interpolate_barycentric(vals, f, s.face_idx, s.bary))
    assert_close(m(v), s.points)  # and unbatched
    # gradients: the naive gathers' and a finite-difference check
    x = vals.clone().requires_grad_(True)
    w = torch.randn(2, 4, 300, 3, dtype=torch.float64, generator=gen)
    (g,) = torch.autograd.grad((m(x) * w).sum(), x)
    (g_ref,) = torch.autograd.grad((interpolate_barycentric(x, f, s.face_idx, s.bary) * w).sum(), x)
    assert_close(g, g_ref)
    gradcheck(lambda t: m(t), vals[0, :1].clone().requires_grad_(True))
    assert m(vals.float()).dtype == torch.float32  # follows the values' dtype
    with pytest.raises(ValueError, match="values have 5 vertices"):
        m(vals[..., :5, :])
    with pytest.raises(ValueError, match="face_idx must be"):
        BarycentricMap(f, s.face_idx[None], s.bary, len(v))
