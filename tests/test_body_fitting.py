import pytest
import torch

from intertrack.body import load_body_model
from intertrack.body.fitting import fit_to_vertices, init_from_vertices, scale_translation_fit

from smpl_fixture import make_smpl_file


@pytest.fixture(scope="module")
def tracking():
    return load_body_model("anny", topology="tracking")


def _bodies(model, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = model.random_params(n, generator=g, orientation="any")
    p.transl = torch.randn(n, 3, generator=g)
    with torch.no_grad():
        return p, model(p).vertices


def test_scale_translation_fit_recovers_exact():
    g = torch.Generator().manual_seed(0)
    src = torch.randn(4, 50, 3, generator=g)
    s = torch.rand(4, generator=g) + 0.5
    t = torch.randn(4, 3, generator=g)
    s2, t2 = scale_translation_fit(src, s[:, None, None] * src + t[:, None])
    torch.testing.assert_close(s2, s)
    torch.testing.assert_close(t2, t)


def test_closed_form_start_is_close_and_refinement_is_accurate(tracking):
    p, v = _bodies(tracking, 16)
    p0 = init_from_vertices(tracking, v, shape=p.shape)
    with torch.no_grad():
        e0 = (tracking(p0).vertices - v).norm(dim=-1).mean(-1)
    # per-part Kabsch already lands within a few cm in any orientation (LBS blending is the residue)
    assert e0.max() < 0.05
    fit = fit_to_vertices(tracking, v, shape=p.shape, iterations=100)
    assert fit.v2v.mean() < 0.005 and fit.v2v.max() < 0.01
    assert fit.v2v.mean() < 0.3 * e0.mean()
    # unknown shape: shape candidates + Gauss-Newton on the shape
    fit = fit_to_vertices(tracking, v)
    assert fit.v2v.mean() < 0.008 and fit.v2v.max() < 0.02
    lo, hi = tracking.shape_bounds
    assert (fit.params.shape >= lo).all() and (fit.params.shape <= hi).all()


def test_fit_scale(tracking):
    p, v = _bodies(tracking, 4, seed=1)
    fit = fit_to_vertices(tracking, 1.1 * v, shape=p.shape, fit_scale=True)
    assert fit.v2v.max() < 0.01
    torch.testing.assert_close(fit.params.scale, torch.full((4,), 1.1), atol=0.02, rtol=0)


def test_fit_works_for_smpl(tmp_path):
    body = load_body_model("smpl", model_path=make_smpl_file(tmp_path / "SMPL_NEUTRAL.pkl"))
    g = torch.Generator().manual_seed(0)
    p = body.random_params(4, generator=g, orientation="any")
    with torch.no_grad():
        v = body(p).vertices
    fit = fit_to_vertices(body, v)
    assert fit.v2v.max() < 0.01


def test_fit_errors(tracking):
    with pytest.raises(ValueError, match="1229"):
        fit_to_vertices(tracking, torch.zeros(2, 100, 3))
    bad = torch.zeros(1, tracking.num_vertices, 3)
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fit_to_vertices(tracking, bad)


def test_adult_bounds_hold_the_age_and_leave_adults_alone(tracking):
    lo, hi = tracking.fit_bounds("adult")
    k = tracking.shape_names.index("age")
    # the adult range is the one random_shape draws from (18-65 years), the rest [0, 1]
    drawn = tracking.random_shape(200, generator=torch.Generator().manual_seed(3))
    assert lo[k] <= drawn[:, k].min() and drawn[:, k].max() <= hi[k]
    assert 0.7 < lo[k] < hi[k] < 0.9
    # the height phenotype: the central 99% of the adults random_shape draws
    kh = tracking.shape_names.index("height")
    inside = ((drawn[:, kh] >= lo[kh]) & (drawn[:, kh] <= hi[kh])).float().mean()
    assert 0.1 < lo[kh] < 0.3 and 0.45 < hi[kh] < 0.7 and inside >= 0.97
    others = [i for i in range(len(tracking.shape_names)) if i not in (k, kh)]
    assert (lo[others] == 0).all() and (hi[others] == 1).all()
    assert tracking.fit_bounds("any")[0][k] == 0 and tracking.fit_bounds("any")[1][k] == 1
    with pytest.raises(ValueError, match="population"):
        tracking.fit_bounds("children")
    # a child's body: free, the fit finds the child; adult-bounded, the age stays adult
    p, _ = _bodies(tracking, 2, seed=4)
    p.shape[:, k] = 0.2
    with torch.no_grad():
        v = tracking(p).vertices
    free = fit_to_vertices(tracking, v, init=p, rounds=1, iterations=10)
    adult = fit_to_vertices(tracking, v, init=p, bounds=(lo, hi), rounds=1, iterations=10)
    assert (free.params.shape[:, k] - 0.2).abs().max() < 0.05
    assert (adult.params.shape[:, k] >= lo[k] - 1e-6).all() and (adult.params.shape[:, k] <= hi[k] + 1e-6).all()
    assert adult.v2v.mean() > 2 * free.v2v.mean()
    # an adult's body fits as well inside the adult range as without it
    p, v = _bodies(tracking, 4, seed=5)
    fit = fit_to_vertices(tracking, v, bounds=(lo, hi))
    assert fit.v2v.mean() < 0.008


def test_unbounded_model_has_no_fit_bounds(tmp_path):
    body = load_body_model("smpl", model_path=make_smpl_file(tmp_path / "SMPL_NEUTRAL.pkl"))
    assert body.fit_bounds("adult") is None and body.fit_bounds("any") is None
