"""BVH reading, forward kinematics, retargeting and the mocap layer."""

from pathlib import Path

import numpy as np
import pytest
import torch

from intertrack.body import load_body_model
from intertrack.synth.motion import mocap as M

TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Leg
  {
    OFFSET 0 -2 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 -3 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 0 0 0
0 0 0 90 0 0 0 0 90
"""

needs_bvh = pytest.mark.skipif(not M.BVH_DIR.is_dir(), reason="apt package assimp-testmodels not installed")


def test_read_bvh_and_forward_kinematics(tmp_path: Path):
    p = tmp_path / "tiny.bvh"
    p.write_text(TINY)
    clip = M.read_bvh(p)
    assert clip.names == ["Hips", "Leg", "Leg_end"] and clip.parents == [-1, 0, 1] and clip.fps == 2.0
    pos = M.bvh_joint_positions(clip)
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, 0, 3], [1, -3, 3]], atol=1e-12)
    # frame 1: the hips turn 90 deg about Z (the leg swings to +X), the leg 90 deg about X after it
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    Rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    knee = Rz @ [0, -2, 0]
    np.testing.assert_allclose(pos[1, 1], knee, atol=1e-12)
    np.testing.assert_allclose(pos[1, 2], knee + Rz @ Rx @ [0, -3, 0], atol=1e-12)


def test_read_bvh_errors(tmp_path: Path):
    bad = tmp_path / "bad.bvh"
    bad.write_text("hello")
    with pytest.raises(ValueError, match="not a BVH"):
        M.read_bvh(bad)
    bad.write_text(TINY.replace("1 2 3 0 0 0 0 0 0\n", ""))
    with pytest.raises(ValueError, match="malformed"):
        M.read_bvh(bad)
    with pytest.raises(FileNotFoundError, match="assimp-testmodels"):
        M.find_bvh_files(tmp_path / "empty")


@needs_bvh
def test_retargeting_matches_bone_directions():
    model = load_body_model("anny", topology="tracking")
    clip = M.read_bvh(M.BVH_DIR / "01_01.bvh")
    clip.motion = clip.motion[:240]  # 2 s at 120 fps: 30 frames at 15 fps
    r = M.retarget(model, clip, steps=200)
    assert r.body_pose.shape == (30, model.num_pose_joints, 3) and r.global_orient.shape == (30, 3)
    assert r.direction_error_deg < 3.0
    # the pelvis path is in metres, at a standing person's hip height
    assert 0.6 < float(r.transl[:, 1].median()) < 1.2
    # bone lengths of the mocap skeleton are constant: the forward kinematics is rigid
    pos = M.bvh_joint_positions(clip)
    i, j = clip.names.index("LeftUpLeg"), clip.names.index("LeftLeg")
    length = np.linalg.norm(pos[:, j] - pos[:, i], axis=-1)
    assert np.ptp(length) < 1e-9


def test_packaged_library_and_layer():
    model = load_body_model("anny", topology="tracking")
    lib = M.load_library(M.PACKAGED)
    assert {c.name for c in lib} == {"01_01", "01_03", "Boxing_Toes"}
    for c in lib:
        assert c.body_pose.shape[1:] == (model.num_pose_joints, 3) and c.fps == 15.0
        assert c.direction_error_deg < 2.0
    T = 32
    windows = [M.calm_windows(c, T) for c in lib]
    assert sum(len(w) for w in windows) > 10
    for c, w in zip(lib, windows, strict=True):  # calm: the pelvis stays within a few tens of cm over a window
        for s in w[:: max(1, len(w) // 5)]:
            travel = np.linalg.norm(np.ptp(c.transl[s : s + T, [0, 2]].numpy(), axis=0))
            assert travel < 2 * M.CALM_RADIUS
    layer, info = M.mocap_layer(model, lib, T, np.random.default_rng(0), ["neck", "spine"])
    again, info2 = M.mocap_layer(model, lib, T, np.random.default_rng(0), ["neck", "spine"])
    assert torch.equal(layer, again) and info == info2
    assert info["clip"] in {c.name for c in lib} and info["credit"]
    assert layer.shape == (T, model.num_pose_joints, 3, 3)
    targets = model._pose_targets()
    on = sorted(set(targets["neck"]) | set(targets["spine"]))
    off = [i for i in range(model.num_pose_joints) if i not in on]
    assert torch.equal(layer[:, off], torch.eye(3).expand(T, len(off), 3, 3))
    angle = torch.rad2deg(torch.acos(((layer[:, on].diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert 0.5 < float(angle.max()) < 60  # real motion: visible, not wild
    # nothing to layer: identity and no record
    ident, none = M.mocap_layer(model, [], T, np.random.default_rng(0), ["neck"])
    assert none == {} and torch.equal(ident, torch.eye(3).expand_as(ident))
