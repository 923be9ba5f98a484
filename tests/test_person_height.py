"""A known person height (``--person-height``): the body's standing height, the scene scaled about
the camera (projections unchanged), and the tracker's stages after the human one."""

import json

import numpy as np
import pytest
import torch

from intertrack.body import load_body_model
from intertrack.data.result import TrackResult
from intertrack.human.stage import (
    anny_height,
    full_mesh,
    image_size_ratio,
    rescale_to_height,
    tracked_height,
)
from intertrack.pipeline import run_track
from intertrack.recon.points import PointsSeq
from test_track import _cfg, _spy_stages

from seq_fixture import tiny_track_weights, write_seq


def _project(v: np.ndarray) -> np.ndarray:
    return v[..., :2] / v[..., 2:]


def test_standing_height_is_the_rest_mesh_extent_times_scale():
    body = load_body_model("anny", topology="tracking")
    rest = body(body.rest_params(1)).vertices[0].detach().numpy()
    h = body.standing_height(body.mean_shape(1))
    assert h.shape == (1,) and np.isclose(float(h[0]), np.ptp(rest[:, 1]), rtol=1e-6)
    assert 1.4 < float(h[0]) < 2.0  # an adult
    shapes = body.mean_shape(2).clone()
    shapes[1] += 0.5  # another shape, another height
    two = body.standing_height(shapes, torch.tensor([1.0, 2.0]))
    one = body.standing_height(shapes[1:])
    assert np.isclose(float(two[1]), 2 * float(one[0]), rtol=1e-6) and not np.isclose(float(two[0]), float(two[1]))


def _tracked_arrays(t: int = 4) -> dict[str, np.ndarray]:
    """The human stage's arrays of a body (tracking topology) walking 3-4 m in front of the camera."""
    body = load_body_model("anny", topology="tracking")
    p = body.rest_params(t)
    p.transl = torch.tensor([[0.1 * i, 0.2, 3.0 + 0.3 * i] for i in range(t)], dtype=body.dtype)
    p.scale = torch.full((t,), 0.93, dtype=body.dtype)
    arrays = p.to_numpy("param_")
    arrays["vertices_tracking"] = body(p).vertices.detach().numpy().astype(np.float32)
    arrays["faces_tracking"] = body.faces.numpy()
    return arrays


def test_rescale_to_height_sets_the_height_and_keeps_every_projection():
    a = _tracked_arrays()
    h0 = tracked_height(a)
    assert np.isclose(h0, anny_height(a["param_shape"], a["param_scale"]))
    b, k = rescale_to_height(a, 1.82)
    assert np.isclose(k, 1.82 / h0) and np.isclose(tracked_height(b), 1.82, rtol=1e-5)
    assert float(b["scene_scale"]) == pytest.approx(k) and float(b["person_height"]) == pytest.approx(1.82)
    np.testing.assert_allclose(_project(b["vertices_tracking"]), _project(a["vertices_tracking"]), atol=1e-6)
    np.testing.assert_allclose(b["vertices_tracking"][..., 2], a["vertices_tracking"][..., 2] * k, rtol=1e-5)
    # the parameters still give the vertices: scale * M(pose, shape) + transl, both times k
    from intertrack.structures.body import BodyParams

    body = load_body_model("anny", topology="tracking")
    v = body(BodyParams.from_numpy(b, "param_")).vertices.detach().numpy()
    np.testing.assert_allclose(v, b["vertices_tracking"], atol=1e-5)
    np.testing.assert_array_equal(b["param_body_pose"], a["param_body_pose"])  # pose and shape untouched
    for bad in (0.0, -1.7, 170.0):
        with pytest.raises(ValueError, match="metres"):
            rescale_to_height(a, bad)
    with pytest.raises(ValueError, match="no body parameters"):
        rescale_to_height({"vertices_tracking": a["vertices_tracking"]}, 1.7)


def _box_masks(vertices: np.ndarray, K: np.ndarray, grow: float, size=(240, 320)) -> np.ndarray:
    """Per frame a filled rectangle: the projected vertices' bounding box grown ``grow`` times about its centre."""
    masks = np.zeros((len(vertices), *size), bool)
    for m, v in zip(masks, vertices, strict=True):
        uv = (v @ K.T)[:, :2] / v[:, 2:]
        c, half = (uv.min(0) + uv.max(0)) / 2, (uv.max(0) - uv.min(0)) / 2 * grow
        x0, y0 = np.round(c - half).astype(int)
        x1, y1 = np.round(c + half).astype(int)
        m[y0:y1, x0:x1] = True
    return masks


def test_the_image_size_correction_puts_the_body_where_a_person_that_tall_fills_the_mask():
    a = _tracked_arrays()
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    v = full_mesh(a)[0]
    masks = _box_masks(v, K, 1.25)  # the person looks 25% larger than the tracked body
    assert image_size_ratio(v, K, masks) == pytest.approx(0.8, rel=0.02)
    masks[0] = False  # an empty frame does not count
    masks[1, :] = False
    masks[1, 100:103, 100:103] = True  # nor a frame with a few pixels
    assert image_size_ratio(v, K, masks) == pytest.approx(0.8, rel=0.02)
    assert image_size_ratio(v, K, np.zeros_like(masks)) == 1.0
    b, k = rescale_to_height(a, 1.82, K=K, human_masks=masks)
    assert k == pytest.approx(1.82 / tracked_height(a) * float(b["image_size_ratio"]))
    assert tracked_height(b) == pytest.approx(1.82 * float(b["image_size_ratio"]), rel=1e-5)
    with pytest.raises(ValueError, match="need K"):
        rescale_to_height(a, 1.82, human_masks=masks)


def test_points_scaled_about_the_camera():
    rng = np.random.default_rng(0)
    shift = np.array([0.0, 0.0, 3.0])
    hp, op = rng.normal(size=(2, 50, 3)) + shift, rng.normal(size=(2, 40, 3)) + shift
    p = PointsSeq(hp, op, "hdm", {"x": 1})
    q = p.scaled(1.1).scaled(0.5)
    np.testing.assert_allclose(_project(q.human_points), _project(p.human_points), atol=1e-5)
    np.testing.assert_allclose(q.object_points, p.object_points * 0.55, rtol=1e-5)
    assert q.info == {"x": 1, "scene_scale": pytest.approx(0.55)} and q.source == "hdm"
    with pytest.raises(ValueError, match="> 0"):
        p.scaled(0.0)


def test_track_with_a_known_height_keeps_the_human_stage_and_scales_the_rest(tmp_path, monkeypatch):
    weights = tiny_track_weights(tmp_path / "weights")
    seq = write_seq(tmp_path / "seq", t=3)
    run = tmp_path / "run"
    m0 = run_track(seq, run, _cfg(weights, overlay=False, recording=False))
    before = TrackResult.load(run / "result.npz")
    calls = _spy_stages(monkeypatch)
    metrics = run_track(seq, run, _cfg(weights, overlay=False, recording=False, person_height=1.75))
    monkeypatch.undo()
    assert calls == ["object", "joint"]  # the human stage's cache is kept
    res = TrackResult.load(run / "result.npz")
    k = metrics["person_height"]["scene_scale"]
    assert abs(k - 1) > 0.1, k  # (the untrained CorrAE gives a body far from 1.75 m: the checks below can tell)
    assert metrics["person_height"]["height_m"] == pytest.approx(1.75)
    assert json.loads((run / "metrics.json").read_text())["person_height"]["scene_scale"] == pytest.approx(k)
    ratio = metrics["person_height"]["image_size_ratio"]
    assert 0.3 < ratio < 3 and ratio != 1.0  # the body against the fixture's disc masks
    assert anny_height(res.params["shape"], res.params["scale"]) == pytest.approx(1.75 * ratio, rel=1e-4)
    # the body is the one of the run without the height, scaled about the camera (the joint stage
    # refines the pose of both, from the same start)
    assert np.isclose(np.median(res.human_vertices[..., 2] / before.human_vertices[..., 2]), k, rtol=0.05)
    # the object came along (its canonical points are made from the scaled ones; the untrained
    # models' k is large, where the object stage's few absolute constants show: 15%)
    dist = [np.median(np.linalg.norm(r.object_points_cam(), axis=-1)) for r in (res, before)]
    assert np.isclose(dist[0] / dist[1], k, rtol=0.15)
    # the input columns still score the recon as it was
    assert metrics["input_points"] == m0["input_points"] and "person_height" not in m0
    # GT without Anny body parameters: no GT height
    with pytest.raises(ValueError, match="needs Anny GT body parameters"):
        run_track(seq, run, _cfg(weights, overlay=False, recording=False, person_height="gt"))


def test_population_height_is_the_geometric_mean_of_the_adults_the_model_draws():
    body = load_body_model("anny")
    mean, sd = body.population_height(samples=300)
    assert body.population_height(samples=300) == (mean, sd)  # cached, and the same draw
    # a naive reference: each drawn adult posed at rest alone, its height the vertical extent
    shapes = body.random_shape(300, generator=torch.Generator().manual_seed(0))
    heights = []
    for s in shapes[:: 10]:
        p = body.rest_params(1)
        p.shape = s[None]
        with torch.no_grad():
            y = body(p).vertices[0, :, 1].double().numpy()
        heights.append(y.max() - y.min())
    every_tenth = body.standing_height(shapes[::10]).double().numpy()
    np.testing.assert_allclose(every_tenth, heights, rtol=1e-6)
    logs = np.log(body.standing_height(shapes).double().numpy())
    assert mean == pytest.approx(np.exp(logs.mean()), rel=1e-9) and sd == pytest.approx(logs.std(ddof=1), rel=1e-9)
    assert 1.6 < mean < 1.78 and 0.03 < sd < 0.1  # adults: WHO statistics through Anny's calibration


def test_a_weighted_height_moves_the_scene_part_of_the_way():
    a = _tracked_arrays()
    full, k1 = rescale_to_height(a, 1.82)
    half, k = rescale_to_height(a, 1.82, weight=0.5)
    assert k == pytest.approx(k1**0.5) and float(half["height_weight"]) == 0.5 and float(full["height_weight"]) == 1.0
    assert tracked_height(half) == pytest.approx(tracked_height(a) * k1**0.5, rel=1e-5)
    np.testing.assert_allclose(_project(half["vertices_tracking"]), _project(a["vertices_tracking"]), atol=1e-6)
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="weight"):
            rescale_to_height(a, 1.82, weight=bad)


def test_a_learned_depth_takes_the_population_height_prior(tmp_path):
    from intertrack.data.sequence import read_sequence
    from intertrack.outputs import depth_source
    from intertrack.pipeline import TrackConfig, person_height_and_weight, with_source_defaults
    from intertrack.recon.depthmaps import DepthMapsConfig

    weights = tiny_track_weights(tmp_path / "weights")
    seq = write_seq(tmp_path / "seq", t=3)
    s = read_sequence(seq)
    pop = load_body_model("anny").population_height()[0]
    from intertrack.pipeline import ANNY_POPULATION_HEIGHT

    assert ANNY_POPULATION_HEIGHT == pytest.approx(pop, rel=1e-6)  # the kept constant is the model's number
    # which depth takes the prior: a learned one without a given height, at the configured weight or
    # the source's (DEFAULT_HEIGHT_PRIOR_WEIGHT: HDM's 0.5, the depth maps' 0)
    assert person_height_and_weight(TrackConfig(recon="hdm"), s) == (pytest.approx(pop), 0.5)
    assert person_height_and_weight(TrackConfig(), s) is None
    assert person_height_and_weight(TrackConfig(height_prior_weight=0.5), s) == (pytest.approx(pop), 0.5)
    assert with_source_defaults(TrackConfig()).height_prior_weight == 0.0
    assert with_source_defaults(TrackConfig(recon="hdm")).height_prior_weight == 0.5
    assert with_source_defaults(TrackConfig(recon="noisy-gt")).height_prior_weight == 0.0
    assert with_source_defaults(TrackConfig(height_prior_weight=0.25)).height_prior_weight == 0.25
    assert person_height_and_weight(TrackConfig(recon="hdm", height_prior_weight=0.3), s) == (pytest.approx(pop), 0.3)
    assert person_height_and_weight(TrackConfig(height_prior_weight=0.0), s) is None
    assert person_height_and_weight(TrackConfig(depthmaps=DepthMapsConfig(depth="gt")), s) is None
    assert person_height_and_weight(TrackConfig(recon="noisy-gt"), s) is None
    assert person_height_and_weight(TrackConfig(person_height=1.7, height_prior_weight=0.3), s) == (1.7, 1.0)
    # end to end on the depth maps' points (learned depth): the prior's move, part of the whole one
    dm = DepthMapsConfig(num_points=300)
    run = tmp_path / "run"
    m1 = run_track(seq, run, _cfg(weights, recon="depthmaps", depthmaps=dm, overlay=False, recording=False, person_height=1.7))
    assert m1["person_height"]["weight"] == 1.0 and m1["depth_source"] == "person height 1.700 m"
    m = run_track(seq, run, _cfg(weights, recon="depthmaps", depthmaps=dm, overlay=False, recording=False, height_prior_weight=0.5))
    ph = m["person_height"]
    assert ph["height_m"] == pytest.approx(pop) and ph["weight"] == 0.5
    k_full = pop / 1.7 * m1["person_height"]["scene_scale"]  # the whole move for the population's height
    assert ph["scene_scale"] == pytest.approx(k_full**0.5, rel=1e-4)
    assert m["depth_source"] == f"depthmaps points (learned depth) and a person height {pop:.3f} m prior, weight 0.5"
    # the object moves with the person: its depth is relative to the person's, scaled by the same factor
    assert m["object_depth_source"].startswith("depthmaps points at their depth relative to the person's (one crop, "
                                               f"one learned depth for both), moved with the person by the scene scale "
                                               f"{ph['scene_scale']:.3f}")  # fmt: skip
    for bad in (-0.1, 2.0):
        with pytest.raises(ValueError, match="--height-prior-weight must be between 0"):
            run_track(seq, tmp_path / "never", _cfg(weights, height_prior_weight=bad))
    assert not (tmp_path / "never").exists()  # refused before any stage ran
    off = run_track(seq, run, _cfg(weights, recon="depthmaps", depthmaps=dm, overlay=False, recording=False))  # the depth maps: off by default
    assert "person_height" not in off and off["depth_source"] == "depthmaps points (learned depth)"
    assert "scene scale" not in off["object_depth_source"]
    pts = PointsSeq(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), "noisy-gt", {})
    assert depth_source(pts, {}) == "noisy-gt points"
    from intertrack.outputs import object_depth_source

    joint = {"log": json.dumps({"frames_with_contact": 12})}
    assert object_depth_source(pts, {}, joint, 64) == "noisy-gt points; contacts with the body in 12 of 64 frames"
    assert object_depth_source(pts, {"scene_scale": 0.95}, {"log": "{}"}, 64) == "noisy-gt points, moved with the person by the scene scale 0.950"
