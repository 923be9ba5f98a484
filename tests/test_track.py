"""``intertrack track`` end to end on a tiny sequence: the four stages, their caches, the outputs,
template mode, presets and the error paths."""

import dataclasses
import json
import os

import numpy as np
import pytest

from intertrack.configs import apply_preset
from intertrack.data.result import TrackResult
from intertrack.human.optimize import HumanOptConfig
from intertrack.human.stage import HumanStageConfig
from intertrack.object.optimize import ObjectOptConfig
from intertrack.object.stage import ObjectStageConfig
from intertrack.pipeline import TrackConfig, run_track

from seq_fixture import tiny_track_config, tiny_track_weights, write_seq


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return tiny_track_weights(tmp_path_factory.mktemp("weights"))


def _cfg(weights, **kw) -> TrackConfig:
    return tiny_track_config(weights, **kw)


def test_track_writes_every_stage_and_output_and_resumes(tmp_path, weights, monkeypatch):
    seq = write_seq(tmp_path / "seq", t=3)
    run = tmp_path / "run"
    metrics = run_track(seq, run, _cfg(weights))
    for f in ("recon/points.npz", "pose/landmarks.npz", "human/track.npz", "object/track.npz", "joint/track.npz",
              "result.npz", "metrics.json", "overlay.mp4", "overlay.png", "result.rrd"):  # fmt: skip
        assert (run / f).is_file(), f
    assert metrics["depth_source"] == "noisy-gt points"
    assert metrics["object_depth_source"].startswith("noisy-gt points")
    res = TrackResult.load(run / "result.npz")
    # the body landmarks' per-frame confidences (no person in the noise frames: no landmark counts)
    assert res.extra["human_confidence_landmarks"].shape == (3,) and res.extra["human_confidence_mask"].shape == (3,)
    assert (res.extra["human_confidence_landmarks"] == 0).all()
    assert res.human_vertices.shape == (3, 13718, 3) and res.has_object and not res.is_template
    assert res.R.shape == (3, 3, 3) and res.visibility.shape == (3,)
    conf = res.extra["object_confidence_mask"]  # the object's mask agreement per frame
    assert conf.shape == (3,) and ((conf >= 0) & (conf <= 1)).all()
    for name in ("tracked", "input_points"):
        assert set(metrics[name]) == {"normalized"}, "the default scores one protocol"
        for part in ("human", "object", "combined"):
            m = metrics[name]["normalized"][part]
            assert 0 <= m["fscore@0.01"] <= 1 and {"fscore@0.005", "fscore@0.02", "fscore@0.05", "chamfer"} <= set(m)
    assert set(metrics["rotation"]) == {"tracked", "topnet", "object_stage"}
    assert json.loads((run / "metrics.json").read_text())["num_frames"] == 3

    # unchanged settings: every stage comes from the cache
    import intertrack.pipeline as pl

    def boom(*a, **k):
        raise AssertionError("stage recomputed")

    for name in ("noisy_gt_points", "run_human_stage", "run_object_stage"):
        monkeypatch.setattr(pl, name, boom)
    monkeypatch.setattr("intertrack.joint.stage.optimize_joint", boom)
    run_track(seq, run, _cfg(weights, overlay=False, recording=False))
    monkeypatch.undo()
    # new object settings: object and joint are recomputed, recon and human are not
    calls = _spy_stages(monkeypatch)
    obj = ObjectStageConfig(opt=ObjectOptConfig(steps=5, num_points=200, target_points=200, render_size=32),
                            topnet_weights=weights[1])  # fmt: skip
    run_track(seq, run, _cfg(weights, object=obj, overlay=False, recording=False))
    assert calls == ["object", "joint"]
    # retrained TOPNet weights at the same path: the object stage (and so the joint one) is recomputed
    calls.clear()
    st = weights[1].stat()
    os.utime(weights[1], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    run_track(seq, run, _cfg(weights, object=obj, overlay=False, recording=False))
    assert calls == ["object", "joint"]
    calls.clear()
    run_track(seq, run, _cfg(weights, object=obj, overlay=False, recording=False))
    assert calls == []
    # the sequence prepared again (a frame's mask rewritten): every stage is recomputed
    mask = sorted((seq / "frames").glob("*/object_mask.png"))[1]
    st = mask.stat()
    os.utime(mask, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    run_track(seq, run, _cfg(weights, object=obj, overlay=False, recording=False))
    assert calls == ["recon", "human", "object", "joint"]
    monkeypatch.undo()


def _spy_stages(monkeypatch) -> list[str]:
    """The names of the stages that run from now on, in order (recon, human, object, joint): each
    stage function wrapped to record its call and then run as before."""
    import intertrack.joint.stage as js
    import intertrack.pipeline as pl

    calls: list[str] = []

    def spy(name, fn):
        def wrapped(*a, **k):
            calls.append(name)
            return fn(*a, **k)

        return wrapped

    for mod, attr, name in ((pl, "noisy_gt_points", "recon"), (pl, "run_human_stage", "human"),
                            (pl, "run_object_stage", "object"), (js, "optimize_joint", "joint")):  # fmt: skip
        monkeypatch.setattr(mod, attr, spy(name, getattr(mod, attr)))
    return calls


def test_template_mode(tmp_path, weights):
    import trimesh

    seq = write_seq(tmp_path / "seq", t=3)
    tmpl = tmp_path / "box.ply"
    trimesh.creation.box(extents=(0.4, 0.3, 0.2)).export(tmpl)
    obj = ObjectStageConfig(opt=ObjectOptConfig(steps=4, target_points=200, render_size=32), topnet_weights=weights[1],
                            template=tmpl, template_points=300)  # fmt: skip
    run_track(seq, tmp_path / "run", _cfg(weights, object=obj, overlay=False, recording=False))
    res = TrackResult.load(tmp_path / "run/result.npz")
    assert res.is_template and res.object_template_vertices.shape == (8, 3) and res.object_faces.shape == (12, 3)
    # the shape is the template's: per-frame object vertices are a similarity of it
    v = res.object_points_cam()
    d0 = np.linalg.norm(v[0, 0] - v[0, 1])
    d1 = np.linalg.norm(v[1, 0] - v[1, 1])
    assert np.isclose(d0 / res.scale[0], d1 / res.scale[1], rtol=1e-4)


def test_track_errors(tmp_path, weights):
    seq = write_seq(tmp_path / "seq", t=3)
    with pytest.raises(ValueError, match="unknown stage"):
        run_track(seq, tmp_path / "run", TrackConfig(stages=("recon", "objekt")))
    with pytest.raises(FileNotFoundError, match="recon stage first"):
        run_track(seq, tmp_path / "run2", _cfg(weights, stages=("human",)))
    # a sequence whose object masks are all empty
    empty = write_seq(tmp_path / "empty", t=3)
    for i in range(3):
        from PIL import Image

        p = empty / "frames" / f"{i:06d}" / "object_mask.png"
        Image.fromarray(np.zeros_like(np.asarray(Image.open(p)))).save(p)
    with pytest.raises(ValueError, match=r"object_mask\.png is empty in every frame"):
        run_track(empty, tmp_path / "run3", _cfg(weights, overlay=False, recording=False))
    bad = tmp_path / "bad.obj"
    bad.write_text("not a mesh")
    obj = ObjectStageConfig(template=bad, topnet_weights=weights[1])
    with pytest.raises(ValueError, match=r"bad\.obj"):
        run_track(seq, tmp_path / "run4", _cfg(weights, object=obj, overlay=False, recording=False))


def test_apply_preset_sets_the_presets_values_and_leaves_the_rest():
    """From Python a preset applies first (the command line's flags win over it: test_cli)."""
    cfg = apply_preset(TrackConfig(), "paper")
    assert cfg.object.opt.steps == 16000 and cfg.joint.steps == 2500 and cfg.human.opt.steps == 5000
    assert cfg.human.opt.silhouette_weight == 0.0 and not cfg.hdm.snap  # ours, not the paper's
    mine = TrackConfig(recon="noisy-gt", object=ObjectStageConfig(opt=ObjectOptConfig(steps=500, visibility_gate=0.3)))
    cfg = apply_preset(mine, "paper")
    assert cfg.object.opt.steps == 16000 and cfg.object.opt.num_points == 8192  # the preset's settings: its values
    assert cfg.object.opt.visibility_gate == 0.3 and cfg.object.opt.window == 64  # the others: cfg's
    assert cfg.recon == "hdm" and TrackConfig().recon == "depthmaps"  # the paper's point diffusion
    assert dataclasses.replace(cfg, joint=dataclasses.replace(cfg.joint, steps=100)).joint.steps == 100  # then change
    assert apply_preset(TrackConfig(), "fast") == TrackConfig() and apply_preset(mine, "fast") == mine
    with pytest.raises(ValueError, match="unknown preset"):
        apply_preset(TrackConfig(), "slow")


def test_topnet_and_human_defaults_follow_the_recon_source(tmp_path):
    """With no --topnet-weights, --recon hdm uses the packaged TOPNet w/o human features and noisy-gt
    the full one; with no --human.steps, 1000 and 200 human steps, with the body landmarks or without;
    the landmarks' weight and Chamfer trim per source; with no --human.scale-weight, a
    scale prior of 100 and none; given values, GT rotations, presets and unknown sources are handled."""
    from intertrack.cli.commands import TrackOptions
    from intertrack.models.weights import packaged_weights
    from intertrack.object.rotation import load_topnet
    from intertrack.pipeline import with_source_defaults

    hdm = with_source_defaults(TrackConfig(recon="hdm"))
    assert hdm.object.topnet_weights == packaged_weights("topnet_nohuman")
    assert not load_topnet(hdm.object.topnet_weights).config.use_human
    noisy = with_source_defaults(TrackConfig(recon="noisy-gt"))
    assert noisy.object.topnet_weights == packaged_weights("topnet")
    assert load_topnet(noisy.object.topnet_weights).config.use_human
    assert with_source_defaults(hdm) == hdm  # idempotent
    mine = TrackConfig(object=ObjectStageConfig(topnet_weights=tmp_path / "mine.safetensors"))
    assert with_source_defaults(mine).object.topnet_weights == mine.object.topnet_weights
    gt = TrackConfig(object=ObjectStageConfig(rotations="gt"))
    assert with_source_defaults(gt).object.topnet_weights is None
    assert TrackOptions().config().object.topnet_weights == packaged_weights("topnet_nohuman")
    assert dataclasses.replace(TrackOptions.from_preset("paper"), recon="noisy-gt").config().object.topnet_weights == packaged_weights("topnet")
    assert (hdm.human.opt.steps, noisy.human.opt.steps) == (1000, 200)  # with the body landmarks (the default)
    assert with_source_defaults(TrackConfig()).human.opt.steps == 200  # the depth maps, the default source
    off = HumanStageConfig(landmarks="off")
    hdm_off, noisy_off = (with_source_defaults(TrackConfig(recon=r, human=off)) for r in ("hdm", "noisy-gt"))
    assert (hdm_off.human.opt.steps, noisy_off.human.opt.steps) == (1000, 200)  # and without them
    assert (hdm.human.opt.reprojection_weight, noisy.human.opt.reprojection_weight) == (3e3, 300.0)
    assert (hdm.human.opt.chamfer_trim, noisy.human.opt.chamfer_trim, hdm_off.human.opt.chamfer_trim) == (0.2, 0.0, None)
    assert TrackOptions().config().human.opt.steps == 200 and TrackOptions(recon="hdm").config().human.opt.steps == 1000
    assert TrackOptions.from_preset("paper").config().human.landmarks == "off"
    assert TrackOptions(recon="noisy-gt").config().human.opt.steps == 200
    assert TrackOptions(recon="hdm", human=HumanOptConfig(steps=200)).config().human.opt.steps == 200  # given: kept
    paper = TrackOptions.from_preset("paper").config()
    assert paper.human.opt.steps == 5000 and paper.human.opt.stop_tol == 0.0 and paper.recon == "hdm"
    assert (hdm.human.opt.scale_weight, noisy.human.opt.scale_weight) == (100.0, 0.0)
    assert TrackOptions(human=HumanOptConfig(scale_weight=0.0)).config().human.opt.scale_weight == 0.0  # given: kept
    assert TrackOptions.from_preset("paper").config().human.opt.scale_weight == 0.0  # the paper's free scale
    assert TrackOptions(recon="noisy-gt", human=HumanOptConfig(scale_weight=30.0)).config().human.opt.scale_weight == 30.0
    # the object silhouette: the mask wins over the depth maps' points, the paper's weight elsewhere
    assert with_source_defaults(TrackConfig()).object.opt.silhouette_weight == 3e-2
    assert (hdm.object.opt.silhouette_weight, noisy.object.opt.silhouette_weight) == (1e-3, 1e-3)
    assert TrackOptions.from_preset("paper").config().object.opt.silhouette_weight == 1e-3
    given = TrackConfig(object=ObjectStageConfig(opt=ObjectOptConfig(silhouette_weight=0.0)))
    assert with_source_defaults(given).object.opt.silhouette_weight == 0.0  # given: kept
    from intertrack.object.optimize import ObjectLosses

    alone = ObjectLosses(np.zeros((2, 4, 3)), None, ObjectOptConfig(), np.zeros(3), 1.0, frame_weight=np.ones(2))
    assert alone.silhouette_weight == alone.weights["silhouette"] == 1e-3  # the optimisation on its own: the paper's
    # the fused canonical shape: on the depth maps' points only; the paper preset and a given value win
    assert with_source_defaults(TrackConfig()).object.opt.fuse_support == 0.1
    assert (hdm.object.opt.fuse_support, noisy.object.opt.fuse_support) == (0.0, 0.0)
    assert TrackOptions.from_preset("paper").config().object.opt.fuse_support == 0.0
    given = TrackConfig(object=ObjectStageConfig(opt=ObjectOptConfig(fuse_support=0.3)))
    assert with_source_defaults(given).object.opt.fuse_support == 0.3
    # carving of the written-out shape: likewise
    assert with_source_defaults(TrackConfig()).object.opt.carve_outside == 0.1
    assert (hdm.object.opt.carve_outside, noisy.object.opt.carve_outside) == (0.0, 0.0)
    assert TrackOptions.from_preset("paper").config().object.opt.carve_outside == 0.0
    given = TrackConfig(object=ObjectStageConfig(opt=ObjectOptConfig(carve_outside=0.25)))
    assert with_source_defaults(given).object.opt.carve_outside == 0.25
    with pytest.raises(ValueError, match="unknown recon source"):
        with_source_defaults(TrackConfig(recon="mesh"))


def test_heading_cue_from_a_prepared_sequence_reaches_the_human_and_joint_stages(tmp_path, weights):
    """--heading mediapipe with the sequence's pose/mediapipe.npz (as `intertrack prepare`
    writes it; no MediaPipe run): the cue is stored with the human stage and the track runs through."""
    import dataclasses

    from intertrack.human.heading import landmark_forward
    from intertrack.prepare.masks_human import LANDMARK_NAMES

    seq = write_seq(tmp_path / "seq", t=3)
    world = np.zeros((3, 33, 4), np.float32)
    world[..., 3] = 0.9
    for name, xyz in {"left_hip": (0.1, 0, 0), "right_hip": (-0.1, 0, 0), "left_shoulder": (0.2, -0.5, 0),
                      "right_shoulder": (-0.2, -0.5, 0)}.items():  # fmt: skip
        world[:, LANDMARK_NAMES.index(name), :3] = xyz
    lm = {"image": np.zeros((3, 33, 4), np.float32), "world": world, "found": np.array([True, True, False]),
          "R_world_to_cam": np.broadcast_to(np.eye(3), (3, 3, 3)).copy(), "t_hips_cam": np.zeros((3, 3))}  # fmt: skip
    (seq / "pose").mkdir()
    np.savez(seq / "pose" / "mediapipe.npz", **lm)
    cfg = _cfg(weights, overlay=False, recording=False, protocols=("normalized",))
    cfg = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, heading="mediapipe"))
    run_track(seq, tmp_path / "run", cfg)
    with np.load(tmp_path / "run" / "human" / "track.npz") as d:
        np.testing.assert_allclose(d["heading_cue"], landmark_forward(lm), atol=1e-6)  # frame 2: NaN, no person
        assert "heading" in json.loads(str(d["log"]))
    assert (tmp_path / "run" / "joint" / "track.npz").is_file()
