import math

import numpy as np
import pytest
import torch

from intertrack.eval import (
    PROTOCOLS,
    Part,
    evaluate_protocols,
    evaluate_sequence,
    fscore,
    rotation_error,
)
from intertrack.ops import axis_angle_to_matrix, random_rotations


def test_fscore_known_cases():
    gt = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    r = fscore(torch.tensor([[0.0, 0, 0], [5, 0, 0]]), gt, 0.1)
    assert (r.precision.item(), r.recall.item(), r.fscore.item()) == (0.5, 0.5, 0.5)
    r = fscore(torch.tensor([[0.0, 0, 0]]), gt, 0.1)
    assert r.precision.item() == 1.0 and r.recall.item() == 0.5 and r.fscore.item() == pytest.approx(2 / 3)
    assert fscore(gt, gt, 0.01).fscore.item() == 1.0
    assert fscore(gt + 1.0, gt + 10.0, 0.01).fscore.item() == 0.0  # no NaN when nothing matches
    multi = fscore(gt[None].expand(3, -1, -1), gt[None] + torch.tensor([0.05, 0, 0]), [0.01, 0.1])
    assert multi.fscore.shape == (3, 2) and torch.equal(multi.fscore[0], torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="positive"):
        fscore(gt, gt, 0.0)


def test_rotation_error():
    v = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 0, 0.5], [0, 0, -0.5]])  # symmetric under 180 deg about y
    R = torch.eye(3)
    assert rotation_error(R, R, v).item() == 0
    R180 = axis_angle_to_matrix(torch.tensor([0.0, math.pi, 0.0]))
    assert rotation_error(R180, R, v).item() == pytest.approx(100 * (2 + 2 + 1 + 1) / 4, rel=1e-5)
    assert rotation_error(R180, R, v, kind="chamfer").item() == pytest.approx(0.0, abs=1e-4)
    Rb = random_rotations(5, generator=torch.Generator().manual_seed(0))
    assert rotation_error(Rb, Rb, v).shape == (5,)
    with pytest.raises(ValueError, match="kind"):
        rotation_error(R, R, v, kind="l1")


def _seq(t=6, nh=400, no=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(t, nh, 3, generator=g, dtype=torch.float64) * torch.tensor([0.2, 0.8, 0.15], dtype=torch.float64)
    o = torch.randn(t, no, 3, generator=g, dtype=torch.float64) * 0.2 + torch.tensor([0.4, 0.0, 0.1], dtype=torch.float64)
    off = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    return h + off, o + off


def _sim(x, s, R, t):
    return s * x @ R.T + t


@pytest.mark.parametrize("protocol", ["normalized", "procrustes-frame", "procrustes-window", "metric"])
def test_perfect_prediction_scores_one(protocol):
    h, o = _seq()
    sc = evaluate_sequence(Part(h), Part(o), Part(h), Part(o), protocol=protocol, corresponding=True)
    for part in ("human", "object", "combined"):
        assert sc.mean[part]["fscore@0.01"] == pytest.approx(1.0)
        assert sc.mean[part]["chamfer"] == pytest.approx(0.0, abs=1e-6)
    assert sc.per_frame["human"]["fscore@0.01"].shape == (6,)
    assert sc.to_json()["num_frames"] == 6


def test_normalized_uses_gt_centre_and_scale():
    h, o = _seq()
    ph, po = h + 0.01, o - 0.02
    a = evaluate_sequence(Part(ph), Part(po), Part(h), Part(o))
    # moving everything (pred and GT) by one similarity leaves the normalised scores unchanged
    R = axis_angle_to_matrix(torch.tensor([0.1, 0.5, -0.2], dtype=torch.float64))
    t = torch.tensor([1.0, -2.0, 5.0], dtype=torch.float64)
    f = lambda x: _sim(x, 2.5, R, t)  # noqa: E731
    b = evaluate_sequence(Part(f(ph)), Part(f(po)), Part(f(h)), Part(f(o)))
    for part in ("human", "object", "combined"):
        for k, v in a.mean[part].items():
            assert b.mean[part][k] == pytest.approx(v, abs=1e-9)
    # the normalising size (2x the max radius) is over 1 m here, so the normalised threshold is
    # looser than 1 cm in metres
    m = evaluate_sequence(Part(ph), Part(po), Part(h), Part(o), protocol="metric")
    assert a.mean["human"]["fscore@0.01"] > m.mean["human"]["fscore@0.01"] + 0.3


def test_procrustes_frame_undoes_per_frame_similarities():
    h, o = _seq()
    ph, po = h.clone(), o.clone()
    g = torch.Generator().manual_seed(1)
    Rs = random_rotations(6, generator=g, dtype=torch.float64)
    for i in range(6):
        ph[i] = _sim(h[i], 1.3, Rs[i], torch.tensor([0.5, 0.0, 1.0], dtype=torch.float64) * i)
        po[i] = _sim(o[i], 1.3, Rs[i], torch.tensor([0.5, 0.0, 1.0], dtype=torch.float64) * i)
    corr = evaluate_sequence(Part(ph), Part(po), Part(h), Part(o), protocol="procrustes-frame", corresponding=True)
    assert corr.mean["combined"]["fscore@0.005"] == pytest.approx(1.0)
    metric = evaluate_sequence(Part(ph), Part(po), Part(h), Part(o), protocol="metric")
    assert metric.mean["combined"]["fscore@0.01"] < 0.2
    window = evaluate_sequence(Part(ph), Part(po), Part(h), Part(o), protocol="procrustes-window", corresponding=True)
    assert window.mean["combined"]["fscore@0.01"] < 0.5  # one similarity cannot undo six


def test_procrustes_without_correspondence_uses_icp():
    h, o = _seq(t=2)
    R = axis_angle_to_matrix(torch.tensor([0.0, 0.15, 0.05], dtype=torch.float64))
    c = torch.cat([h, o], 1).mean(1, keepdim=True)
    ph = _sim(h - c, 1.1, R, torch.zeros(3, dtype=torch.float64)) + c + 0.05
    po = _sim(o - c, 1.1, R, torch.zeros(3, dtype=torch.float64)) + c + 0.05
    perm = torch.randperm(ph.shape[1], generator=torch.Generator().manual_seed(0))
    sc = evaluate_sequence(Part(ph[:, perm]), Part(po), Part(h), Part(o), protocol="procrustes-frame")
    assert sc.mean["combined"]["fscore@0.01"] > 0.95
    window = evaluate_sequence(Part(ph[:, perm]), Part(po), Part(h), Part(o), protocol="procrustes-window")
    assert window.mean["combined"]["fscore@0.01"] > 0.95


def test_meshes_are_sampled(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    v = torch.tensor(box.vertices)[None].repeat(3, 1, 1) + torch.tensor([0.0, 0, 3])
    f = torch.tensor(box.faces)
    h, _ = _seq(t=3)
    sc = evaluate_sequence(Part(h), Part(v, f), Part(h), Part(v, f), num_samples=4000)
    assert sc.mean["object"]["fscore@0.02"] > 0.99  # two independent samplings of one surface


def test_errors():
    h, o = _seq()
    with pytest.raises(ValueError, match="unknown protocol"):
        evaluate_sequence(Part(h), Part(o), Part(h), Part(o), protocol="icp")
    with pytest.raises(ValueError, match="frames"):
        evaluate_sequence(Part(h[:3]), Part(o), Part(h), Part(o))
    with pytest.raises(ValueError, match="same shapes"):
        evaluate_sequence(Part(h[:, :10]), Part(o), Part(h), Part(o), corresponding=True)
    bad = h.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        Part(bad)
    with pytest.raises(ValueError, match="T, V, 3"):
        Part(h[0])


def test_sequence_scores_report_precision_and_recall():
    """A prediction that is half the GT (and nothing else) has precision 1 and recall about 1/2 per
    part, and each frame's F-score is their harmonic mean."""
    h, o = _seq(nh=2000, no=2000)
    sc = evaluate_sequence(Part(h[:, :1000]), Part(o[:, :1000]), Part(h), Part(o), protocol="metric",
                           num_samples=2000, thresholds=(1e-6,))  # fmt: skip
    for part in ("human", "object", "combined"):
        m = sc.per_frame[part]
        p, r, f = m["precision@1e-06"], m["recall@1e-06"], m["fscore@1e-06"]
        assert (p == 1.0).all() and 0.4 < r.mean() < 0.6
        assert f == pytest.approx(2 * p * r / (p + r))


def _dense_protocol_scores(ph, po, gh, go, protocol, thr):
    """The scores of the samples (T, n, 3) of one protocol from dense distance matrices, the
    combined part as the union, normalized by scaling every point set: the naive reference."""
    if protocol == "normalized":
        allp = torch.cat([gh, go], 1)
        c = allp.mean(1, keepdim=True)
        s = 2 * (allp - c).norm(dim=-1).amax(1)[:, None, None]
        ph, po, gh, go = ((x - c) / s for x in (ph, po, gh, go))
    out = {}
    for part, p, g in [("human", ph, gh), ("object", po, go), ("combined", torch.cat([ph, po], 1), torch.cat([gh, go], 1))]:
        d = torch.cdist(p, g)
        d_pg, d_gp = d.amin(2), d.amin(1)
        out[part] = {"precision": (d_pg < thr).double().mean(1), "recall": (d_gp < thr).double().mean(1),
                     "chamfer": d_pg.mean(1) + d_gp.mean(1)}  # fmt: skip
    return out


def test_evaluate_protocols_equals_each_protocol_alone_and_a_dense_reference():
    """All four protocols at once (samples drawn once, metric's search shared with normalized, the
    combined part from the parts' searches) score as each does on its own, and as dense distances
    of the same samples do."""
    h, o = _seq(t=4, nh=700, no=500)
    g = torch.Generator().manual_seed(3)
    ph = h + 0.01 * torch.randn(h.shape, generator=g, dtype=torch.float64)
    po = o + torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64) + 0.01 * torch.randn(o.shape, generator=g, dtype=torch.float64)
    pred_h, pred_o = Part(ph[:, :600]), Part(po[:, :450])  # fewer points than the samples: drawn with replacement
    together = evaluate_protocols(pred_h, pred_o, Part(h), Part(o), num_samples=800)
    assert tuple(together) == PROTOCOLS
    for protocol in PROTOCOLS:
        alone = evaluate_sequence(pred_h, pred_o, Part(h), Part(o), protocol=protocol, num_samples=800)
        for part in ("human", "object", "combined"):
            for k, v in alone.per_frame[part].items():
                np.testing.assert_allclose(together[protocol].per_frame[part][k], v, rtol=1e-12, atol=1e-15)
    # the dense reference on the same samples (drawn as evaluate_protocols draws them)
    gen = torch.Generator().manual_seed(0)
    gh, go, sh, so = (p.samples(800, gen) for p in (Part(h), Part(o), pred_h, pred_o))
    for protocol in ("normalized", "metric"):
        ref = _dense_protocol_scores(sh, so, gh, go, protocol, 0.01)
        scale = 1.0 if protocol == "normalized" else 100.0
        for part in ("human", "object", "combined"):
            m = together[protocol].per_frame[part]
            np.testing.assert_allclose(m["precision@0.01"], ref[part]["precision"].numpy())
            np.testing.assert_allclose(m["recall@0.01"], ref[part]["recall"].numpy())
            np.testing.assert_allclose(m["chamfer"], scale * ref[part]["chamfer"].numpy(), rtol=1e-10)
    assert 0.05 < together["metric"].mean["combined"]["fscore@0.01"] < 0.95  # neither trivial nor perfect
    with pytest.raises(ValueError, match="unknown protocol"):
        evaluate_protocols(pred_h, pred_o, Part(h), Part(o), protocols=("metric", "icp"))
