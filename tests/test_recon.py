import numpy as np
import pytest
import torch

from intertrack.data import read_sequence
from intertrack.ops.knn import nearest
from intertrack.recon import PointCorruption, corrupt_points
from intertrack.recon.noisy_gt import NoisyGTConfig, _occluded, noisy_gt_points
from intertrack.recon.points import PointsSeq

from seq_fixture import write_seq


def test_corruption_keeps_count_noise_scale_and_holes():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(4, 2000, 3, generator=g, dtype=torch.float64)
    pts = pts / pts.norm(dim=-1, keepdim=True)  # unit sphere: radius 1
    out = corrupt_points(pts, PointCorruption(noise=0.01, holes=0), generator=g)
    assert out.shape == pts.shape
    d = nearest(out, pts).dists
    assert 0.005 < d.mean() < 0.03  # noise of ~1% of the radius
    holes = corrupt_points(pts, PointCorruption(noise=0.0, holes=1, hole_prob=1.0, hole_radius=(0.5, 0.5)), generator=g)
    # a hole of radius 0.5: some GT points are far from every output point
    far = nearest(pts, holes).dists.amax(-1)
    assert (far > 0.3).all()
    # every output point is on the sphere (copies of kept points, no noise)
    torch.testing.assert_close(holes.norm(dim=-1), torch.ones(4, 2000, dtype=torch.float64))


def test_corruption_deterministic_and_errors():
    pts = torch.randn(2, 100, 3)
    a = corrupt_points(pts, PointCorruption(), generator=torch.Generator().manual_seed(3))
    b = corrupt_points(pts, PointCorruption(), generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    with pytest.raises(ValueError):
        PointCorruption(noise=-1)
    with pytest.raises(ValueError):
        corrupt_points(torch.zeros(10, 3), PointCorruption())


def test_occlusion_test_uses_full_minus_visible():
    K = np.array([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    full = np.zeros((10, 10), bool)
    full[:, :] = True
    vis = np.zeros((10, 10), bool)
    vis[:, :5] = True
    pts = np.array([[-0.3, 0, 1.0], [0.3, 0, 1.0], [5.0, 0, 1.0]])  # left visible, right occluded, outside
    assert _occluded(pts, K, full, vis).tolist() == [False, True, False]


def test_noisy_gt_from_sequence(tmp_path):
    seq = read_sequence(write_seq(tmp_path / "s", t=3))
    exact = noisy_gt_points(seq, NoisyGTConfig(num_points=500, severity=0.0))
    assert exact.human_points.shape == (3, 500, 3) and exact.source == "noisy-gt"
    v = seq.gt_human().vertices[:, :3]  # the fixture's body is one triangle
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # severity 0: the samples lie on the GT surface
    off_plane = np.abs(np.einsum("tnk,tk->tn", exact.human_points - v[:, None, 0], n))
    assert off_plane.max() < 1e-4
    noisy = noisy_gt_points(seq, NoisyGTConfig(num_points=500))
    again = noisy_gt_points(seq, NoisyGTConfig(num_points=500))
    np.testing.assert_array_equal(noisy.human_points, again.human_points)
    assert not np.allclose(noisy.human_points, exact.human_points)
    path = noisy.save(tmp_path / "run" / "points.npz")
    back = PointsSeq.load(path)
    np.testing.assert_array_equal(back.object_points, noisy.object_points)
    assert back.info["config"]["num_points"] == 500


def test_noisy_gt_errors(tmp_path):
    with pytest.raises(ValueError):
        NoisyGTConfig(occluded_missing=0.8, occluded_wrong=0.5)
    seq = read_sequence(write_seq(tmp_path / "s", t=2))
    (seq.root / "gt" / "object.npz").unlink()
    with pytest.raises(FileNotFoundError, match="noisy-gt needs"):
        noisy_gt_points(read_sequence(seq.root, validate=False))
    with pytest.raises(ValueError, match="frames"):
        PointsSeq(np.zeros((2, 5, 3)), np.zeros((3, 5, 3)), "x")


def test_frame_indices_and_the_nearest_valid_copy():
    from intertrack.recon.points import copy_nearest_valid, frame_indices

    assert frame_indices(None, 3) == [0, 1, 2] and frame_indices([2, np.int64(0)], 3) == [2, 0]
    for bad in ([], [3], [-1, 0]):
        with pytest.raises(ValueError, match=r"non-empty list of indices in \[0, 3\)"):
            frame_indices(bad, 3)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 4, 3)), rng.normal(size=7)
    valid, empty = [1, 5], [0, 2, 3, 4, 6]
    want_a, want_b = a.copy(), b.copy()
    for i, j in zip(empty, [1, 1, 1, 5, 5], strict=True):  # by hand: 3 is as near 1 as 5, the earlier wins
        want_a[i], want_b[i] = a[j], b[j]
    copy_nearest_valid(valid, empty, a, b)
    np.testing.assert_array_equal(a, want_a)
    np.testing.assert_array_equal(b, want_b)
