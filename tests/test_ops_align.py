import pytest
import torch

from intertrack.ops import apply_similarity, random_rotations, similarity_align

from conftest import assert_close, gradcheck


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_umeyama_recovers_random_similarity(batch, gen):
    n = int(torch.tensor(batch).prod()) if batch else 1
    R = random_rotations(n, generator=gen, dtype=torch.float64).reshape(*batch, 3, 3)
    s = torch.rand(batch, generator=gen, dtype=torch.float64) * 3 + 0.2
    t = torch.randn(*batch, 3, generator=gen, dtype=torch.float64) * 5
    src = torch.randn(*batch, 100, 3, generator=gen, dtype=torch.float64)
    dst = s[..., None, None] * src @ R.transpose(-1, -2) + t[..., None, :]
    est = similarity_align(src, dst)
    assert (est.s - s).abs().max() < 1e-5
    assert (est.R - R).abs().max() < 1e-5
    assert (est.t - t).abs().max() < 1e-5
    assert_close(apply_similarity(est, src), dst, atol=1e-6, rtol=0)


def test_umeyama_float32_and_rigid(gen):
    R = random_rotations(1, generator=gen)[0]
    src = torch.randn(200, 3, generator=gen)
    dst = src @ R.T + torch.tensor([1.0, -2.0, 0.5])
    est = similarity_align(src, dst, with_scale=False)
    assert est.s.item() == 1.0
    assert (est.R - R).abs().max() < 1e-5
    assert torch.linalg.det(est.R).item() == pytest.approx(1.0, abs=1e-5)


def test_umeyama_never_returns_a_reflection(gen):
    src = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    dst = src * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # a mirror image
    est = similarity_align(src, dst)
    assert torch.linalg.det(est.R).item() == pytest.approx(1.0)


def test_umeyama_weights_ignore_outliers(gen):
    R = random_rotations(1, generator=gen, dtype=torch.float64)[0]
    src = torch.randn(60, 3, generator=gen, dtype=torch.float64)
    dst = 2 * src @ R.T
    dst[:10] += 100.0
    w = torch.ones(60, dtype=torch.float64)
    w[:10] = 0
    est = similarity_align(src, dst, weights=w)
    assert (est.R - R).abs().max() < 1e-8 and abs(est.s.item() - 2) < 1e-8


def test_umeyama_gradcheck(gen):
    src = torch.randn(6, 3, generator=gen)
    dst = torch.randn(6, 3, generator=gen)
    gradcheck(lambda a, b: similarity_align(a, b).s, src, dst)
    gradcheck(lambda a, b: similarity_align(a, b).t, src, dst)


def test_umeyama_errors():
    with pytest.raises(ValueError, match="both be"):
        similarity_align(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="at least 3"):
        similarity_align(torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="weights"):
        similarity_align(torch.zeros(5, 3), torch.zeros(5, 3), weights=torch.ones(4))
