import numpy as np
import torch

from intertrack.synth.motion.sdf import ObjectSDF
from intertrack.synth.objects.procedural import procedural_instance


def test_sdf_sign_and_distance_on_a_box():
    m = procedural_instance("box", 1).mesh
    sdf = ObjectSDF(m)
    q = torch.tensor(np.random.default_rng(0).uniform(m.bounds[0] - 0.05, m.bounds[1] + 0.05, (5000, 3)), dtype=torch.float32)
    d, sd, n = sdf(q)
    half = torch.tensor(m.extents / 2, dtype=torch.float32)
    inside = (q.abs() < half).all(-1)
    assert ((sd < 0) == inside).float().mean() > 0.998
    # exact box distance outside
    out = (q.abs() - half).clamp_min(0).norm(dim=-1)
    sel = out > 0.01
    assert (d[sel] - out[sel]).abs().max() < 0.01
    assert n.shape == (5000, 3)


def test_sdf_hollow_bin_is_not_filled():
    m = procedural_instance("trashbin", 2).mesh
    sdf = ObjectSDF(m)
    centre_inside_bin = torch.tensor([[0.0, 0.0, 0.0]])  # the bin's inner void (open at the top)
    _, sd, _ = sdf(centre_inside_bin)
    assert sd.item() > 0


def test_sdf_is_differentiable():
    m = procedural_instance("ball", 0).mesh
    sdf = ObjectSDF(m)
    q = torch.tensor([[0.3, 0.0, 0.0]], requires_grad=True)
    _, sd, _ = sdf(q)
    sd.sum().backward()
    assert q.grad[0, 0] > 0.9  # moving away along +x increases the distance
