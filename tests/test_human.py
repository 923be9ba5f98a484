import pytest
import torch

from intertrack.body import BodyParams, load_body_model
from intertrack.human.optimize import HumanOptConfig, optimize_human
from intertrack.human.prior import GaussianPosePrior
from intertrack.human.track import nicp_fit, optimize_latent
from intertrack.models import CorrAE
from intertrack.ops.knn import chamfer_distance
from intertrack.ops.mesh import sample_surface


@pytest.fixture(scope="module")
def tracking():
    return load_body_model("anny", topology="tracking")


@pytest.fixture(scope="module")
def prior(tracking):
    return GaussianPosePrior.fit(tracking, samples=2000)


def _smooth_motion(body, t=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    ab = body.random_params(2, generator=g)
    a, b = ab[0], ab[1]
    w = torch.linspace(0, 1, t)[:, None]
    p = BodyParams(
        global_orient=(1 - w) * a.global_orient + w * b.global_orient,
        body_pose=((1 - w) * a.body_pose.reshape(1, -1) + w * b.body_pose.reshape(1, -1)).reshape(t, -1, 3),
        shape=a.shape.expand(t, -1).clone(),
        transl=torch.cat([w * 0.3, torch.zeros(t, 1), torch.full((t, 1), 3.0)], 1),
        scale=torch.ones(t),
    )
    with torch.no_grad():
        v = body(p).vertices
    return p, v


def test_prior_prefers_plausible_poses(tracking, prior):
    g = torch.Generator().manual_seed(1)
    plausible = tracking.random_params(64, generator=g).body_pose
    wild = (torch.rand(64, tracking.num_pose_joints, 3, generator=g) * 2 - 1) * 2.0
    assert prior(plausible).mean() < 0.1 * prior(wild).mean()
    assert prior(plausible).shape == (64,)


def test_temporal_optimisation_recovers_perturbed_bodies(tracking, prior):
    p, v = _smooth_motion(tracking)
    pts = sample_surface(v, tracking.faces, 2048, generator=torch.Generator().manual_seed(0)).points
    g = torch.Generator().manual_seed(2)
    init = BodyParams(p.global_orient + 0.1 * torch.randn(12, 3, generator=g),
                      p.body_pose + 0.1 * torch.randn(12, tracking.num_pose_joints, 3, generator=g),
                      p.shape, p.transl + 0.05 * torch.randn(12, 3, generator=g), p.scale)  # fmt: skip
    with torch.no_grad():
        e0 = (tracking(init).vertices - v).norm(dim=-1).mean()
    out, hist = optimize_human(tracking, pts, init, HumanOptConfig(steps=60, fit_shape=False), prior=prior)
    with torch.no_grad():
        e1 = (tracking(out).vertices - v).norm(dim=-1).mean()
    assert e1 < 0.35 * e0, (e0, e1)
    assert hist["end"]["chamfer"] < hist["start"]["chamfer"]
    assert hist["end"]["acc"] < hist["start"]["acc"]
    torch.testing.assert_close(out.shape, p.shape)  # without fit_shape the shape stays the mean of the init
    with pytest.raises(ValueError, match="frames"):
        optimize_human(tracking, pts[:3], init, HumanOptConfig(steps=1), prior=prior)


def test_scale_prior_keeps_the_body_near_its_shapes_size(tracking, prior):
    """Points of a body 12% too small: the free scale follows them, the prior on log(scale)
    (``scale_weight``) holds it nearer 1; the term is the mean of log(scale)^2 and absent at 0."""
    from intertrack.human.optimize import HumanLosses

    p, v = _smooth_motion(tracking, t=6)
    centre = v.mean(1, keepdim=True)
    pts = sample_surface(centre + 0.88 * (v - centre), tracking.faces, 1024, generator=torch.Generator().manual_seed(0)).points
    free, _ = optimize_human(tracking, pts, p, HumanOptConfig(steps=60, silhouette_weight=0.0), prior=prior)
    held, hist = optimize_human(tracking, pts, p, HumanOptConfig(steps=60, silhouette_weight=0.0, scale_weight=100.0), prior=prior)
    assert free.scale.mean() < 0.93, free.scale
    assert held.scale.mean() > free.scale.mean() + 0.02, (held.scale, free.scale)
    assert "scale" in hist["end"] and "scale" not in HumanLosses(tracking, pts, HumanOptConfig())(p, 0)
    half = BodyParams(p.global_orient, p.body_pose, p.shape, p.transl, torch.full((6,), 0.5))
    terms = HumanLosses(tracking, pts, HumanOptConfig(scale_weight=1.0), prior=prior)(half, 0)
    torch.testing.assert_close(terms["scale"], torch.tensor(0.6931471805599453**2, dtype=terms["scale"].dtype))


def test_nicp_baseline_fits_without_correspondence(tracking, prior):
    _, v = _smooth_motion(tracking, t=2)
    pts = sample_surface(v, tracking.faces, 2048, generator=torch.Generator().manual_seed(0)).points
    fit = nicp_fit(tracking, pts, coarse_steps=50, fine_steps=100, headings=2, prior=prior)
    with torch.no_grad():
        cd = chamfer_distance(tracking(fit).vertices, pts)
    rest = tracking.rest_params(2)
    rest.transl = pts.mean(1) - tracking(rest).vertices.mean(1)
    with torch.no_grad():
        cd_rest = chamfer_distance(tracking(rest).vertices, pts)
    assert (cd < 0.5 * cd_rest).all(), (cd, cd_rest)


def test_latent_baseline_shapes():
    torch.manual_seed(0)
    model = CorrAE()
    pts = torch.randn(3, 1500, 3)
    out, secs = optimize_latent(model, pts, steps=3)
    assert secs > 0
    assert out.shape == (3, 1229, 3) and torch.isfinite(out).all()
    assert all(p.requires_grad for p in model.parameters())


def test_silhouette_term_pulls_the_body_onto_its_mask(tracking, prior):
    import numpy as np

    from intertrack.human.optimize import human_mask_crops
    from intertrack.ops.splat import soft_silhouette

    p, v = _smooth_motion(tracking, t=4)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    # full-frame masks of the true bodies (splatted densely); the object mask covers the lower left
    hm = (soft_silhouette(v, torch.as_tensor(K), (240, 320), radius_px=4.0) > 0.5).numpy()
    om = np.zeros_like(hm)
    om[:, 170:, :150] = True
    masks = human_mask_crops(hm & ~om, om, K, 64)
    # the points say nothing about x (a sideways-shifted copy); the masks do
    shifted = BodyParams(p.global_orient, p.body_pose, p.shape, p.transl + torch.tensor([0.15, 0, 0]), p.scale)
    with torch.no_grad():
        pts = tracking(shifted).vertices
    cfg = HumanOptConfig(steps=60, chamfer_weight=0.0, acc_weight=0.0, silhouette_weight=1e-2, silhouette_size=64,
                         silhouette_frames=2)  # fmt: skip
    out, hist = optimize_human(tracking, pts, shifted, cfg, prior=prior, masks=masks)
    assert hist["end"]["silhouette"] < 0.5 * hist["start"]["silhouette"]
    assert (out.transl[:, 0] - p.transl[:, 0]).abs().mean() < 0.5 * 0.15  # moved back towards the masks
    _, hist_off = optimize_human(tracking, pts, shifted, HumanOptConfig(steps=2, silhouette_weight=0.0), prior=prior,
                                 masks=masks)  # fmt: skip
    assert "silhouette" not in hist_off["end"]  # weight 0: no term, masks or not
    with pytest.raises(ValueError, match="silhouette_size"):
        optimize_human(tracking, pts, shifted, HumanOptConfig(steps=1), prior=prior, masks=masks)  # 112 px vs 64
    with pytest.raises(ValueError, match="frames"):
        from intertrack.human.optimize import HumanLosses

        HumanLosses(tracking, pts[:3], cfg, prior=prior, masks=masks)



def test_the_optimisation_stops_when_its_loss_flattens(tracking, prior):
    p, v = _smooth_motion(tracking, t=6)
    pts = sample_surface(v, tracking.faces, 1024, generator=torch.Generator().manual_seed(0)).points
    # from the GT bodies there is little to gain: the loop stops at a window's end, long before 400
    _, hist = optimize_human(tracking, pts, p, HumanOptConfig(steps=400, stop_tol=1e-2, stop_window=10,
                                                              silhouette_weight=0.0), prior=prior)  # fmt: skip
    assert hist["steps"] <= 100 and hist["steps"] % 10 == 0, hist["steps"]
    _, hist = optimize_human(tracking, pts, p, HumanOptConfig(steps=30, stop_tol=0.0, stop_window=10, silhouette_weight=0.0),
                             prior=prior)  # fmt: skip
    assert hist["steps"] == 30  # stop_tol 0: every step


def test_a_free_shape_grows_the_body_to_a_taller_persons_points(tracking, prior):
    """Points of a taller person (height phenotype 0.5 -> 0.75), the bodies started at the right
    poses with the shorter shape and the scale held near 1: with ``fit_shape`` the one shared shape
    moves to the taller one (and stays inside its bounds), without it the shape stays."""
    from intertrack.human.optimize import adam_body_fit

    p, _ = _smooth_motion(tracking, t=6)
    p.shape = tracking.mean_shape(6)
    tall = BodyParams(p.global_orient, p.body_pose, p.shape.clone(), p.transl, p.scale)
    k = tracking.shape_names.index("height")
    tall.shape[:, k] = 0.75
    with torch.no_grad():
        v = tracking(tall).vertices
    pts = sample_surface(v, tracking.faces, 2048, generator=torch.Generator().manual_seed(0)).points
    h = {n: float(tracking.standing_height(x.shape[:1])) for n, x in (("short", p), ("tall", tall))}
    lo, hi = tracking.fit_bounds("adult")
    cfg = HumanOptConfig(steps=80, silhouette_weight=0.0, scale_weight=100.0, stop_tol=0.0, fit_shape=False)
    fixed, _ = optimize_human(tracking, pts, p, cfg, prior=prior, shape_bounds=(lo, hi))
    free, hist = optimize_human(tracking, pts, p, HumanOptConfig(**{**cfg.__dict__, "fit_shape": True}), prior=prior,
                                shape_bounds=(lo, hi))  # fmt: skip
    torch.testing.assert_close(fixed.shape, p.shape)
    assert torch.equal(free.shape, free.shape[:1].expand_as(free.shape))  # one shape for every frame
    assert ((free.shape[0] >= lo - 1e-6) & (free.shape[0] <= hi + 1e-6)).all()
    h_free = float(tracking.standing_height(free.shape[:1]) * free.scale.mean())
    h_fixed = float(tracking.standing_height(fixed.shape[:1]) * fixed.scale.mean())
    assert abs(h_free - h["tall"]) < 0.4 * abs(h_fixed - h["tall"]), (h, h_free, h_fixed)
    assert hist["shape_change"] > 0.05
    with torch.no_grad():
        e_free = (tracking(free).vertices - v).norm(dim=-1).mean()
        e_fixed = (tracking(fixed).vertices - v).norm(dim=-1).mean()
    assert e_free < 0.7 * e_fixed, (e_free, e_fixed)
    with pytest.raises(ValueError, match="frozen"):
        adam_body_fit(tracking, p, p.shape, lambda q, s: q.transl.sum(), steps=1, lr=0.01, frozen=2, free_shape=True)


def test_the_free_shape_map_stays_in_its_box_and_passes_gradients():
    from intertrack.human.optimize import _ShapeMap

    lo, hi = torch.tensor([0.0, 0.2]), torch.tensor([1.0, 0.6])
    m = _ShapeMap(torch.tensor([0.5, 0.3]), (lo, hi), 4)
    torch.testing.assert_close(m()[0], torch.tensor([0.5, 0.3]))
    assert m().shape == (4, 2) and m().stride(0) == 0
    m.u.data += torch.tensor([50.0, -50.0])  # far outside: the map saturates at the box's faces
    torch.testing.assert_close(m()[0], torch.tensor([1.0, 0.2]))
    m = _ShapeMap(torch.tensor([0.9, 0.6]), (lo, hi), 3)  # a start on a face is moved just inside
    start = m().detach()[0]
    assert float(start[0]) == pytest.approx(0.9) and 0.6 - 1e-3 < float(start[1]) < 0.6
    m()[:, 0].sum().backward()
    s = torch.sigmoid(m.u.detach()[0, 0])
    torch.testing.assert_close(m.u.grad[0, 0], 3 * (hi[0] - lo[0]) * s * (1 - s))  # 3 frames, one shared row
    free = _ShapeMap(torch.tensor([3.0, -2.0]), None, 2)  # unbounded (SMPL's betas): the identity
    torch.testing.assert_close(free()[1], torch.tensor([3.0, -2.0]))
