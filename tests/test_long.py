"""Long videos: windows, held seams, resuming a stopped run, streamed results, chunked recon."""

import dataclasses
import json

import numpy as np
import pytest
import torch

import intertrack.data.npz_stream as npz_stream
from intertrack.data.npz_stream import NpzStreamWriter, WindowStore, open_npz
from intertrack.data.sequence import read_sequence
from intertrack.errors import UserError
from intertrack.human.optimize import HumanOptConfig, optimize_human
from intertrack.human.stage import HumanStageConfig
from intertrack.object.optimize import ObjectOptConfig
from intertrack.object.stage import ObjectStageConfig
from intertrack.ops.windows import WindowConfig, plan_windows
from intertrack.pipeline import TrackConfig, run_track

from seq_fixture import tiny_track_config, tiny_track_weights, write_seq

WIN = WindowConfig(size=8, overlap=2)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return tiny_track_weights(tmp_path_factory.mktemp("weights"))


def _cfg(weights, **kw) -> TrackConfig:
    return tiny_track_config(weights, eval_samples=300, overlay=False, recording=False, **kw)


@pytest.fixture(scope="module")
def windowed_run(tmp_path_factory, weights):
    """An 18-frame sequence tracked in windows of 8 (WIN), every stage: (sequence, run folder). The
    tests only read the run (a stopped run of the same sequence goes to a folder of its own)."""
    root = tmp_path_factory.mktemp("windowed")
    seq = write_seq(root / "seq", t=18)
    run_track(seq, root / "whole", _cfg(weights, window=WIN))
    return seq, root / "whole"


def _arrays(path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files if k not in ("log", "timings")}


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ------------------------------------------------------------------------------ pieces


def test_windows_cover_every_frame_once_and_bad_settings_are_refused():
    assert plan_windows(18, 8, 2) == [(0, 8), (6, 14), (12, 18)]
    assert plan_windows(5, 8, 2) == [(0, 5)]
    for t in (9, 17, 20, 33, 100):
        wins = plan_windows(t, 8, 3)
        free = [range(a if i == 0 else a + 3, b) for i, (a, b) in enumerate(wins)]
        assert [f for r in free for f in r] == list(range(t)), t  # each frame is some window's free frame once
        assert all(b - a <= 8 for a, b in wins) and all(wins[i + 1][0] == wins[i][1] - 3 for i in range(len(wins) - 1))
    assert WindowConfig().windows(64) == [(0, 64)] and not WindowConfig().applies(128) and WindowConfig().applies(129)
    assert not WindowConfig(size=0).applies(10**6)
    for bad in ({"size": 5}, {"size": 8, "overlap": 1}, {"size": 8, "overlap": 5}):
        with pytest.raises(ValueError, match="window"):
            WindowConfig(**bad)
    with pytest.raises(ValueError, match="num_frames"):
        plan_windows(0, 8, 2)


def test_masks_of_listed_frames(tmp_path):
    seq = read_sequence(write_seq(tmp_path / "seq", t=5))
    whole = seq.masks()
    part = seq.masks(range(2, 5))
    for w, p in zip(whole, part, strict=True):
        np.testing.assert_array_equal(w[2:5], p)
    np.testing.assert_array_equal(seq.masks([4, 0])[0], whole[0][[4, 0]])
    with pytest.raises(IndexError, match="frames"):
        seq.masks(range(3, 6))


def test_streamed_npz_reads_back_with_numpy_and_maps_its_large_arrays(tmp_path):
    x = np.random.default_rng(0).normal(size=(300, 500, 3)).astype(np.float32)
    with NpzStreamWriter(tmp_path / "a.npz") as w:
        w.add("faces", np.arange(6).reshape(2, 3))
        rows = w.begin("x", x.shape, np.float32)
        for a in range(0, 300, 64):
            rows.write(x[a : a + 64])
        w.end()
        w.add("info", np.array(json.dumps({"k": 1})))
    with np.load(tmp_path / "a.npz") as z:  # numpy's own reader
        np.testing.assert_array_equal(z["x"], x)
        assert json.loads(str(z["info"])) == {"k": 1}
    d = open_npz(tmp_path / "a.npz")
    assert isinstance(d["x"], np.memmap) and not isinstance(d["faces"], np.memmap)
    np.testing.assert_array_equal(d["x"][100:103], x[100:103])
    np.savez_compressed(tmp_path / "c.npz", x=x)  # a compressed file: read whole, the same values
    np.testing.assert_array_equal(open_npz(tmp_path / "c.npz")["x"], x)
    # a half-written array: an error, and nothing under the final name
    with pytest.raises(ValueError, match="10 rows written"), NpzStreamWriter(tmp_path / "b.npz") as w:
        rows = w.begin("x", x.shape, np.float32)
        rows.write(x[:10])
        w.end()
    with pytest.raises(ValueError, match="rows are"), NpzStreamWriter(tmp_path / "b.npz") as w:
        w.begin("x", x.shape, np.float32).write(x[:4, :7])
    with pytest.raises(ValueError, match="written twice"), NpzStreamWriter(tmp_path / "b.npz") as w:
        w.add("y", x[:1])
        w.add("y", x[:1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "c.npz"]  # no half file, no temporary left


def test_window_store_keeps_windows_under_one_key(tmp_path):
    s = WindowStore(tmp_path / "w", "key1")
    assert s.load(0) is None
    s.save(0, {"a": np.arange(3)})
    np.testing.assert_array_equal(WindowStore(tmp_path / "w", "key1").load(0)["a"], np.arange(3))
    assert WindowStore(tmp_path / "w", "key2").load(0) is None  # other settings: the old windows are gone
    assert not (tmp_path / "w" / "w0000.npz").exists()
    (tmp_path / "w" / "w0000.npz").write_bytes(b"not a zip")  # a broken file counts as unfinished
    assert WindowStore(tmp_path / "w", "key2").load(0) is None


def test_held_frames_do_not_move_and_keep_the_seam_smooth():
    """Three windows of a smoothly moving body seen through points that jitter by 3 cm a frame, from
    starts 5 cm off: with held seams the accelerations at the seams are no larger than those of the
    whole sequence optimised at once, and smaller than where windows are optimised on their own."""
    from intertrack.body import load_body_model
    from intertrack.ops.temporal import acceleration

    body = load_body_model("anny", topology="tracking")
    t = 20
    p = body.rest_params(t)
    time = torch.arange(t, dtype=body.dtype)
    p.transl = torch.stack([0.3 * torch.sin(time / 6), 0.02 * time, 3.0 + 0.1 * torch.cos(time / 5)], 1).to(body.dtype)
    with torch.no_grad():
        jitter = 0.03 * torch.randn(t, 1, 3, generator=torch.Generator().manual_seed(1), dtype=body.dtype)
        points = body(p).vertices + jitter
    g = torch.Generator().manual_seed(0)
    init = dataclasses.replace(p, transl=p.transl + 0.05 * torch.randn(t, 3, generator=g, dtype=body.dtype))
    cfg = HumanOptConfig(steps=100, num_points=400, silhouette_weight=0.0, stop_tol=0.0, lr=0.01)
    wins = plan_windows(t, 8, 2)
    a0, b0 = wins[0]
    first, _ = optimize_human(body, points[a0:b0], init[a0:b0], cfg)  # window 0 holds nothing: the same either way

    def stitched(hold: bool) -> torch.Tensor:
        """Each window from the per-frame starts; with ``hold`` its first two frames the results so far,
        held; its other frames replace the results so far (the scheme of intertrack.ops.windows)."""
        done = None  # the results of frames [0, b) so far
        for k, (a, b) in enumerate(wins):
            h = 2 if k > 0 and hold else 0
            start = init[a:b] if not h else type(p).cat([done[a : a + h], init[a + h : b]])
            fit = first if k == 0 else optimize_human(body, points[a:b], start, cfg, frozen=h)[0]
            if h:  # held frames are exactly the results so far
                for f in ("global_orient", "body_pose", "transl", "scale"):
                    assert torch.equal(getattr(fit, f)[:h], getattr(done, f)[a : a + h].to(getattr(fit, f).dtype)), f
            keep = 2 if k else 0
            done = fit if done is None else type(p).cat([done[: a + keep], fit[keep:].to(dtype=done.transl.dtype)])
        return done.transl

    seams = [a + 2 for a, _ in wins[1:]]  # the first frame after each window's held ones
    near = sorted({f + d for f in seams for d in (-2, -1, 0)})  # acceleration index i is centred on frame i + 1

    def seam_acc(x):
        return float(acceleration(x).norm(dim=-1)[near].max())

    held_seam, free_seam = seam_acc(stitched(True)), seam_acc(stitched(False))
    whole, _ = optimize_human(body, points, init, cfg)
    whole_max = float(acceleration(whole.transl).norm(dim=-1).max())
    assert held_seam <= 1.2 * whole_max, (held_seam, whole_max)  # measured 3.7 cm/frame^2 against 3.8
    assert held_seam < 0.9 * free_seam, (held_seam, free_seam)  # 3.7 against 4.5


# ------------------------------------------------------------------------------ the stages


def test_a_sequence_of_one_window_is_tracked_as_without_windows(tmp_path, weights, monkeypatch):
    """Defaults on a short sequence: the windowed code is never called and every output equals a run
    with windows off (the unchanged path)."""
    seq = write_seq(tmp_path / "seq", t=3)
    run_track(seq, tmp_path / "off", _cfg(weights, window=WindowConfig(size=0)))
    import intertrack.human.stage as hs
    import intertrack.joint.stage as js
    import intertrack.object.stage as os_

    def boom(*a, **k):
        raise AssertionError("windowed path taken")

    for mod, name in ((hs, "run_human_windows"), (os_, "run_object_windows"), (js, "run_joint_windows")):
        monkeypatch.setattr(mod, name, boom)
    run_track(seq, tmp_path / "on", _cfg(weights))
    for f in ("recon/points.npz", "human/track.npz", "object/track.npz", "joint/track.npz", "result.npz"):
        _assert_same(_arrays(tmp_path / "off" / f), _arrays(tmp_path / "on" / f))
    assert json.loads((tmp_path / "on/metrics.json").read_text())["tracked"] == \
        json.loads((tmp_path / "off/metrics.json").read_text())["tracked"]  # fmt: skip


def test_the_streamed_result_equals_the_one_built_in_memory(tmp_path, weights, monkeypatch):
    """write_result (chunks of frames) against build_result + object_mask_agreement (everything at once)."""
    import intertrack.outputs
    from intertrack.outputs import build_result, object_mask_agreement, write_result

    seq = write_seq(tmp_path / "seq", t=5)
    run_track(seq, tmp_path / "run", _cfg(weights, stages=("recon", "pose", "human", "object"), window=WindowConfig(size=0)))
    human, obj = (_arrays(tmp_path / "run" / s / "track.npz") for s in ("human", "object"))
    s = read_sequence(seq)
    ref = build_result(human, obj, None)
    ref.extra["object_confidence_mask"] = object_mask_agreement(s, ref.object_points_cam())
    ref = ref.to_arrays()
    write_result(s, tmp_path / "r.npz", human, obj, None)
    _assert_same(ref, _arrays(tmp_path / "r.npz"))  # one chunk: the body model sees the same batch, bit for bit
    assert isinstance(open_npz(tmp_path / "r.npz", mmap_bytes=0)["human_vertices"], np.memmap)  # a reader maps the frames
    monkeypatch.setattr(intertrack.outputs, "RESULT_CHUNK", 2)  # three chunks, the last one short
    write_result(s, tmp_path / "r2.npz", human, obj, None)
    got = _arrays(tmp_path / "r2.npz")
    np.testing.assert_allclose(got.pop("human_vertices"), ref.pop("human_vertices"), atol=2e-4)  # batched float32 sums
    _assert_same(ref, got)


def test_one_window_of_the_windowed_stages_equals_the_whole_sequence_at_once(tmp_path, weights):
    """The windowed human, object (template mode: no shape pass) and joint code on a single window
    against the unwindowed stages (a reference that shares none of the window code)."""
    import trimesh

    from intertrack.human.stage import run_human_stage, run_human_windows
    from intertrack.joint.stage import run_joint_stage, run_joint_windows
    from intertrack.object.stage import run_object_stage, run_object_windows

    seq = write_seq(tmp_path / "seq", t=5)
    tmpl = tmp_path / "box.ply"
    trimesh.creation.box(extents=(0.4, 0.3, 0.2)).export(tmpl)
    obj_cfg = ObjectStageConfig(opt=ObjectOptConfig(steps=4, target_points=200, render_size=32), topnet_weights=weights[1],
                                template=tmpl, template_points=300)  # fmt: skip
    cfg = _cfg(weights, object=obj_cfg, stages=("recon", "pose"), window=WindowConfig(size=0))
    run_track(seq, tmp_path / "run", cfg)
    from intertrack.pipeline import with_source_defaults
    from intertrack.recon.points import PointsSeq

    cfg = with_source_defaults(cfg)
    points = PointsSeq.load(tmp_path / "run/recon/points.npz")
    lm = _arrays(tmp_path / "run/pose/landmarks.npz")
    s = read_sequence(seq)
    one = WindowConfig(size=8, overlap=2)  # longer than the sequence: windows() is the one window (0, 5)
    ref = run_human_stage(cfg.human, points, seq=s, landmarks=lm, progress=False)
    got = run_human_windows(cfg.human, points, one, seq=s, landmarks=lm, progress=False)
    _assert_same({k: v for k, v in ref.items() if k not in ("log", "timings")},
                 {k: v for k, v in got.items() if k not in ("log", "timings")})  # fmt: skip
    ref_o = run_object_stage(cfg.object, s, points, ref, progress=False)
    got_o = run_object_windows(cfg.object, s, points, ref, one, progress=False)
    for k in ("R", "t", "scale", "canonical", "template_faces", "R_init", "visibility"):
        np.testing.assert_allclose(got_o[k], ref_o[k], rtol=1e-5, atol=1e-6, err_msg=k)
    kw = {"human_cfg": cfg.human.opt, "object_cfg": cfg.object.opt, "progress": False}
    ref_j = run_joint_stage(cfg.joint, s, points, ref, ref_o, **kw)
    got_j = run_joint_windows(cfg.joint, s, points, ref, ref_o, one, **kw)
    for k in ("param_global_orient", "param_body_pose", "vertices_tracking", "R", "contact_frame", "contact_human_vertex"):
        np.testing.assert_allclose(got_j[k], ref_j[k], rtol=1e-5, atol=1e-6, err_msg=k)
    assert json.loads(str(got_j["log"]))["pairs"] == json.loads(str(ref_j["log"]))["pairs"]


class _Stop(RuntimeError):
    pass


def test_a_windowed_run_stopped_after_a_window_continues_to_the_same_result(tmp_path, weights, windowed_run, monkeypatch):
    seq, done = windowed_run  # the uninterrupted run
    cfg = _cfg(weights, window=WIN)
    whole = {s: _arrays(done / s / "track.npz") for s in ("human", "object", "joint")}
    whole["result"] = _arrays(done / "result.npz")
    assert whole["human"]["vertices_tracking"].shape[0] == 18 and whole["result"]["human_vertices"].shape[0] == 18
    hlog = json.loads(str(np.load(done / "human/track.npz")["log"]))
    assert hlog["windows"] == [[0, 8], [6, 14], [12, 18]] and [w["held"] for w in hlog["window_logs"]] == [0, 2, 2]
    assert not (done / "human/windows").exists()  # the stage's result written: its windows removed

    import intertrack.human.stage as hs

    calls = []
    real = hs._human_window
    monkeypatch.setattr(hs, "_human_window", lambda *a, **k: calls.append(a[9]) or real(*a, **k))

    def stop_at(stage: str, k: int):
        def hook(folder, name, i):
            if folder is not None and folder.parent.name == stage and name == "w" and i == k:
                raise _Stop(f"{stage} window {k}")

        monkeypatch.setattr(npz_stream, "window_finished", hook)

    run = tmp_path / "stopped"
    stop_at("human", 1)
    with pytest.raises(_Stop):
        run_track(seq, run, cfg)
    assert calls == [0, 6] and sorted(p.name for p in (run / "human/windows").glob("w*.npz")) == ["w0000.npz", "w0001.npz"]
    stop_at("object", 1)
    with pytest.raises(_Stop):
        run_track(seq, run, cfg)
    assert calls == [0, 6, 12], "the second try starts with the human stage's first unfinished window"
    stop_at("joint", 0)
    with pytest.raises(_Stop):
        run_track(seq, run, cfg)
    monkeypatch.setattr(npz_stream, "window_finished", lambda *a: None)
    run_track(seq, run, cfg)
    assert calls == [0, 6, 12]
    for s in ("human", "object", "joint"):
        _assert_same(whole[s], _arrays(run / s / "track.npz"))
    _assert_same(whole["result"], _arrays(run / "result.npz"))
    # other window settings: every stage again, the windows of the stopped run's settings not reused
    other = dataclasses.replace(cfg, window=WindowConfig(size=10, overlap=3), stages=("recon", "pose", "human"))
    run_track(seq, run, other)
    assert calls[3:] == [0, 7, 14]


def test_object_and_joint_windows_share_one_shape_and_hold_their_seams(windowed_run):
    _, run = windowed_run  # its object stage's result is that of a run of the stages up to the object's
    with np.load(run / "object/track.npz") as z:
        log = json.loads(str(z["log"]))
        canonical = z["canonical"]
    # the shape from frames spread over the whole sequence, then every window with it fixed
    assert log["shape"]["frames"][0] <= 2 and log["shape"]["frames"][-1] >= 15
    assert [w["held"] for w in log["window_logs"]] == [0, 2, 2] and len(canonical) > 0
    assert all(w["gate"] == log["gate"] and w["normalising_size_m"] == log["normalising_size_m"] for w in log["window_logs"])


def test_windowed_errors(tmp_path, weights):
    seq = write_seq(tmp_path / "seq", t=10)
    latent = HumanStageConfig(method="latent", opt=HumanOptConfig(steps=2, num_points=100), corrae_weights=weights[0],
                              landmarks="off")  # fmt: skip
    with pytest.raises(UserError, match=r"--window\.size 0"):
        run_track(seq, tmp_path / "run", _cfg(weights, human=latent, window=WIN, stages=("recon", "human")))
    from intertrack.cli.commands import TrackOptions

    assert TrackOptions().config().window == WindowConfig(128, 16)
    assert TrackOptions(window=WindowConfig(64, 8)).config().window == WindowConfig(64, 8)


def test_chunked_recon_resumes_to_the_same_points(tmp_path, monkeypatch):
    """The depth-map model's points of a long sequence in chunks of the window size, each kept: a run
    stopped after a chunk continues and gives the points of an uninterrupted run."""
    seq = write_seq(tmp_path / "seq", t=18)
    cfg = TrackConfig(recon="depthmaps", stages=("recon",), window=WIN)
    run_track(seq, tmp_path / "whole", cfg)
    whole = _arrays(tmp_path / "whole/recon/points.npz")
    info = json.loads(str(np.load(tmp_path / "whole/recon/points.npz")["info"]))
    assert whole["human_points"].shape[0] == 18 and len(info["depth_m"]) == 18

    def hook(folder, name, i):
        if folder is not None and folder.parent.name == "recon" and i == 1:
            raise _Stop("recon chunk 1")

    monkeypatch.setattr(npz_stream, "window_finished", hook)
    with pytest.raises(_Stop):
        run_track(seq, tmp_path / "stopped", cfg)
    import intertrack.pipeline as pl

    frames = []
    real = pl.depthmap_points
    monkeypatch.setattr(pl, "depthmap_points", lambda *a, frames_=frames, **k: frames_.append(k["frames"]) or real(*a, **k))
    monkeypatch.setattr(npz_stream, "window_finished", lambda *a: None)
    run_track(seq, tmp_path / "stopped", cfg)
    assert frames == [list(range(16, 18))], "only the chunk after the last one kept"
    _assert_same(whole, _arrays(tmp_path / "stopped/recon/points.npz"))
    assert isinstance(open_npz(tmp_path / "stopped/recon/points.npz")["human_points"], np.memmap)


def test_a_known_height_reads_the_masks_a_chunk_at_a_time():
    """rescale_to_height with a function of frames (the pipeline's, for long sequences) gives the
    scale of the whole mask array at once."""
    from intertrack.body import load_body_model
    from intertrack.human.stage import rescale_to_height

    body = load_body_model("anny", topology="tracking")
    t = 70
    p = body.rest_params(t)
    p.transl = p.transl + torch.tensor([0.0, 0.0, 3.0], dtype=p.transl.dtype) + 0.01 * torch.arange(t)[:, None]
    with torch.no_grad():
        arrays = {**p.to_numpy("param_"), "vertices_tracking": body(p).vertices.numpy()}
    yy, xx = np.mgrid[:30, :40]
    masks = np.stack([(np.abs(xx - 20) < 4 + i % 5) & (np.abs(yy - 15) < 10) for i in range(t)])
    K = [[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]
    whole, k_whole = rescale_to_height(arrays, 1.7, K=K, human_masks=masks)
    asked = []
    parts, k_parts = rescale_to_height(arrays, 1.7, K=K, human_masks=lambda f: asked.append(f) or masks[list(f)])
    assert asked == [range(0, 64), range(64, 70)]
    assert k_parts == k_whole and float(parts["image_size_ratio"]) == float(whole["image_size_ratio"]) != 1.0
