import pytest
import torch

from intertrack.ops import chamfer_distance, chamfer_distance_naive, knn, knn_naive, nearest
from intertrack.ops.knn import kd_trees, nearest_indices_pair

from conftest import assert_close, gradcheck


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_knn_matches_naive(dtype, batch, gen):
    x = torch.randn(*batch, 50, 3, generator=gen, dtype=dtype)
    y = torch.randn(*batch, 70, 3, generator=gen, dtype=dtype)
    fast = knn(x, y, k=4)
    ref = knn_naive(x, y, k=4)
    assert fast.dists.shape == (*batch, 50, 4) and fast.idx.shape == (*batch, 50, 4)
    assert_close(fast.dists, ref.dists)
    assert torch.equal(fast.idx, ref.idx)  # random points: no ties
    assert torch.all(fast.dists[..., 1:] >= fast.dists[..., :-1])


def test_nearest_shapes_and_exact_hit(gen):
    y = torch.randn(30, 3, generator=gen)
    r = nearest(y[:7], y)
    assert r.dists.shape == (7,) and torch.equal(r.idx, torch.arange(7))
    assert torch.all(r.dists == 0)


def _chamfer_loop(x: torch.Tensor, y: torch.Tensor, squared: bool) -> torch.Tensor:
    """The documented Chamfer distance spelled out with Python loops (nothing shared with
    intertrack.ops.knn): per frame, the mean over x of the distance to its nearest y plus the mean
    over y of the distance to its nearest x (squared distances with ``squared``)."""
    out = []
    for xb, yb in zip(x, y, strict=True):
        def nn(a, b):
            return torch.stack([min(((p - q) ** 2).sum() for q in b) for p in a])

        d_xy, d_yx = nn(xb, yb), nn(yb, xb)  # squared nearest distances
        if not squared:
            d_xy, d_yx = d_xy.sqrt(), d_yx.sqrt()
        out.append(d_xy.mean() + d_yx.mean())
    return torch.stack(out)


@pytest.mark.parametrize("squared", [False, True])
def test_chamfer_matches_a_loop_forward_and_backward(squared, gen):
    x = torch.randn(2, 40, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    y = torch.randn(2, 60, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    a = chamfer_distance(x, y, squared=squared)
    b = _chamfer_loop(x, y, squared)
    assert a.shape == (2,)
    assert_close(a, b)
    ga = torch.autograd.grad(a.sum(), (x, y))
    gb = torch.autograd.grad(b.sum(), (x, y))
    for u, v in zip(ga, gb, strict=True):
        assert_close(u, v)
        assert u.abs().sum() > 0
    # the dense reference the other tests use agrees with the loop
    assert_close(chamfer_distance_naive(x, y, squared=squared), b)


def test_chamfer_gradcheck(gen):
    x = torch.randn(6, 3, generator=gen)
    y = torch.randn(9, 3, generator=gen)
    gradcheck(lambda a, b: chamfer_distance(a, b), x, y)
    gradcheck(lambda a, b: chamfer_distance(a, b, squared=True), x, y)


def test_chamfer_known_value():
    x = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    y = torch.tensor([[0.0, 0, 0], [0, 2, 0], [1, 0, 0]])
    # x->y: 0, 0 ; y->x: 0, sqrt(1+4)... nearest of (0,2,0) is (0,0,0) at 2
    assert chamfer_distance(x, y).item() == pytest.approx(0 + (0 + 2 + 0) / 3)
    assert chamfer_distance(x, x).item() == 0


def test_zero_distance_gradient_is_finite():
    x = torch.zeros(3, 3, requires_grad=True)
    chamfer_distance(x, x.detach().clone()).backward()
    assert torch.isfinite(x.grad).all()


def test_knn_errors():
    with pytest.raises(ValueError, match="empty"):
        knn(torch.zeros(0, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="point dims"):
        knn(torch.zeros(2, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="batch dims"):
        knn(torch.zeros(2, 5, 3), torch.zeros(3, 4, 3))
    with pytest.raises(ValueError, match="k must be"):
        knn(torch.zeros(2, 3), torch.zeros(4, 3), k=5)


def test_cached_chamfer_matches_and_reuses_indices():
    from intertrack.ops.knn import CachedChamfer, chamfer_distance

    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 40, 3, generator=g, dtype=torch.float64)
    y = torch.rand(2, 60, 3, generator=g, dtype=torch.float64)
    cc = CachedChamfer(y, every=3)
    torch.testing.assert_close(cc(x, 0), chamfer_distance(x, y))
    moved = x + 0.3
    # step 1: stale neighbours (from x), so not the true Chamfer of the moved points
    stale = cc(moved, 1)
    assert (stale >= chamfer_distance(moved, y) - 1e-12).all()
    torch.testing.assert_close(cc(moved, 3), chamfer_distance(moved, y))  # re-searched
    xg = x.clone().requires_grad_(True)
    CachedChamfer(y)(xg).sum().backward()
    assert torch.isfinite(xg.grad).all() and xg.grad.abs().sum() > 0


@pytest.mark.parametrize("offset", [0.0, 0.5, 5.0])
def test_nearest_indices_pair_matches_a_search_of_the_union(offset, gen):
    """The nearest point in y1 and in cat([y1, y2]) (y2 searched only where it could be nearer)
    equal dense searches, for y2 overlapping y1, beside it and far away, with outliers in x."""
    x = torch.randn(3, 300, 3, generator=gen, dtype=torch.float64)
    x[:, :5] += 4.0  # points far from both sets fall in the last bucket with a wide bound
    y1 = torch.randn(3, 200, 3, generator=gen, dtype=torch.float64)
    y2 = torch.randn(3, 150, 3, generator=gen, dtype=torch.float64) * 0.5 + offset
    own, union = nearest_indices_pair(x, y1, y2)
    assert own.shape == union.shape == (3, 300) and own.dtype == torch.long
    assert torch.equal(own, knn_naive(x, y1).idx[..., 0])
    assert torch.equal(union, knn_naive(x, torch.cat([y1, y2], 1)).idx[..., 0])
    if offset == 0.0:
        assert (union >= 200).any() and (union < 200).any()  # both sets win somewhere
    if offset == 5.0:
        assert torch.equal(union[:, 5:], own[:, 5:])  # only the outliers near y2 go to it
    for buckets in (1, 1000):  # one bound for all; more buckets than points
        assert torch.equal(nearest_indices_pair(x, y1, y2, buckets=buckets)[1], union)
    trees = kd_trees(y1), kd_trees(y2)
    assert torch.equal(nearest_indices_pair(x, y1, y2, trees1=trees[0], trees2=trees[1])[1], union)
