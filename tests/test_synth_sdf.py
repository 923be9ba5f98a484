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


def test_nearest_index_within_max_distance():
    """The bounded search returns the unbounded one's nearest sample for every point near the surface
    or inside the object (however deep), and -1 only for points outside and farther than the bound."""
    import trimesh

    sdf = ObjectSDF(trimesh.creation.box(extents=(1.0, 1.0, 1.0)), num_samples=20_000, seed=0)
    q = torch.tensor([[0.53, 0.0, 0.1],  # 3 cm outside
                      [0.9, 0.2, 0.0],  # 40 cm outside
                      [0.0, 0.0, 0.0],  # 50 cm deep inside
                      [0.3, -0.1, 0.2],  # 20 cm inside
                      [0.0, 0.0, -2.0]])  # far away, outside the voxel grid  # fmt: skip
    full = sdf.nearest_index(q)
    bounded = sdf.nearest_index(q, max_distance=0.1)
    assert torch.equal(bounded[[0, 2, 3]], full[[0, 2, 3]])
    assert bounded[1] == -1 and bounded[4] == -1
    assert torch.equal(sdf.nearest_index(q[None], max_distance=10.0)[0], full)  # any leading shape


def test_project_out_pushes_skin_out_of_a_box_and_leaves_the_rest():
    import numpy as np
    import trimesh

    from intertrack.synth.motion.sdf import ObjectSDF
    from intertrack.synth.motion.solve import project_out

    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4))  # centred at the origin: faces at +-0.2
    sdf = ObjectSDF(box, num_samples=40_000, seed=0)
    t_frames = 9
    R = np.repeat(np.eye(3)[None], t_frames, 0)
    t = np.zeros((t_frames, 3))
    depth = np.zeros(t_frames)
    depth[4] = 0.03  # one vertex presses 3 cm into the +x face on the middle frame only
    inside = np.stack([np.array([0.2 - d, 0.0, 0.0]) for d in depth])
    far = np.tile(np.array([1.0, 0.5, 0.0]), (t_frames, 1))  # far from the box: never moved
    near = np.tile(np.array([0.202, 0.1, 0.0]), (t_frames, 1))  # just outside: never moved
    v = np.stack([inside, far, near], axis=1)
    out, dist = project_out(v, R, t, sdf, fps=15.0)
    np.testing.assert_allclose(out[:, 1:], v[:, 1:])
    assert out[4, 0, 0] >= 0.2 - 0.003 - 0.002  # out to within the tolerance of the surface (sample spacing)
    assert out[4, 0, 0] - v[4, 0, 0] > 0.02
    # the push is smooth in time: the neighbours move out too, by less than the pressed frame, and
    # nothing moves inwards
    assert (out[:, 0, 0] >= v[:, 0, 0] - 1e-9).all()
    assert out[3, 0, 0] - v[3, 0, 0] > 0 and out[3, 0, 0] - v[3, 0, 0] <= out[4, 0, 0] - v[4, 0, 0] + 1e-9
    assert dist.shape == (t_frames, 3)
