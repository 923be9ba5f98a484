import math

import pytest
import roma
import torch

from intertrack.ops import (
    axis_angle_to_matrix,
    chordal_mean,
    geodesic_distance,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    random_rotations,
    rotation_6d_to_matrix,
)

from conftest import assert_close, gradcheck


def test_6d_round_trip_and_convention(gen):
    R = random_rotations(20, generator=gen, dtype=torch.float64).reshape(4, 5, 3, 3)
    d6 = matrix_to_rotation_6d(R)
    assert d6.shape == (4, 5, 6)
    # Zhou et al.: the first two columns
    assert_close(d6[..., :3], R[..., :, 0])
    assert_close(d6[..., 3:], R[..., :, 1])
    assert_close(rotation_6d_to_matrix(d6), R)


def test_6d_decoding_is_gram_schmidt_reference(gen):
    d6 = torch.randn(7, 6, generator=gen, dtype=torch.float64)
    a1, a2 = d6[:, :3], d6[:, 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    ref = torch.stack([b1, b2, b3], dim=-1)
    assert_close(rotation_6d_to_matrix(d6), ref)
    gradcheck(rotation_6d_to_matrix, d6[:2])


def test_axis_angle_round_trip(gen):
    aa = torch.randn(10, 3, generator=gen, dtype=torch.float64)
    aa = aa / aa.norm(dim=-1, keepdim=True) * torch.rand(10, 1, generator=gen, dtype=torch.float64) * 3
    assert_close(matrix_to_axis_angle(axis_angle_to_matrix(aa)), aa)
    Rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert_close(Rz @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6, rtol=0)


def test_geodesic_distance_known_angle(gen):
    R = random_rotations(3, generator=gen, dtype=torch.float64)
    dR = axis_angle_to_matrix(torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64))
    assert_close(geodesic_distance(R, R @ dR), torch.full((3,), 0.5, dtype=torch.float64))


def test_chordal_mean(gen):
    R0 = random_rotations(1, generator=gen, dtype=torch.float64)[0]
    # symmetric perturbations about R0 average back to R0
    axis = torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64)
    Rs = torch.stack([R0 @ axis_angle_to_matrix(axis), R0 @ axis_angle_to_matrix(-axis)])
    assert_close(chordal_mean(Rs), R0)
    # matches the definition: the projection of the arithmetic mean onto SO(3)
    Rs = random_rotations(8, generator=gen, dtype=torch.float64).reshape(2, 4, 3, 3)
    ref = roma.special_procrustes(Rs.mean(1))
    assert_close(chordal_mean(Rs, dim=1), ref)
    w = torch.tensor([[1.0, 0, 0, 0], [0, 0, 1.0, 0]], dtype=torch.float64)
    assert_close(chordal_mean(Rs, w, dim=1), torch.stack([Rs[0, 0], Rs[1, 2]]))


def test_rotation_errors():
    with pytest.raises(ValueError, match="6"):
        rotation_6d_to_matrix(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="dim"):
        chordal_mean(torch.eye(3).expand(2, 3, 3), dim=-2)


def test_wrap_angle_matches_a_naive_loop_for_numpy_and_torch():
    import math

    import numpy as np

    from intertrack.ops import wrap_angle

    a = np.linspace(-20, 20, 401)

    def naive(x):
        while x >= math.pi:
            x -= 2 * math.pi
        while x < -math.pi:
            x += 2 * math.pi
        return x

    np.testing.assert_allclose(wrap_angle(a), [naive(x) for x in a], atol=1e-12)
    torch.testing.assert_close(wrap_angle(torch.as_tensor(a)), torch.as_tensor([naive(x) for x in a], dtype=torch.float64))
