"""The body from image landmarks: the MediaPipe-to-body map, the robust reprojection term, the
trimmed Chamfer, the initialisation from landmarks and its fallback, and a body whose cloud faces
the wrong way while the landmarks face right."""

import numpy as np
import pytest
import torch

from intertrack.body import BodyParams, load_body_model
from intertrack.body.joints import JOINT_NAMES
from intertrack.body.landmarks import MEDIAPIPE_NAMES, landmark_map
from intertrack.human.heading import body_forward, heading_angles
from intertrack.human.landmarks import (
    LandmarkEvidence,
    gmof,
    init_from_landmarks,
    landmark_evidence,
    project,
    reprojection_loss,
)
from intertrack.human.optimize import HumanOptConfig, LandmarkTerms
from intertrack.human.prior import GaussianPosePrior
from intertrack.human.track import refine_fit
from intertrack.ops.knn import CachedChamfer, chamfer_from_indices, nearest_indices
from intertrack.ops.mesh import sample_surface

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


@pytest.fixture(scope="module")
def tracking():
    return load_body_model("anny", topology="tracking")


def _bodies(body, t, seed=0, yaw=0.0):
    """Random upright bodies 3 m in front of the camera facing it (turned by ``yaw`` about the camera's y)."""
    g = torch.Generator().manual_seed(seed)
    p = body.random_params(t, generator=g, random_shape=False)
    # canonical Y up / +Z front -> camera (y down, z forward): facing the camera is a turn of pi about x
    R = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=torch.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    Ry = torch.tensor([[c, 0, s], [0, 1.0, 0], [-s, 0, c]], dtype=torch.float64)
    from intertrack.ops.rotations import matrix_to_axis_angle

    go = matrix_to_axis_angle((Ry @ R).expand(t, 3, 3)).to(p.global_orient.dtype)
    pose = p.body_pose * 0.3
    return BodyParams(go, pose, p.shape, torch.tensor([0.0, 0.2, 3.0]).expand(t, 3).clone().to(go.dtype), torch.ones(t, dtype=go.dtype))


def _evidence(body, lmap, p, found=None):
    """Exact landmarks of bodies ``p``: the mapped points projected, visibility 1; world landmarks
    about the hip centre in camera axes (R_world_to_cam = identity)."""
    with torch.no_grad():
        out = body(p)
        pts = lmap.body_points(out.vertices, out.joints).double().numpy()
    t = len(pts)
    uv = pts @ K.T
    uv = uv[..., :2] / uv[..., 2:]
    hips = [lmap.names.index("left_hip"), lmap.names.index("right_hip")]
    found = np.ones(t, bool) if found is None else found
    conf = np.where(found[:, None], 1.0, 0.0) * np.ones(uv.shape[:2])
    world = pts - pts[:, hips].mean(1, keepdims=True)
    size = np.array([np.linalg.norm(np.ptp(u, axis=0)) for u in uv])
    return LandmarkEvidence(uv, conf, world, size, found.copy(), np.full((t, 3), np.nan))


def test_the_map_covers_mediapipes_body_and_agrees_across_topologies(tracking):
    full = load_body_model("anny")
    mt, mf = landmark_map(tracking), landmark_map(full)
    assert mt.names == mf.names and len(mt) == 23
    np.testing.assert_allclose(mt.weights.sum(1).numpy(), 1.0, atol=1e-6)
    assert (mt.mediapipe.sum(1) - 1).abs().max() < 1e-9
    g = torch.Generator().manual_seed(3)
    p = full.random_params(4, generator=g)
    with torch.no_grad():
        of, ot = full(p), tracking(p)
        a, b = mf.body_points(of.vertices, of.joints), mt.body_points(ot.vertices, ot.joints)
    assert (a - b).norm(dim=-1).max() < 0.03  # the tracking mesh's keypoints are the full mesh's
    # each named point sits near the shared joint of the same name (surface keypoints, a few cm off)
    for name in ("left_shoulder", "right_elbow", "left_wrist", "right_knee", "left_ankle", "nose"):
        d = (a[:, mf.names.index(name)] - of.joints[:, JOINT_NAMES.index(name)]).norm(dim=-1)
        assert d.max() < 0.09, name
    # left is the person's left: the left shoulder is on the body's +X side at rest
    rest = full(full.rest_params(1))
    pts = mf.body_points(rest.vertices, rest.joints)[0]
    assert pts[mf.names.index("left_shoulder"), 0] > 0.1 > -0.1 > pts[mf.names.index("right_shoulder"), 0]


def test_observe_averages_the_hand_landmarks_and_takes_the_lowest_visibility(tracking):
    lmap = landmark_map(tracking)
    lm = np.zeros((2, 33, 4))
    lm[..., 3] = 0.9
    lm[:, MEDIAPIPE_NAMES.index("left_pinky")] = [10, 20, 0, 0.3]
    lm[:, MEDIAPIPE_NAMES.index("left_index")] = [30, 40, 0, 0.8]
    obs = lmap.observe(lm)
    row = obs[:, lmap.names.index("left_hand")]
    np.testing.assert_allclose(row, [[20, 30, 0, 0.3]] * 2)


def test_landmarks_outside_the_person_mask_do_not_count(tracking):
    """A landmark MediaPipe puts where the mask shows no person (a joint the object hides) gets no
    confidence; the frame stays reliable (its torso orients the body)."""
    lmap = landmark_map(tracking)
    t = 2
    image = np.zeros((t, 33, 4))
    image[..., 3] = 0.9
    rng = np.random.default_rng(0)
    image[..., :2] = rng.uniform(40, 60, size=(t, 33, 2))  # all inside the mask below
    image[1, MEDIAPIPE_NAMES.index("left_knee"), :2] = [90, 90]  # on the table
    world = np.concatenate([rng.normal(size=(t, 33, 3)) * 0.3, np.full((t, 33, 1), 0.9)], -1)
    lm = {"image": image, "world": world, "found": np.ones(t, bool), "R_world_to_cam": np.broadcast_to(np.eye(3), (t, 3, 3)),
          "t_hips_cam": np.zeros((t, 3))}  # fmt: skip
    masks = np.zeros((t, 100, 100), bool)
    masks[:, 30:70, 30:70] = True
    plain, gated = landmark_evidence(lm, lmap), landmark_evidence(lm, lmap, human_masks=masks)
    knee = lmap.names.index("left_knee")
    assert plain.conf[1, knee] > 0 and gated.conf[1, knee] == 0 and gated.conf[0, knee] > 0
    np.testing.assert_array_equal(np.delete(gated.conf[1], knee), np.delete(plain.conf[1], knee))
    assert gated.reliable.all()
    with pytest.raises(ValueError, match="person masks"):
        landmark_evidence(lm, lmap, human_masks=masks[:1])


def _reprojection_naive(points, K, uv, conf, size, sigma, pairs=()):
    def rho(t, j, k):  # body point j against landmark k
        x, y, z = points[t, j]
        u = K[0, 0] * x / z + K[0, 2]
        v = K[1, 1] * y / z + K[1, 2]
        r = torch.sqrt((u - uv[t, k, 0]) ** 2 + (v - uv[t, k, 1]) ** 2) / size[t]
        return conf[t, k] * sigma**2 * r**2 / (sigma**2 + r**2)

    paired = {j for p in pairs for j in p}
    per = []
    for t in range(points.shape[0]):
        num = sum(rho(t, j, j) for j in range(points.shape[1]) if j not in paired)
        for a, b in pairs:
            num = num + min(rho(t, a, a) + rho(t, b, b), rho(t, a, b) + rho(t, b, a))
        den = conf[t].sum()
        if den > 0:
            per.append(num / den)
    return torch.stack(per).mean()


def test_reprojection_term_matches_a_naive_loop_with_gradients():
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(3, 5, 3, generator=g, dtype=torch.float64) - 0.5) + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    uv = torch.rand(3, 5, 2, generator=g, dtype=torch.float64) * 400 + 100
    conf = torch.rand(3, 5, generator=g, dtype=torch.float64)
    conf[1] = 0  # a frame without landmarks does not count
    size = torch.tensor([200.0, 150.0, 300.0], dtype=torch.float64)
    Kt = torch.as_tensor(K)
    got = reprojection_loss(pts, Kt, uv, conf, size, 0.1)
    want = _reprojection_naive(pts, Kt, uv, conf, size, 0.1)
    torch.testing.assert_close(got, want)
    assert torch.autograd.gradcheck(lambda x: reprojection_loss(x, Kt, uv, conf, size, 0.1), (pts.clone().requires_grad_(),))
    # a limb pair whose landmarks are swapped costs what the right assignment costs
    pairs = torch.tensor([[1, 2], [3, 4]])
    got_p = reprojection_loss(pts, Kt, uv, conf, size, 0.1, pairs)
    torch.testing.assert_close(got_p, _reprojection_naive(pts, Kt, uv, conf, size, 0.1, [(1, 2), (3, 4)]))
    assert got_p <= got + 1e-12
    exact = project(pts, Kt)
    swapped = exact.clone()
    swapped[:, [1, 2]] = exact[:, [2, 1]]
    assert reprojection_loss(pts, Kt, swapped, conf, size, 0.1, pairs) < 1e-12 < reprojection_loss(pts, Kt, swapped, conf, size, 0.1)
    # bounded: a wild outlier costs at most sigma^2
    far = uv.clone()
    far[0, 0] += 1e6
    assert reprojection_loss(pts, Kt, far, conf, size, 0.1) - got < 0.1**2
    assert float(gmof(torch.tensor(0.0), 0.1)) == 0.0


def test_trimmed_chamfer_matches_a_naive_sort_with_gradients():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 40, 3, generator=g, dtype=torch.float64)
    y = torch.rand(2, 50, 3, generator=g, dtype=torch.float64)
    y[:, :5] += 10.0  # outliers: the trim drops them
    ixy, iyx = nearest_indices(x, y), nearest_indices(y, x)
    got = chamfer_from_indices(x, y, ixy, iyx, trim=0.2)
    want = []
    for b in range(2):
        dxy = torch.cdist(x[b], y[b]).min(1).values.sort().values[:32].mean()
        dyx = torch.cdist(y[b], x[b]).min(1).values.sort().values[:40].mean()
        want.append(dxy + dyx)
    torch.testing.assert_close(got, torch.stack(want))
    assert got.max() < 1.0 < chamfer_from_indices(x, y, ixy, iyx).min()  # the plain Chamfer sees the outliers
    xg = x.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a: chamfer_from_indices(a, y, ixy, iyx, trim=0.2), (xg,))
    with pytest.raises(ValueError, match="trim"):
        CachedChamfer(y, trim=1.5)(x)


def test_init_from_landmarks_recovers_pose_and_keeps_undetected_frames(tracking):
    lmap = landmark_map(tracking)
    gt = _bodies(tracking, 4, seed=2)
    ev = _evidence(tracking, lmap, gt, found=np.array([True, True, False, True]))
    fallback = _bodies(tracking, 4, seed=9, yaw=np.pi)  # facing away, another pose
    with torch.no_grad():
        depth = tracking(gt).vertices.double().mean(1)[:, 2].numpy()
    prior = GaussianPosePrior.fit(tracking)
    p, logd = init_from_landmarks(tracking, lmap, ev, K, gt.shape[0], depth, fallback, prior)
    assert logd["landmark_frames"] == 3
    for k in ("global_orient", "body_pose", "transl"):  # the undetected frame is the fallback's
        torch.testing.assert_close(getattr(p, k)[2], getattr(fallback, k)[2].to(getattr(p, k).dtype))
    with torch.no_grad():
        j, jg = tracking(p).joints.double(), tracking(gt).joints.double()
    err = (j - jg).norm(dim=-1).mean(-1)
    assert err[[0, 1, 3]].max() < 0.06 < err[2]  # detected frames near the GT; the fallback far from it
    assert logd["init_reprojection_px"] < 5


def test_a_cloud_facing_the_wrong_way_ends_facing_the_landmarks(tracking):
    """The cloud is a body turned 180 degrees (as HDM's clouds can be); the landmarks are the GT's.
    Started from a fit to the cloud, the body ends facing the landmarks' way with them, and stays
    turned without them."""
    t = 4
    gt = _bodies(tracking, t, seed=4)
    wrong = _bodies(tracking, t, seed=4, yaw=np.pi)
    with torch.no_grad():
        cloud = sample_surface(tracking(wrong).vertices, tracking.faces, 1500, generator=torch.Generator().manual_seed(0)).points
    lmap = landmark_map(tracking)
    ev = _evidence(tracking, lmap, gt)
    terms = LandmarkTerms(lmap, ev, K, 0.1, tracking.dtype)
    cfg = HumanOptConfig(steps=40, num_points=800, silhouette_weight=0.0, reprojection_weight=1e4, chamfer_trim=0.2)

    def heading_error(p):
        with torch.no_grad():
            f, up = body_forward(tracking(p).joints.double())
            fg, _ = body_forward(tracking(gt).joints.double())
        return np.degrees(np.abs(heading_angles(f.numpy(), up.numpy(), fg.numpy())))

    with_lm = refine_fit(tracking, cloud.float(), wrong, opt=cfg, landmarks=terms)
    without = refine_fit(tracking, cloud.float(), wrong, opt=cfg)
    assert heading_error(with_lm.params).max() < 20
    assert heading_error(without.params).min() > 150
    assert with_lm.log["landmarks"]["init_from_landmarks_frames"] == t
