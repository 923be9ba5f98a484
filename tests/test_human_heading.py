"""The heading cue: torso directions, the correction of bodies facing the wrong way, the hinge, and
MediaPipe's landmarks of a rendered sequence."""

import numpy as np
import pytest
import torch

from intertrack.body import BodyParams, load_body_model
from intertrack.human.heading import (
    body_forward,
    correct_headings,
    heading_angles,
    heading_loss,
    landmark_forward,
)
from intertrack.human.landmarks import sequence_landmarks
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle


@pytest.fixture(scope="module")
def tracking():
    return load_body_model("anny", topology="tracking")


def _bodies(body, t=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = body.random_params(t, generator=g)
    return BodyParams(p.global_orient, p.body_pose, p.shape, torch.tensor([0.0, 0.0, 3.0]).expand(t, 3).clone(), torch.ones(t))


def _turned(body, p, angles):
    """``p`` with frame i turned by ``angles[i]`` (radians) about its own up axis through the pelvis (naive)."""
    out = []
    with torch.no_grad():
        o = body(p)
    _, up = body_forward(o.joints.double())
    for i, a in enumerate(angles):
        R = axis_angle_to_matrix(up[i] * float(a)).to(p.global_orient.dtype)
        pelvis = o.joints[i, 0]
        go = matrix_to_axis_angle(R @ axis_angle_to_matrix(p.global_orient[i]))
        out.append((go, R @ (p.transl[i] - pelvis) + pelvis))
    return BodyParams(torch.stack([g for g, _ in out]), p.body_pose, p.shape, torch.stack([t for _, t in out]), p.scale)


def _forward_np(body, p):
    with torch.no_grad():
        f, up = body_forward(body(p).joints.double())
    return f.numpy(), up.numpy()


def test_turning_a_body_turns_its_forward_by_the_same_angle(tracking):
    p = _bodies(tracking)
    angles = np.linspace(-2.5, 2.5, 10)
    f0, up0 = _forward_np(tracking, p)
    f1, up1 = _forward_np(tracking, _turned(tracking, p, angles))
    np.testing.assert_allclose(heading_angles(f0, up0, f1), angles, atol=1e-3)
    np.testing.assert_allclose(up1, up0, atol=1e-5)  # about the up axis: up stays
    assert np.isnan(heading_angles(f0, up0, np.full_like(f1, np.nan))).all()
    # the numpy and torch forms agree
    with torch.no_grad():
        j = tracking(p).joints
    np.testing.assert_allclose(body_forward(j.numpy().astype(np.float64))[0], f0, atol=1e-5)


def test_landmark_forward_reads_the_torso_and_masks_unusable_frames():
    from intertrack.prepare.masks_human import LANDMARK_NAMES

    t = 4
    world = np.zeros((t, 33, 4))
    world[..., 3] = 0.9
    for name, xyz in {"left_hip": (0.1, 0.0, 0.0), "right_hip": (-0.1, 0.0, 0.0), "left_shoulder": (0.2, -0.5, 0.0),
                      "right_shoulder": (-0.2, -0.5, 0.0)}.items():  # fmt: skip
        world[:, LANDMARK_NAMES.index(name), :3] = xyz  # y down: shoulders above the hips
    R = np.broadcast_to(np.eye(3), (t, 3, 3)).copy()
    R[1] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # frame 1's camera sees the world turned 90 degrees about y
    found = np.array([True, True, False, True])
    world[3, LANDMARK_NAMES.index("left_shoulder"), 3] = 0.2  # not visible
    f = landmark_forward({"world": world, "R_world_to_cam": R, "found": found})
    # left (+x) x up (-y) = -z: this torso faces the camera
    np.testing.assert_allclose(f[0], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(f[1], R[1] @ [0.0, 0.0, -1.0], atol=1e-12)
    assert np.isnan(f[2]).all() and np.isnan(f[3]).all()


def test_bodies_facing_away_from_the_cue_are_turned_to_it_and_others_kept(tracking):
    p = _bodies(tracking)
    cue, _ = _forward_np(tracking, p)
    wrong = np.array([0.0, 0.1, 0.3, 1.4, 1.5, 1.45, 1.4, 1.5, 1.4, 1.5])  # frames 3-9 face ~83 degrees away
    q = _turned(tracking, p, wrong)
    cue_noisy = cue.copy()
    cue_noisy[0] = -cue[0]  # one bad detection (180 degrees) among good ones
    cue_noisy[5] = np.nan  # and a frame without a cue
    out, log = correct_headings(tracking, q, cue_noisy)
    f, up = _forward_np(tracking, out)
    err = np.degrees(np.abs(heading_angles(f, up, cue)))
    assert (err[3:] < 8).all(), err  # turned (by the median of their neighbours' errors)
    np.testing.assert_array_equal(out.global_orient[:3], q.global_orient[:3])  # within 45 degrees (and the outlier): kept
    assert log["turned_frames"] == 7 and log["cue_frames"] == 9
    with torch.no_grad():  # turned about the pelvis: it stays where it was
        torch.testing.assert_close(tracking(out).joints[:, 0], tracking(q).joints[:, 0], atol=1e-5, rtol=0)
    same, log = correct_headings(tracking, p, np.full((10, 3), np.nan))
    assert same is p and log["turned_frames"] == 0


def test_heading_loss_is_a_hinge_past_the_tolerance_with_gradients(tracking):
    p = _bodies(tracking, t=3)
    cue, _ = _forward_np(tracking, p)
    cue_t = torch.as_tensor(cue)
    q = _turned(tracking, p, [np.deg2rad(10), np.deg2rad(40), np.deg2rad(90)])
    go = q.global_orient.clone().requires_grad_(True)
    j = tracking(BodyParams(go, q.body_pose, q.shape, q.transl, q.scale)).joints
    loss = heading_loss(j, cue_t, 25.0)
    per = [heading_loss(j[i : i + 1], cue_t[i : i + 1], 25.0).item() for i in range(3)]
    assert per[0] == 0 and 0 < per[1] < per[2]
    assert loss.item() == pytest.approx(np.mean(per), rel=1e-5)
    expect = np.cos(np.deg2rad(25)) - np.cos(np.deg2rad(90))
    assert per[2] == pytest.approx(expect, abs=0.02)
    loss.backward()
    assert go.grad[0].abs().max() == 0 and go.grad[2].abs().max() > 0
    with torch.no_grad():  # a small step against the gradient lowers it
        j2 = tracking(BodyParams(go - 0.05 * go.grad / go.grad.norm(), q.body_pose, q.shape, q.transl, q.scale)).joints
    assert heading_loss(j2, cue_t, 25.0) < loss
    assert heading_loss(j, torch.full((3, 3), float("nan")), 25.0).item() == 0


def test_sequence_landmarks_reads_a_prepared_sequence(tmp_path):
    from seq_fixture import write_seq

    root = write_seq(tmp_path / "s")
    t = 3
    arrays = {"image": np.zeros((t, 33, 4), np.float32), "world": np.ones((t, 33, 4), np.float32),
              "found": np.ones(t, bool), "R_world_to_cam": np.broadcast_to(np.eye(3), (t, 3, 3)),
              "t_hips_cam": np.zeros((t, 3))}  # fmt: skip
    (root / "pose").mkdir()
    np.savez(root / "pose" / "mediapipe.npz", **arrays, names=np.array(["x"] * 33))
    from intertrack.data import read_sequence

    got = sequence_landmarks(read_sequence(root), progress=False)  # no MediaPipe run: the file
    assert set(got) == set(arrays) and np.array_equal(got["world"], arrays["world"])


def test_a_body_fitted_facing_away_is_turned_and_kept_facing_the_cue(tracking):
    """Points of bodies facing one way, a fit facing 80 degrees away: the correction turns it, and the
    temporal optimisation with the heading term ends near the truth."""
    from intertrack.human.optimize import HumanOptConfig, optimize_human
    from intertrack.human.prior import GaussianPosePrior
    from intertrack.human.track import refine_fit
    from intertrack.ops.mesh import sample_surface

    a = _bodies(tracking, t=2, seed=3)  # a smooth motion (the acceleration term would fight random frames)
    w = torch.linspace(0, 1, 6)[:, None]
    p = BodyParams((1 - w) * a.global_orient[0] + w * a.global_orient[1],
                   ((1 - w) * a.body_pose[0].reshape(1, -1) + w * a.body_pose[1].reshape(1, -1)).reshape(6, -1, 3),
                   a.shape[:1].expand(6, -1).clone(), a.transl[:1].expand(6, -1).clone(), torch.ones(6))  # fmt: skip
    with torch.no_grad():
        v = tracking(p).vertices
    pts = sample_surface(v, tracking.faces, 2048, generator=torch.Generator().manual_seed(0)).points
    cue, _ = _forward_np(tracking, p)
    init = _turned(tracking, p, np.full(6, np.deg2rad(80)))
    fixed, log = correct_headings(tracking, init, cue)
    assert log["turned_frames"] == 6
    # what every method does after its per-frame fit (refine_fit): the same correction, then the optimisation
    res = refine_fit(tracking, pts, init, opt=HumanOptConfig(steps=30, silhouette_weight=0), heading_cue=cue,
                     prior=GaussianPosePrior.fit(tracking, samples=500))  # fmt: skip
    assert res.log["heading"] == log and set(res.log["optimisation"]) >= {"start", "end"} and res.timings["optimise"] > 0
    f, up = _forward_np(tracking, res.params)
    assert np.degrees(np.abs(heading_angles(f, up, cue))).max() < 10
    with torch.no_grad():
        assert (tracking(res.params).vertices - v).norm(dim=-1).mean() < 0.05
        assert torch.allclose(res.vertices, tracking(res.params).vertices)
    with pytest.raises(ValueError, match="heading cue has 5 frames"):
        optimize_human(tracking, pts, fixed, HumanOptConfig(steps=1), heading_cue=cue[:5])


def test_sequence_landmarks_runs_missed_frames_backwards(tmp_path, monkeypatch):
    """A sequence without ``pose/mediapipe.npz``: frames the pose model misses on the way forward are
    run again backwards from the next found frame, where a model that follows a found person finds
    them (the pose model stands in: it detects only from frame 3 of its input on)."""
    from intertrack.body import mediapipe_pose
    from intertrack.body.mediapipe_pose import PoseFrame
    from intertrack.data import read_sequence

    from seq_fixture import write_seq

    class Follower:
        """Finds the person in its 4th frame and follows them from then on; a new one each time."""

        def __init__(self, **kw):
            self.n, self.queue = 0, []

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

        def submit(self, rgb):
            self.n += 1
            lm = np.full((33, 5), 0.5, np.float32)
            lm[:, 0] = np.linspace(0.3, 0.7, 33)
            world = np.ones((33, 4), np.float32)
            world[:, :3] = np.random.default_rng(1).uniform(-0.5, 0.5, (33, 3))
            found = self.n >= 1 if getattr(self, "back", False) else self.n >= 4
            self.queue.append(PoseFrame(found, np.zeros(rgb.shape[:2], np.uint8), lm if found else lm * np.nan, world))

        def result(self):
            return self.queue.pop(0)

    made = []

    def factory(**kw):
        f = Follower(**kw)
        f.back = bool(made)  # the second worker is the backward pass: it finds the person at once
        made.append(f)
        return f

    monkeypatch.setattr(mediapipe_pose, "PoseWorker", factory)
    seq = read_sequence(write_seq(tmp_path / "s", t=6))
    got = sequence_landmarks(seq, progress=False)
    assert got["found"].all() and len(made) == 2
    assert made[1].n == 4  # frames 3, 2, 1, 0: the found frame first, then the missed ones backwards
