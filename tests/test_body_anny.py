import pytest
import torch

from intertrack.body import JOINT_NAMES, load_body_model
from intertrack.body.poses import RANGES


@pytest.fixture(scope="module")
def full():
    return load_body_model("anny")


@pytest.fixture(scope="module")
def tracking():
    return load_body_model("anny", topology="tracking")


def J(name):
    return JOINT_NAMES.index(name)


def test_topologies(full, tracking):
    assert full.num_vertices == 13718 and tracking.num_vertices == 1229
    assert full.faces.shape[1] == 3 and int(full.faces.max()) == 13717
    assert int(tracking.faces.max()) == 1228
    assert full.joint_names == tracking.joint_names == JOINT_NAMES and len(JOINT_NAMES) == 25
    assert full.pose_joint_names == tracking.pose_joint_names


def test_canonical_frame_at_rest(full):
    out = full(full.rest_params(1))
    v, j = out.vertices[0], out.joints[0]
    assert out.vertices.shape == (1, 13718, 3) and out.joints.shape == (1, 25, 3)
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.5 < height < 1.9  # metres, Y up
    assert j[J("head"), 1] > j[J("neck"), 1] > j[J("pelvis"), 1] > j[J("left_knee"), 1] > j[J("left_ankle"), 1]
    assert j[J("left_hip"), 0] > 0 > j[J("right_hip"), 0]  # +X is the body's left
    assert j[J("nose"), 2] > j[J("head"), 2] + 0.05  # +Z is the front
    assert j[J("left_foot"), 2] > j[J("left_ankle"), 2]  # toes point forward


def test_transl_scale_semantics(full):
    p = full.rest_params(1)
    base = full(p).vertices
    p.scale = torch.tensor([1.5])
    p.transl = torch.tensor([[0.1, -0.2, 3.0]])
    torch.testing.assert_close(full(p).vertices, 1.5 * base + p.transl[:, None], atol=1e-5, rtol=0)


def test_global_orient_rotates_about_root(tracking):
    p = tracking.rest_params(1)
    base = tracking(p)
    p.global_orient = torch.tensor([[0.0, torch.pi / 2, 0.0]])
    rot = tracking(p)
    R = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    torch.testing.assert_close(rot.vertices, base.vertices @ R.T, atol=1e-5, rtol=0)


def test_pose_axes_follow_the_shared_convention(tracking):
    # flexing the left knee by +x (shared convention) swings the shin backwards (-Z)
    p = tracking.rest_params(1)
    i = tracking.pose_joint_names.index("lowerleg01.L")
    p.body_pose[0, i] = torch.tensor([1.2, 0.0, 0.0])
    j0, j1 = tracking(tracking.rest_params(1)).joints[0], tracking(p).joints[0]
    assert j1[J("left_ankle"), 2] < j0[J("left_ankle"), 2] - 0.2
    torch.testing.assert_close(j1[J("right_ankle")], j0[J("right_ankle")])


def test_gradients_flow_to_all_params(tracking):
    p = tracking.random_params(2, generator=torch.Generator().manual_seed(0))
    for t in (p.global_orient, p.body_pose, p.shape, p.transl, p.scale):
        t.requires_grad_(True)
    out = tracking(p)
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for t in (p.global_orient, p.body_pose, p.shape, p.transl, p.scale):
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_random_params_are_seeded_and_plausible(tracking):
    a = tracking.random_params(64, generator=torch.Generator().manual_seed(5), orientation="identity")
    b = tracking.random_params(64, generator=torch.Generator().manual_seed(5), orientation="identity")
    torch.testing.assert_close(a.body_pose, b.body_pose)
    torch.testing.assert_close(a.shape, b.shape)
    assert not torch.allclose(a.body_pose[0], a.body_pose[1])
    assert ((a.shape >= 0) & (a.shape <= 1)).all()
    out = tracking(a)
    j = out.joints
    # upright bodies, heads above hips above ankles, adult sizes
    assert (j[:, J("head"), 1] > j[:, J("pelvis"), 1]).all()
    assert (j[:, J("pelvis"), 1] > j[:, J("left_ankle"), 1]).float().mean() > 0.95
    height = out.vertices[..., 1].amax(1) - out.vertices[..., 1].amin(1)
    assert (height > 1.0).all() and (height < 2.2).all()
    # joint angles stay within the ranges of motion: the knee never bends forwards
    rest = tracking(tracking.rest_params(1)).joints[0]
    thigh = j[:, J("left_knee")] - j[:, J("left_hip")]
    shin = j[:, J("left_ankle")] - j[:, J("left_knee")]
    cosang = (thigh * shin).sum(-1) / thigh.norm(dim=-1) / shin.norm(dim=-1)
    knee_angle = torch.rad2deg(torch.arccos(cosang.clamp(-1, 1)))
    rest_angle = torch.rad2deg(torch.arccos(torch.nn.functional.cosine_similarity(
        rest[J("left_knee")] - rest[J("left_hip")], rest[J("left_ankle")] - rest[J("left_knee")], dim=0)))
    assert knee_angle.max() < abs(RANGES["left_knee"].flex.lo) + rest_angle + 1


def test_random_params_orientation_modes(tracking):
    g = torch.Generator().manual_seed(0)
    up = tracking.random_params(16, generator=g)
    j = tracking(up).joints
    assert (j[:, J("head"), 1] > j[:, J("pelvis"), 1]).all()  # upright: random heading only
    anyo = tracking.random_params(256, generator=g, orientation="any")
    dirs = tracking(anyo).joints[:, J("head")] - tracking(anyo).joints[:, J("pelvis")]
    assert (dirs[:, 1] < 0).float().mean() > 0.3  # many upside down
    with pytest.raises(ValueError, match="orientation"):
        tracking.random_params(1, orientation="sideways")


def test_topology_map_full_to_tracking(full, tracking):
    tmap = full.topology_map("tracking")
    p = full.random_params(3, generator=torch.Generator().manual_seed(2))
    mapped = tmap(full(p).vertices)
    direct = tracking(p).vertices
    assert mapped.shape == direct.shape
    err = (mapped - direct).norm(dim=-1)
    assert err.mean() < 0.01 and err.max() < 0.05  # metres


def test_errors(full):
    with pytest.raises(ValueError, match="topology"):
        load_body_model("anny", topology="lowpoly")
    with pytest.raises(ValueError, match="unknown body model"):
        load_body_model("mano")
    p = full.rest_params(1)
    p.shape = torch.zeros(1, 3)
    with pytest.raises(ValueError, match="shape"):
        full(p)


def test_one_shape_for_every_frame_matches_per_frame_bodies(tracking):
    # a sequence's shape repeated over its frames takes Anny's one-rest-model path; each frame must
    # equal that frame posed alone (batch 1, the model's own path), and per-frame shape gradients
    # must stay per frame
    g = torch.Generator().manual_seed(7)
    p = tracking.random_params(6, generator=g, orientation="any")
    p.shape = p.shape[:1].expand(6, -1).clone()
    with torch.no_grad():
        batch = tracking(p).vertices
        alone = torch.cat([tracking(p[i : i + 1]).vertices for i in range(6)])
    torch.testing.assert_close(batch, alone, atol=1e-5, rtol=0)
    tracking.share_rest_model = False  # the generator's setting: one rest model per frame, the same bodies
    try:
        with torch.no_grad():
            torch.testing.assert_close(tracking(p).vertices, batch, atol=1e-5, rtol=0)
    finally:
        tracking.share_rest_model = True
    q = p[0:6]
    q.shape = q.shape.clone().requires_grad_(True)
    tracking(q).vertices[2].sum().backward()
    rows = (q.shape.grad.abs().sum(1) > 0).nonzero().flatten().tolist()
    assert rows == [2]


def test_an_expanded_shape_with_a_gradient_takes_the_one_rest_model_path(tracking):
    # the human optimisation's free shape: one row expanded over the frames, with a gradient; the
    # bodies and the row's gradient equal the per-frame path's (one rest model per frame)
    g = torch.Generator().manual_seed(3)
    p = tracking.random_params(4, generator=g, orientation="any")
    results = []
    for share in (True, False):
        tracking.share_rest_model = share
        try:
            row = p.shape[:1].clone().requires_grad_(True)
            q = p[0:4]
            q.shape = row.expand(4, -1)
            v = tracking(q).vertices
            (v * torch.linspace(0, 1, v.numel()).reshape(v.shape)).sum().backward()
            results.append((v.detach(), row.grad.clone()))
        finally:
            tracking.share_rest_model = True
    torch.testing.assert_close(results[0][0], results[1][0], atol=1e-5, rtol=0)
    torch.testing.assert_close(results[0][1], results[1][1], atol=1e-3, rtol=1e-3)
