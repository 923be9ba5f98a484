"""Object optimisation, contacts, joint refinement and template mode on small known scenes."""

import dataclasses

import numpy as np
import pytest
import torch

from intertrack.joint.contacts import find_contacts
from intertrack.object.optimize import (
    ObjectOptConfig,
    carry_points,
    crop_masks,
    optimize_object,
    remove_outliers,
)
from intertrack.object.stage import load_template
from intertrack.ops.mesh import sample_surface
from intertrack.ops.rotations import axis_angle_to_matrix, geodesic_distance

FAST = ObjectOptConfig(steps=150, num_points=400, target_points=400, lr=5e-3, search_every=2)


def _box(n=4000, seed=0, size=(0.4, 0.3, 0.2)):
    import trimesh

    m = trimesh.creation.box(extents=size)
    v, f = torch.as_tensor(m.vertices), torch.as_tensor(m.faces)
    return sample_surface(v[None], f, n, generator=torch.Generator().manual_seed(seed)).points[0].numpy(), m


def _scene(t=12, noise=0.003, seed=0):
    """A box turning about Y by 60 degrees while moving right, 2.5 m in front of the camera."""
    rng = np.random.default_rng(seed)
    can, mesh = _box(seed=seed)
    ang = np.linspace(0, np.pi / 3, t)
    R = axis_angle_to_matrix(torch.as_tensor(np.stack([0.2 * np.ones(t), ang, np.zeros(t)], 1))).numpy()
    tr = np.stack([np.linspace(-0.2, 0.2, t), np.full(t, 0.3), np.full(t, 2.5)], 1)
    pts = np.einsum("tij,nj->tni", R, can) + tr[:, None] + rng.normal(scale=noise, size=(t, len(can), 3))
    human = tr[:, None] + np.array([0.0, -0.6, 0.1]) + rng.normal(scale=0.15, size=(t, 1000, 3))
    return can, mesh, R, tr, pts, human


def _perturbed(R, deg=12, seed=1):
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(len(R), 3, generator=g, dtype=torch.float64)
    aa = aa / aa.norm(dim=1, keepdim=True) * np.deg2rad(deg)
    return (axis_angle_to_matrix(aa) @ torch.as_tensor(R)).numpy()


def _deg(Ra, Rb):
    return torch.rad2deg(geodesic_distance(torch.as_tensor(Ra), torch.as_tensor(Rb))).numpy()


def test_object_optimisation_recovers_a_known_transform_sequence():
    _, _, R, _, pts, human = _scene()
    R0 = _perturbed(R, 12)
    res = optimize_object(pts, human, R0, np.ones(len(R)), None, FAST)
    # the rotations improve on the noisy initialisation (the 12 degree errors are not smooth)
    assert _deg(res.R, R).mean() < 0.6 * _deg(R0, R).mean()
    # the tracked points lie on the observed surface (metres)
    live = res.points_cam()
    d = np.linalg.norm(live[:, :, None] - pts[:, None, ::8], axis=-1).min(-1)
    assert np.median(d) < 0.02
    assert res.R.shape == (12, 3, 3) and res.t.shape == (12, 3) and res.scale.shape == (12,)
    assert np.allclose(res.scale, 1.0, atol=0.05)


def test_carry_points_matches_a_brute_force_reference():
    rng = np.random.default_rng(0)
    before = rng.normal(size=(30, 3))
    after = before + rng.normal(scale=0.1, size=(30, 3))
    pts = np.concatenate([rng.normal(size=(50, 3)), before[:5]])
    got = carry_points(pts, before, after, k=4)
    for p, g in zip(pts, got, strict=True):
        d = np.linalg.norm(before - p, axis=1)
        j = np.argsort(d)[:4]
        if d[j[0]] < 1e-9:  # on a before point: moves exactly as it did
            want = p + (after - before)[j[0]]
        else:
            w = 1 / d[j]
            want = p + (w[:, None] * (after - before)[j]).sum(0) / w.sum()
        assert np.allclose(g, want, atol=1e-9)
    # a rigid shift carries everything by the shift
    shift = np.array([0.1, -0.2, 0.3])
    assert np.allclose(carry_points(pts, before, before + shift), pts + shift)


def test_dense_output_keeps_the_observed_surface():
    _, _, R, _, pts, human = _scene()
    sparse = optimize_object(pts, human, R, np.ones(len(R)), None, dataclasses.replace(FAST, output_points=0))
    dense = optimize_object(pts, human, R, np.ones(len(R)), None, dataclasses.replace(FAST, output_points=3000))
    assert len(sparse.canonical) <= FAST.num_points and 2900 <= len(dense.canonical) <= 3000  # outliers removed
    assert np.allclose(sparse.R, dense.R) and np.allclose(sparse.t, dense.t)  # same optimisation
    d = np.linalg.norm(dense.points_cam()[:, :, None] - pts[:, None, ::8], axis=-1).min(-1)
    assert np.median(d) < 0.02


def test_hidden_frames_get_a_smooth_pose():
    _, _, R, _, pts, human = _scene(t=16)
    vis = np.ones(16)
    vis[6:10] = 0.0  # fully hidden: their points are garbage near the origin
    pts = pts.copy()
    pts[6:10] = np.random.default_rng(0).normal(scale=0.05, size=pts[6:10].shape)
    res = optimize_object(pts, human, R, vis, None, FAST)
    # no jump to the origin: the hidden frames' translations follow the motion
    centre = res.points_cam().mean(1)
    assert np.abs(centre[6:10, 2] - 2.5).max() < 0.1
    assert np.linalg.norm(np.diff(centre, 2, axis=0), axis=1).max() < 0.05


def test_template_mode_keeps_the_shape_and_fits_the_transforms():
    can, _, R, tr, pts, human = _scene()
    tmpl = can[::10].copy()
    res = optimize_object(pts, human, _perturbed(R, 8), np.ones(len(R)), None, FAST, template=tmpl)
    np.testing.assert_allclose(res.canonical, tmpl, atol=1e-6)
    assert _deg(res.R, R).mean() < 5.0
    np.testing.assert_allclose(res.t, tr, atol=0.03)


def test_silhouette_term_pulls_towards_the_mask():
    """With masks only of a shifted object, the silhouette term moves the points towards it."""
    can, _, R, tr, pts, human = _scene(t=4, noise=0.0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    shifted = pts + np.array([0.03, 0.0, 0.0])
    uvw = shifted @ K.T
    uv = uvw[..., :2] / uvw[..., 2:]
    obj = np.zeros((4, 240, 320), bool)
    for i in range(4):
        u, v = np.rint(uv[i]).astype(int).T
        ok = (u >= 0) & (u < 320) & (v >= 0) & (v < 240)
        obj[i, v[ok], u[ok]] = True
    from scipy.ndimage import binary_closing

    obj = np.stack([binary_closing(o, iterations=2) for o in obj])
    masks = crop_masks(obj, np.zeros_like(obj), K, 64)
    cfg = ObjectOptConfig(steps=60, num_points=400, target_points=400, lr=3e-3, chamfer_weight=0.0, silhouette_weight=1e-1,
                          edge_weight=0.0, render_size=64, splat_radius=2.0)  # fmt: skip
    res = optimize_object(pts, human, R, np.ones(4), masks, cfg, template=can[::10] - 0)
    dx = res.t[:, 0] - tr[:, 0]
    assert dx.mean() > 0.01  # moved most of the 3 cm towards the mask


def test_remove_outliers_drops_far_points():
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.normal(scale=0.05, size=(500, 3)), [[1.0, 1.0, 1.0], [-1.0, 0.5, 0.2]]])
    q = remove_outliers(p, k=20)
    assert len(q) <= 500 and np.abs(q).max() < 0.5


def test_contacts_transfer_to_body_vertices_and_object_points():
    rng = np.random.default_rng(0)
    obj_live = rng.uniform(-0.2, 0.2, size=(1, 300, 3)) + np.array([0, 0, 2.0])
    body = rng.uniform(-0.2, 0.2, size=(1, 200, 3)) + np.array([0.0, -0.8, 2.0])
    # the hand: body vertices 0..9 touch object point 0
    body[0, :10] = obj_live[0, 0] + rng.normal(scale=0.002, size=(10, 3))
    human_pts = body + rng.normal(scale=0.001, size=body.shape)
    object_pts = obj_live + rng.normal(scale=0.001, size=obj_live.shape)
    c = find_contacts(human_pts, object_pts, body, obj_live, threshold=0.01, min_pairs=5)
    assert len(c.frame) >= 5 and set(c.human_vertex) <= set(range(10)) and set(c.object_point) == {0}
    # too few pairs: none
    c2 = find_contacts(human_pts, object_pts, body, obj_live, threshold=0.01, min_pairs=50)
    assert len(c2.frame) == 0
    with pytest.raises(ValueError, match="object_live"):
        find_contacts(human_pts, object_pts, body, obj_live[0])


def test_joint_refinement_closes_contact_gaps():
    from intertrack.body import load_body_model
    from intertrack.human.optimize import HumanOptConfig
    from intertrack.joint.contacts import Contacts
    from intertrack.joint.optimize import JointOptConfig, optimize_joint
    from intertrack.object.optimize import ObjectTrack

    body = load_body_model("anny", topology="tracking")
    t = 4
    p = body.random_params(1, generator=torch.Generator().manual_seed(0))
    params = type(p)(p.global_orient.expand(t, -1).clone(), p.body_pose.expand(t, -1, -1).clone(), p.shape.expand(t, -1).clone(),
                     torch.tensor([[0.0, 0.0, 3.0]]).expand(t, -1).clone(), torch.ones(t))  # fmt: skip
    with torch.no_grad():
        verts = body(params).vertices.numpy()
    hand = 500
    can, _ = _box(n=600)
    target = verts[:, hand] + np.array([0.25, 0.0, 0.0])  # object point 0 sits 25 cm to the side of the vertex
    track = ObjectTrack(can.astype(np.float32), np.tile(np.eye(3, dtype=np.float32), (t, 1, 1)),
                        (target - can[0]).astype(np.float32), np.ones(t, np.float32), 0, {})  # fmt: skip
    contacts = Contacts(np.arange(t), np.full(t, hand), np.zeros(t, dtype=np.int64), np.zeros(t))
    hp = verts[:, ::2]
    op = track.points_cam()
    res = optimize_joint(body, params, hp, op, track, np.ones(t), None, contacts,
                         JointOptConfig(steps=40, lr_human=1e-2, lr_object=1e-2, contact_weight=1e3),
                         human_cfg=HumanOptConfig(num_points=300))  # fmt: skip
    after = np.linalg.norm(res.object.points_cam()[:, 0] - res.vertices[:, hand], axis=-1)
    assert after.mean() < 0.2  # the 25 cm gap shrank
    np.testing.assert_allclose(res.object.t, track.t)  # translations stay frozen


def test_template_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_template(tmp_path / "missing.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match=r"bad\.obj"):
        load_template(bad)
    _, mesh = _box()
    big = tmp_path / "mm.ply"
    mesh.apply_scale(1000.0)
    mesh.export(big)
    with pytest.raises(ValueError, match="metres"):
        load_template(big)


def test_pose_place_matches_live():
    from intertrack.object.optimize import ObjectPose
    from intertrack.ops.rotations import random_rotations

    g = torch.Generator().manual_seed(0)
    shape = torch.randn(20, 3, generator=g)
    pose = ObjectPose(shape, 0.1 * torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g),
                      0.1 * torch.randn(5, generator=g), random_rotations(5, generator=g).float(), recentre=False)  # fmt: skip
    frames, idx = torch.tensor([0, 3, 3, 4]), torch.tensor([1, 7, 19, 0])
    torch.testing.assert_close(pose.place(frames, shape[idx]), pose.live()[0][frames, idx])


def test_fuse_canonical_support_matches_a_brute_force_count():
    from intertrack.object.optimize import fuse_canonical

    rng = np.random.default_rng(3)
    t, m = 5, 60
    R = axis_angle_to_matrix(torch.as_tensor(rng.normal(size=(t, 3)))).numpy()
    tr, s = rng.normal(size=(t, 3)), rng.uniform(0.8, 1.2, t)
    can = rng.uniform(-0.1, 0.1, size=(t, m, 3))  # each frame's own canonical points
    cam = s[:, None, None] * np.einsum("tij,tnj->tni", R, can) + tr[:, None]
    got, log = fuse_canonical(cam, R, tr, s, np.arange(t), support=0.6, radius=0.03, n_out=10_000, per_frame=m)
    # reference: every frame's points back in the canonical frame by explicit inverses, all pairs
    back = [np.linalg.inv(R[i]) @ ((cam[i] - tr[i]) / s[i]).T for i in range(t)]
    allc = np.concatenate([b.T for b in back])
    hits = sum((np.linalg.norm(allc[:, None] - b.T[None], axis=-1) < 0.03).any(1) for b in back)
    want = allc[hits >= 3]  # 0.6 x 5 frames
    assert log["frames"] == t and log["candidates"] == t * m
    assert len(got) == len(want) > 0
    assert np.abs(np.sort(got, axis=0) - np.sort(want, axis=0)).max() < 1e-9


def test_fusion_fills_what_one_frame_misses_and_drops_what_one_frame_claims():
    from intertrack.object.optimize import fuse_canonical

    rng = np.random.default_rng(0)
    can, _ = _box(n=6000, seed=1)
    t = 8
    R = axis_angle_to_matrix(torch.as_tensor(np.stack([np.zeros(t), np.linspace(0, 1, t), np.zeros(t)], 1))).numpy()
    tr = np.stack([np.linspace(-0.2, 0.2, t), np.zeros(t), np.full(t, 2.5)], 1)
    frames = []
    for i in range(t):  # each frame loses a different slab of the box and claims a few points off it
        keep = can[np.abs(can[:, 0] - (-0.2 + 0.4 * i / (t - 1))) > 0.06]
        stray = can[rng.choice(len(can), 40)] + rng.normal(size=(40, 3)) * 0.1
        p = np.concatenate([keep, stray])
        frames.append(p[rng.choice(len(p), 4000, replace=len(p) < 4000)])
    cam = np.einsum("tij,tnj->tni", R, np.stack(frames)) + tr[:, None]
    fused, _ = fuse_canonical(cam, R, tr, np.ones(t), np.arange(t), support=0.25, radius=0.01, n_out=8000)
    q = np.abs(fused) - np.array([0.2, 0.15, 0.1])  # exact distance to the box's surface
    to_surface = np.linalg.norm(np.maximum(q, 0), axis=1) + np.abs(np.minimum(q.max(1), 0))
    assert to_surface.max() < 0.01  # what a single frame claims is gone
    cover = np.linalg.norm(can[::3, None] - fused[None], axis=-1).min(1)
    assert np.quantile(cover, 0.99) < 0.015  # every slab is covered by the frames that see it
    assert np.quantile(np.linalg.norm(can[::3, None] - frames[0][None], axis=-1).min(1), 0.99) > 0.03  # one frame is not


def test_fused_output_is_used_and_logged_by_the_optimisation():
    _, _, R, _, pts, human = _scene()
    fused = optimize_object(pts, human, R, np.ones(len(R)), None, dataclasses.replace(FAST, output_points=3000, fuse_support=0.1))
    single = optimize_object(pts, human, R, np.ones(len(R)), None,
                             dataclasses.replace(FAST, output_points=3000, fuse_support=0.0))  # fmt: skip
    assert fused.log["fusion"]["used"] and "fusion" not in single.log
    assert np.allclose(fused.R, single.R)  # the poses do not depend on how the shape is written out
    for track in (fused, single):
        d = np.linalg.norm(track.points_cam()[:, ::4, None] - pts[:, None, ::8], axis=-1).min(-1)
        assert np.median(d) < 0.02


def test_a_short_sequence_is_not_fused():
    """Two or three frames cannot vote: each point would need every frame, and the poses' disagreement
    leaves a rim. The most visible frame's points are written out instead, as many as asked for."""
    _, _, R, _, pts, human = _scene(t=3)
    res = optimize_object(pts, human, R, np.ones(3), None, dataclasses.replace(FAST, output_points=3000, fuse_support=0.1))
    assert res.log["fusion"] == {"used": False, "frames": 3} and len(res.canonical) > 2900
    more = optimize_object(pts, human, R, np.ones(3), None,
                           dataclasses.replace(FAST, output_points=3000, fuse_support=0.1, fuse_min_frames=3))  # fmt: skip
    assert more.log["fusion"]["used"] and more.log["fusion"]["frames"] == 3


def test_fused_shape_of_a_thin_object_keeps_its_thin_part():
    """A stool: a seat and four 2-cm legs; every frame misses a different leg (hidden) and its points
    carry 3 mm noise. The fused shape keeps all four legs."""
    import trimesh

    from intertrack.object.optimize import fuse_canonical

    parts = [trimesh.creation.box(extents=(0.4, 0.04, 0.4), transform=trimesh.transformations.translation_matrix((0, 0.42, 0)))]
    corners = [(sx * 0.17, sz * 0.17) for sx in (-1, 1) for sz in (-1, 1)]
    for x, z in corners:
        leg = trimesh.creation.cylinder(radius=0.01, height=0.4)
        leg.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
        leg.apply_translation((x, 0.2, z))
        parts.append(leg)
    mesh = trimesh.util.concatenate(parts)
    g = torch.Generator().manual_seed(0)
    can = sample_surface(torch.as_tensor(mesh.vertices)[None], torch.as_tensor(mesh.faces), 20000, generator=g).points[0].numpy()
    legs = can[can[:, 1] < 0.38]
    rng = np.random.default_rng(0)
    t = 8
    R = axis_angle_to_matrix(torch.as_tensor(np.stack([np.zeros(t), np.linspace(0, 0.8, t), np.zeros(t)], 1))).numpy()
    tr = np.stack([np.zeros(t), np.zeros(t), np.full(t, 3.0)], 1)
    frames = []
    for i in range(t):
        x, z = corners[i % 4]
        hidden = (np.hypot(can[:, 0] - x, can[:, 2] - z) < 0.03) & (can[:, 1] < 0.38)
        p = can[~hidden]
        frames.append(p[rng.choice(len(p), 8000, replace=False)] + rng.normal(scale=0.003, size=(8000, 3)))
    cam = np.einsum("tij,tnj->tni", R, np.stack(frames)) + tr[:, None]
    fused, _ = fuse_canonical(cam, R, tr, np.ones(t), np.arange(t), support=0.1, radius=0.01, n_out=8192)
    for x, z in corners:
        leg = legs[np.hypot(legs[:, 0] - x, legs[:, 2] - z) < 0.03]
        d = np.linalg.norm(leg[::5, None] - fused[None], axis=-1).min(1)
        assert np.quantile(d, 0.95) < 0.012, (x, z)


def _project_masks(points_cam, K, hw=(240, 320)):
    """Full-frame masks of the projected points (closed), as the renders' masks of a surface."""
    from scipy.ndimage import binary_closing

    uvw = points_cam @ K.T
    uv = uvw[..., :2] / uvw[..., 2:]
    out = np.zeros((len(points_cam), *hw), bool)
    for i in range(len(points_cam)):
        u, v = np.rint(uv[i]).astype(int).T
        ok = (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
        out[i, v[ok], u[ok]] = True
    pad = 3  # closed with a margin, so that the frame's edge does not erode the mask
    return np.stack([binary_closing(np.pad(o, pad), iterations=2)[pad:-pad, pad:-pad] for o in out])


def test_carve_canonical_matches_a_naive_projection():
    from intertrack.object.optimize import MaskCrops, carve_canonical

    rng = np.random.default_rng(3)
    t, size = 6, 40
    can = rng.uniform(-0.2, 0.2, size=(500, 3))
    R = axis_angle_to_matrix(torch.as_tensor(rng.normal(scale=0.5, size=(t, 3)))).numpy()
    tr = np.stack([rng.uniform(-0.05, 0.05, t), rng.uniform(-0.05, 0.05, t), np.full(t, 1.5)], 1)
    s = rng.uniform(0.9, 1.1, t)
    K = np.tile(np.array([[60.0, 0, 19.5], [0, 60.0, 19.5], [0, 0, 1]]), (t, 1, 1))
    obj = rng.random((t, size, size)) < 0.35
    hum = rng.random((t, size, size)) < 0.15
    obj[2] = False  # a frame without an object pixel says nothing
    masks = MaskCrops(obj, hum, K, np.zeros((t, size, size), np.float32))
    keep, log = carve_canonical(can, R, tr, s, masks, np.arange(t), max_outside=0.3)
    want = []
    for c in can:  # per point and frame, with the pinhole formula and the 4-neighbour dilation spelled out
        seen = out = 0
        for i in range(t):
            if not obj[i].any():
                continue
            X, Y, Z = s[i] * (R[i] @ c) + tr[i]
            u, v = int(np.rint(60.0 * X / Z + 19.5)), int(np.rint(60.0 * Y / Z + 19.5))
            seen += 1
            if not (0 <= u < size and 0 <= v < size):  # off the crop: off the mask (no frame size known)
                out += 1
                continue
            near = [(v, u), (v - 1, u), (v + 1, u), (v, u - 1), (v, u + 1)]
            out += not any(0 <= a < size and 0 <= b < size and (obj[i, a, b] or hum[i, a, b]) for a, b in near)
        want.append(out <= 0.3 * seen)
    assert log["frames"] == t - 1
    assert np.array_equal(keep, np.array(want)) and 0 < keep.mean() < 1


def test_silhouette_reach_grows_the_object_the_silhouette_draws():
    """The silhouette term against the mask grown by the splat's reach (silhouette_reach_px) ends on
    a larger object than against the bare mask, whose optimum is the object drawn small."""
    can, _, R, tr, pts, human = _scene(t=8, noise=0.002)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    obj = _project_masks(np.einsum("tij,nj->tni", R, can) + tr[:, None], K)
    masks = crop_masks(obj, np.zeros_like(obj), K, 112)
    cfg = dataclasses.replace(FAST, silhouette_weight=1.0, chamfer_weight=0.1)
    bare = optimize_object(pts, human, R, np.ones(len(R)), masks, dataclasses.replace(cfg, silhouette_reach_px=0.0))
    grown = optimize_object(pts, human, R, np.ones(len(R)), masks, dataclasses.replace(cfg, silhouette_reach_px=1.0))

    def size(track):  # the posed points' mean distance from their centroid
        x = track.points_cam()
        return float(np.linalg.norm(x - x.mean(1, keepdims=True), axis=-1).mean())

    assert size(grown) > 1.005 * size(bare)


def test_carving_drops_what_the_masks_rule_out_and_keeps_the_object():
    """Every frame's points of a box carry the same fin beside it (a consistent error of the per-frame
    model, which fusion keeps as all frames agree); the masks show the box alone, so carving removes the
    fin and keeps the box."""
    can, _, R, tr, pts, human = _scene(t=8, noise=0.002)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    rng = np.random.default_rng(0)
    fin = np.stack([rng.uniform(0.2, 0.35, 800), rng.uniform(-0.15, 0.15, 800), np.zeros(800)], 1)  # canonical
    box_cam = np.einsum("tij,nj->tni", R, can) + tr[:, None]
    fin_cam = np.einsum("tij,nj->tni", R, fin) + tr[:, None]
    pts = np.concatenate([pts, fin_cam], axis=1)
    obj = _project_masks(box_cam, K)
    masks = crop_masks(obj, np.zeros_like(obj), K, 112)
    cfg = dataclasses.replace(FAST, output_points=3000, fuse_support=0.1, silhouette_weight=0.0)
    carved = optimize_object(pts, human, R, np.ones(len(R)), masks, dataclasses.replace(cfg, carve_outside=0.1))
    plain = optimize_object(pts, human, R, np.ones(len(R)), masks, dataclasses.replace(cfg, carve_outside=0.0))
    assert carved.log["carving"]["used"] and "carving" not in plain.log
    assert np.allclose(carved.R, plain.R)  # carving only edits the shape written out

    def on_fin(track):  # fraction of the posed points on the fin and 3 cm or more off the box, in frame 0
        x = track.points_cam()[0]
        d_box = np.linalg.norm(x[:, None] - box_cam[0][None, ::4], axis=-1).min(1)
        d_fin = np.linalg.norm(x[:, None] - fin_cam[0][None, ::4], axis=-1).min(1)
        return float(((d_fin < d_box) & (d_box > 0.03)).mean())

    assert on_fin(plain) > 0.05 and on_fin(carved) < 0.01
    x = carved.points_cam()[0]
    cover = np.linalg.norm(box_cam[0][::4, None] - x[None], axis=-1).min(1)
    assert np.quantile(cover, 0.95) < 0.02  # the box itself survives
    assert len(carved.canonical) == 3000  # fused twice as dense, so carving still writes output_points


def test_carving_is_skipped_when_the_masks_disagree_with_everything():
    from intertrack.object.optimize import carve_canonical

    can, _, R, tr, pts, human = _scene(t=6, noise=0.0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    obj = _project_masks(pts + np.array([0.6, 0.0, 0.0]), K)  # masks of a box 60 cm away from the points
    masks = crop_masks(obj, np.zeros_like(obj), K, 112)
    keep, _ = carve_canonical(can, R, tr, np.ones(6), masks, np.arange(6), max_outside=0.1)
    assert keep.mean() < 0.25
    res = optimize_object(pts, human, R, np.ones(6), masks,
                          dataclasses.replace(FAST, output_points=3000, fuse_support=0.1, carve_outside=0.1, silhouette_weight=0.0))  # fmt: skip
    assert not res.log["carving"]["used"] and len(res.canonical) == 3000


def test_carving_keeps_what_lies_beyond_the_frame_edge():
    """A box cut by the right edge of the frame: its mask ends at the edge, but the points beyond it are
    unseen there, not outside, so they stay; points off the mask inside the frame go."""
    from intertrack.object.optimize import carve_canonical

    can, _, R, tr, _, _ = _scene(t=4, noise=0.0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    tr[:, 0] = 1.2  # the box's centre projects to u = 304 of 320, its right part past the edge
    pts = np.einsum("tij,nj->tni", R, can) + tr[:, None]
    obj = _project_masks(pts, K)
    masks = crop_masks(obj, np.zeros_like(obj), K, 112)
    assert masks.frame_hw == (240, 320) and masks.boxes.shape == (4, 4)
    stray = np.array([[0.0, 0.45, 0.0]])  # 45 cm below the box's centre, inside the frame
    pts_can = np.concatenate([can, stray])
    keep, _ = carve_canonical(pts_can, R, tr, np.ones(4), masks, np.arange(4), max_outside=0.1)
    uvw = pts[0] @ K.T
    beyond = uvw[:, 0] / uvw[:, 2] > 321  # box points past the frame's right edge in frame 0
    assert beyond.sum() > 100 and keep[:-1][beyond].mean() > 0.95
    assert keep[:-1].mean() > 0.95 and not keep[-1]
