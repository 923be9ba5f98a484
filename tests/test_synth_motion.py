import numpy as np
import pytest
import torch

from intertrack.body import load_body_model
from intertrack.synth.motion.script import FAMILIES, make_script
from intertrack.synth.motion.solve import signed_distance, solve_interaction
from intertrack.synth.objects.procedural import procedural_instance

CASES = sorted({(fam, cat) for cat, fams in FAMILIES.items() for fam in fams})


@pytest.mark.parametrize("family,category", CASES)
def test_scripts_never_float_objects(family, category):
    obj = procedural_instance(category, 0)
    sc = make_script(family, obj, 64, np.random.default_rng(0))
    assert sc.num_frames == 64 and sc.R_obj.shape == (64, 3, 3) and sc.t_obj.shape == (64, 3)
    np.testing.assert_allclose(np.einsum("tij,tkj->tik", sc.R_obj, sc.R_obj), np.eye(3)[None].repeat(64, 0), atol=1e-9)
    touching = np.zeros(64, bool)
    for c in sc.contacts:
        if c.part.endswith("hand"):
            touching[c.frames] = True
    # the object moves only while hands are on it ...
    assert not (sc.moving & ~touching).any()
    # ... and otherwise rests on the ground
    bottom = sc.t_obj[:, 1] - obj.extents[1] / 2
    np.testing.assert_allclose(bottom[~sc.moving], 0, atol=1e-9)
    # no teleporting: bounded object speed (m per frame)
    assert np.abs(np.diff(sc.t_obj, axis=0)).max() < 0.1


def test_unknown_family():
    with pytest.raises(ValueError, match="family"):
        make_script("juggle", procedural_instance("ball", 0), 10, np.random.default_rng(0))


def test_solver_brings_hands_to_the_object():
    model = load_body_model("anny", topology="tracking")
    obj = procedural_instance("box", 1)
    sc = make_script("carry", obj, 16, np.random.default_rng(0))
    shape = model.mean_shape(1)
    from intertrack.synth.motion.sdf import ObjectSDF

    sdf = ObjectSDF(obj.mesh, seed=3)

    def hand_gap(motion_params, R, t):
        with torch.no_grad():
            v = model(motion_params).vertices
        from intertrack.synth.motion.solve import body_part_vertices

        ids = body_part_vertices(model)["left_hand"]
        frames = sc.contacts[0].frames
        d, _, _ = signed_distance(v[frames][:, ids], torch.tensor(R[frames], dtype=torch.float32),
                                  torch.tensor(t[frames], dtype=torch.float32), sdf)  # fmt: skip
        return d.min(-1).values.max().item()

    before = solve_interaction(model, sc, obj, shape, iters=1)
    after = solve_interaction(model, sc, obj, shape, iters=150)
    g0 = hand_gap(before.params, before.R_obj, before.t_obj)
    g1 = hand_gap(after.params, after.R_obj, after.t_obj)
    assert g0 > 0.1 and g1 < 0.02  # from a gap to contact (under 2 cm) in every contact frame


def test_solver_keeps_the_rendered_hands_on_and_out_of_a_thin_top():
    """Pushing a table: palms on its top. With the full (rendered) mesh as skin model, the full mesh
    neither sinks into the 3-5 cm top nor leaves it (a nearest-surface penetration term alone lets
    hands pass into thin parts, where its pushes cancel)."""
    from intertrack.synth.motion.sdf import ObjectSDF
    from intertrack.synth.motion.solve import body_part_vertices, skin_offsets

    coarse, full = load_body_model("anny", topology="tracking"), load_body_model("anny", topology="full")
    obj = procedural_instance("table", 2)
    sc = make_script("push", obj, 16, np.random.default_rng(1))
    shape = coarse.mean_shape(1)
    sdf = ObjectSDF(obj.mesh, num_samples=40_000, seed=0)
    sol = solve_interaction(coarse, sc, obj, shape, skin_model=full, sdf=sdf)
    with torch.no_grad():
        v = full(sol.params).vertices
    R, t = torch.tensor(sol.R_obj, dtype=torch.float32), torch.tensor(sol.t_obj, dtype=torch.float32)
    # max_distance: vertices more than 10 cm outside the object are not searched (distance FAR = 1 m):
    # the bounds below are all under 4 cm, so every comparison comes out as with the full search (1.2 -> 0.2 s)
    d, sd, _ = signed_distance(v, R, t, ObjectSDF(obj.mesh, num_samples=100_000, seed=1), radius=2.0, max_distance=0.1)
    # (the solve is sensitive to float summation order: 1 and 2 torch threads give 1.2 / 1.9 cm deepest
    # points and 2.7 / 1.3 cm worst gaps here, so the bounds hold per frame for most frames)
    assert float((-sd).clamp_min(0).max()) < 0.025
    hands = body_part_vertices(full)
    for c in sc.contacts:
        gap = d[c.frames][:, hands[c.part]].min(-1).values
        assert float((gap < 0.015).float().mean()) >= 0.85 and float(gap.max()) < 0.035, (c.part, gap)
    # the skin offsets: the full mesh lies outside the coarse one, most at the hands, never by more than 3 cm
    sk = skin_offsets(coarse, full, shape)
    assert sk.min() >= 0 and 0.001 < float(sk.mean()) < 0.01 and float(sk.max()) < 0.03
    assert float(sk[body_part_vertices(coarse)["left_hand"]].mean()) > float(sk.mean())


def test_solver_pose_layer_is_applied_and_checked():
    model = load_body_model("anny", topology="tracking")
    obj = procedural_instance("box", 1)
    sc = make_script("hold", obj, 8, np.random.default_rng(0))
    shape = model.mean_shape(1)
    with pytest.raises(ValueError, match="pose_layer"):
        solve_interaction(model, sc, obj, shape, iters=1, pose_layer=torch.eye(3).expand(8, 3, 3, 3))
    from intertrack.ops.rotations import axis_angle_to_matrix

    neck = model._pose_targets()["neck"]
    layer = torch.eye(3).repeat(8, model.num_pose_joints, 1, 1)
    layer[:, neck] = axis_angle_to_matrix(torch.tensor([0.0, 0.3, 0.0]))  # the head turns
    a = solve_interaction(model, sc, obj, shape, iters=0)
    b = solve_interaction(model, sc, obj, shape, iters=0, pose_layer=layer)
    turned = axis_angle_to_matrix(b.params.body_pose[:, neck]) @ axis_angle_to_matrix(a.params.body_pose[:, neck]).transpose(-1, -2)
    torch.testing.assert_close(turned, layer[:, neck], atol=1e-5, rtol=0)
    torch.testing.assert_close(a.params.body_pose[:, : neck[0]], b.params.body_pose[:, : neck[0]], atol=1e-6, rtol=0)


FPS = 15.0
CARRIED = {"carry", "hold", "push"}


def _object_speed(sc, obj) -> np.ndarray:
    """(T - 1,) fastest object vertex per frame step, m/s."""
    v = np.einsum("nj,tij->tni", np.asarray(obj.mesh.vertices), sc.R_obj) + sc.t_obj[:, None]
    return np.linalg.norm(np.diff(v, axis=0), axis=-1).max(-1) * FPS


@pytest.mark.parametrize("family,category", CASES)
def test_motion_plays_at_real_speed_whatever_the_frame_count(family, category):
    """A script is a window of the whole motion (DURATIONS seconds) at real speed: 16 and 64 frames
    show the same motion at the same speed, and carried objects and the body stay under 2 m/s.
    (Before, the whole motion was squeezed into the frame count: a 16-frame carry moved the box at
    5.6 m/s, a 64-frame one at 1.4 m/s.)"""
    from intertrack.synth.motion.script import DURATIONS

    obj = procedural_instance(category, 0)
    n = round(DURATIONS[family] * FPS) + 1
    for seed in range(4):
        whole = make_script(family, obj, n, np.random.default_rng(seed), fps=FPS)
        assert whole.start_s == 0 and whole.num_frames == n
        peaks = {}
        for T in (16, 64):
            sc = make_script(family, obj, T, np.random.default_rng(seed), fps=FPS)
            assert sc.num_frames == T
            start = round(sc.start_s * FPS)
            if T <= n:  # the same frames of the same motion
                assert 0 <= start <= n - T
                np.testing.assert_allclose(sc.t_obj, whole.t_obj[start : start + T], atol=1e-12)
                np.testing.assert_allclose(sc.R_obj, whole.R_obj[start : start + T], atol=1e-12)
                np.testing.assert_allclose(sc.root_xz, whole.root_xz[start : start + T], atol=1e-12)
            # the window's middle frame has contact
            assert any(T // 2 in c.frames for c in sc.contacts)
            # frames of context around it (for the optimisation) leave the window as it is
            padded = make_script(family, obj, T, np.random.default_rng(seed), fps=FPS, context=4)
            inner = padded.window(4, T, FPS)
            assert padded.num_frames == T + 8 and abs(inner.start_s - sc.start_s) < 1e-9
            np.testing.assert_allclose(inner.t_obj, sc.t_obj, atol=1e-12)
            assert [list(c.frames) for c in inner.contacts] == [list(c.frames) for c in sc.contacts]
            peaks[T] = _object_speed(sc, obj).max()
            root = np.linalg.norm(np.diff(sc.root_xz, axis=0), axis=-1) * FPS
            assert root.max() < 2.0
            if family in CARRIED:
                assert peaks[T] < 2.0, (T, peaks[T])
        assert peaks[16] <= peaks[64] + 0.05 * max(peaks[64], 0.1)  # 64 frames see most of the motion, 16 a part
    peak_whole = _object_speed(whole, obj).max()
    assert peak_whole < 2.0 or family not in CARRIED


def test_body_speed_does_not_depend_on_the_frame_count():
    """The body of the scripted motion (reference pose, no optimisation) moves identically in a
    16-frame and a 64-frame window: same per-frame joint velocities at the same times, away from the
    window's ends (the floor placement is smoothed over 0.1 s twice, which reaches 12 frames in; at
    the ends it differs by millimetres)."""
    model = load_body_model("anny", topology="tracking")
    obj = procedural_instance("box", 1)
    shape = model.mean_shape(1)
    from intertrack.synth.motion.script import DURATIONS

    n = round(DURATIONS["carry"] * FPS) + 1

    def joints(sc):
        with torch.no_grad():
            return model(solve_interaction(model, sc, obj, shape, iters=0).params).joints.numpy()

    whole = joints(make_script("carry", obj, n, np.random.default_rng(2), fps=FPS))
    for T in (16, 64):
        sc = make_script("carry", obj, T, np.random.default_rng(2), fps=FPS)
        j = joints(sc)
        start = round(sc.start_s * FPS)
        np.testing.assert_allclose(j[12:-12], whole[start + 12 : start + T - 12], atol=1e-5)
        np.testing.assert_allclose(j, whole[start : start + T], atol=0.01)
        pelvis = np.linalg.norm(np.diff(j[:, model.joint_names.index("pelvis")], axis=0), axis=-1) * FPS
        assert pelvis.max() < 2.0
    speed = np.linalg.norm(np.diff(whole, axis=0), axis=-1) * FPS
    assert speed.max() < 4.0  # m/s, the swinging feet of the carry walk


def test_a_window_longer_than_the_motion_holds_its_ends():
    from intertrack.synth.motion.script import DURATIONS

    obj = procedural_instance("box", 0)
    n = round(DURATIONS["carry"] * FPS) + 1
    sc = make_script("carry", obj, n + 30, np.random.default_rng(0), fps=FPS)
    assert sc.num_frames == n + 30 and -30 / FPS <= sc.start_s <= 0
    lead = int(np.floor(-sc.start_s * FPS))  # frames before the motion starts
    assert np.allclose(sc.t_obj[:lead], sc.t_obj[0]) and not sc.moving[:lead].any()
    with pytest.raises(ValueError, match="fps"):
        make_script("carry", obj, 16, np.random.default_rng(0), fps=0.0)


def test_release_penetration_frees_held_objects_only_where_it_helps():
    """A held box with a 'finger' 1.5 cm inside its +X side steps off it along -X, smoothly in time;
    the frames where it rests stay (and the shift fades in towards them with zero velocity); a box
    squeezed from both sides stays; a box on the floor is not pushed down."""
    import trimesh

    from intertrack.synth.motion.sdf import ObjectSDF
    from intertrack.synth.motion.solve import (
        FAR,
        object_envelope,
        release_penetration,
        signed_distance,
    )

    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    sdf = ObjectSDF(box, num_samples=20_000, seed=0)
    T = 20
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.tile([0.0, 1.0, 0.0], (T, 1))  # held 1 m up (its base at 0.8 m)
    finger = np.array([[0.185, 1.0, 0.0], [0.185, 1.02, 0.01], [0.19, 0.98, -0.01]])  # 1-1.5 cm inside +X
    v = np.tile(finger, (T, 1, 1))
    moving = np.arange(T) < 15
    env = object_envelope(moving, FPS)
    out, dist = release_penetration(v, R, t, sdf, moving, box.vertices, fps=FPS)
    d, sd, _ = signed_distance(torch.tensor(v, dtype=torch.float32), torch.tensor(R, dtype=torch.float32),
                               torch.tensor(out, dtype=torch.float32), sdf)  # fmt: skip
    assert torch.allclose(dist, d, atol=1e-6)  # the distances at the returned translations, for the contacts
    out_all, dist_all = release_penetration(v, R, t, sdf, moving, box.vertices, contact_range=None, fps=FPS)
    assert np.array_equal(out_all, out) and torch.equal(dist_all, dist)  # the search bound changes nothing here
    far = np.concatenate([v, v + np.array([0.15, 0.0, 0.0])], 1)  # and points 13-16 cm off the box are reported FAR with it
    d_far = release_penetration(far, R, t, sdf, moving, box.vertices, fps=FPS)[1]
    assert torch.equal(d_far[:, 3:], torch.full_like(d_far[:, 3:], FAR))
    d_far_all = release_penetration(far, R, t, sdf, moving, box.vertices, contact_range=None, fps=FPS)[1][:, 3:]
    assert ((d_far_all > 0.1) & (d_far_all < 0.2)).all()
    held = env == 1.0
    assert held.sum() >= 8 and (-sd[held]).max() < 0.004 + 1e-3  # freed to within the tolerance where fully held
    assert np.all(out[held, 0] < t[held, 0] - 0.01) and np.abs(out[:, 1:] - t[:, 1:]).max() < 2e-3  # along -X only
    assert np.array_equal(out[~moving], t[~moving])  # resting: unchanged
    acc = np.linalg.norm(np.diff(out, 2, axis=0), axis=-1)
    assert acc.max() < 0.02  # m/frame^2 (1.3 cm here): the 1.7 cm shift fades in and out over 0.3 s, no jump
    squeezed = np.tile(np.concatenate([finger, finger * [-1, 1, 1]]), (T, 1, 1))  # the same from -X
    assert np.array_equal(release_penetration(squeezed, R, t, sdf, moving, box.vertices, fps=FPS)[0], t)
    on_floor = np.tile([0.0, 0.2, 0.0], (T, 1))
    top = np.tile([[0.0, 0.385, 0.0], [0.01, 0.385, 0.0]], (T, 1, 1))  # pressing into the top, straight down
    assert np.array_equal(release_penetration(top, R, on_floor, sdf, moving, box.vertices, fps=FPS)[0], on_floor)


def test_temporal_basis_and_object_envelope():
    """The splines' basis sums to 1 at every frame (a constant is representable) at any frame rate;
    the object's correction weight is 0 where it rests and rises with zero velocity."""
    from intertrack.synth.motion.solve import object_envelope, temporal_basis

    for T, fps in ((16, 15.0), (200, 15.0), (40, 30.0), (10, 4.0)):
        B = temporal_basis(T, fps, dtype=torch.float64)
        assert B.shape[0] == T and torch.allclose(B.sum(1), torch.ones(T, dtype=torch.float64))
    moving = np.r_[np.zeros(5, bool), np.ones(20, bool), np.zeros(5, bool)]
    e = object_envelope(moving, 15.0)
    assert (e[~moving] == 0).all() and e[12:18].min() == 1.0 and 0 < e[5] < 0.1  # the first held frame barely
    assert np.abs(np.diff(e, 2)).max() < 0.25
    assert (object_envelope(np.ones(8, bool), 15.0) == 1).all()


def test_excess_acceleration_against_a_loop_and_its_gradient():
    """The peak term: the mean over inner frames and points of max(0, |x[t+1] - 2 x[t] + x[t-1]| -
    limit)^2, against loops written here; no gradient while every point stays under the limit, a
    gradient that lowers the peak when one does not."""
    from intertrack.synth.motion.solve import excess_acceleration

    g = torch.Generator().manual_seed(0)
    x = torch.randn(7, 4, 3, generator=g, dtype=torch.float64) * 0.05
    limit = 0.06
    want = 0.0
    for t in range(1, 6):
        for n in range(4):
            a = sum(float(x[t + 1, n, k] - 2 * x[t, n, k] + x[t - 1, n, k]) ** 2 for k in range(3)) ** 0.5
            want += max(0.0, a - limit) ** 2
    want /= 5 * 4
    assert want > 0 and float(excess_acceleration(x, limit)) == pytest.approx(want, rel=1e-12)
    calm = (torch.linspace(0, 1, 7, dtype=torch.float64)[:, None, None] * torch.ones(7, 4, 3, dtype=torch.float64)).requires_grad_()
    loss = excess_acceleration(calm, 1e-3)  # a straight line at constant speed: no acceleration
    loss.backward()
    assert float(loss.detach()) == 0 and float(calm.grad.abs().max()) == 0
    y = x.clone().requires_grad_()
    excess_acceleration(y, limit).backward()
    stepped = (y - 0.1 * y.grad).detach()
    peak = lambda z: float((z[2:] - 2 * z[1:-1] + z[:-2]).norm(dim=-1).max())  # noqa: E731
    assert peak(stepped) < peak(x)
    with pytest.raises(ValueError, match="at least 3"):
        excess_acceleration(x[:2], limit)


def test_motion_quality_measures_accelerations_and_flags():
    from intertrack.synth.motion.quality import BOUNDS, motion_quality

    T = 30
    t = np.arange(T, dtype=float)
    obj = np.zeros((T, 4, 3))
    obj[:, :, 0] = 0.004 * t[:, None] ** 2  # 0.8 cm/frame^2 everywhere
    wrists = np.zeros((T, 2, 3))
    wrists[15, 0, 1] = 0.1  # a 10 cm jump in one frame: a 20 cm/frame^2 spike
    depth = np.zeros(T)
    depth[:3] = 0.015
    q = motion_quality(obj, wrists, depth, 15.0, hand_gaps=np.full(10, 0.01), contact_frames=15)
    o, w = q["object_acceleration"], q["wrist_acceleration"]
    assert o["median_cm_per_frame2"] == pytest.approx(0.8) and o["max_m_s2"] == pytest.approx(1.8)
    assert w["max_cm_per_frame2"] == pytest.approx(20.0) and w["median_cm_per_frame2"] == 0.0
    assert q["penetration_over_1cm_share"] == pytest.approx(0.1) and q["max_penetration_cm"] == pytest.approx(1.5)
    assert q["contact_share"] == 0.5 and q["hand_contact_held_share"] == 1.0
    assert any("wrist" in f for f in q["flags"]) and any("% of frames" in f for f in q["flags"])
    assert not any(f.startswith("object acceleration") for f in q["flags"]) and BOUNDS.object_max == pytest.approx(0.045 * 225)


@pytest.mark.parametrize("frames", [16, 64, 200])
def test_generated_motion_is_smooth_and_in_contact_at_any_length(tmp_path, frames):
    """The generator's ground-truth motion (:func:`~intertrack.synth.generate.interaction_motion`: the
    optimised interaction, no rendering) of a backpack carry keeps the motion bounds at 15 fps for
    16, 64 and 200 frames (the whole carry, held before and after): object acceleration median <= 1
    and peak <= 4.5 cm/frame^2, wrists' peak <= 6 cm/frame^2, the hands on the object in 95% of
    their contact frames, the body at most 1 cm inside it in 95% of the frames and 2 cm in all.
    (Before the spline trajectories: a 64-frame backpack carry of the test split peaked at 8.8
    cm/frame^2 for the object and 33.8 for the wrists; before the peak term, the 200 frames' wrists
    at 6.2.)"""
    from intertrack.synth.generate import SynthConfig, interaction_motion
    from intertrack.synth.motion.quality import world_motion_quality

    cfg = SynthConfig(out=tmp_path, frames=frames, categories=("backpack",), split="test", seed=1,
                      procedural_per_category=4)  # fmt: skip
    it = interaction_motion(0, cfg)
    assert it.family == "carry" and it.v_world.shape[0] == frames
    hands = {c.part.split("_")[0]: c.frames for c in it.script.contacts if c.part.endswith("hand")}
    q = world_motion_quality(it.v_world, it.j_world, it.obj.mesh, it.sol.R_obj, it.sol.t_obj, cfg.fps, hand_frames=hands,
                             hand_vertices={s: it.parts[f"{s}_hand"].numpy() for s in hands},
                             contact_frames=int(it.human_contact.any(1).sum()))  # fmt: skip
    assert q["flags"] == [], q
