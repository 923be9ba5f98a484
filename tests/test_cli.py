import json

import numpy as np
import pytest
import yaml

from intertrack.cli.main import main

from seq_fixture import write_seq


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for cmd in ("explain-metrics", "validate", "import-behave", "import-video", "eval", "setup-body", "info"):
        assert cmd in out


def test_validate(tmp_path, capsys):
    good = write_seq(tmp_path / "good")
    assert main(["validate", str(good)]) == 0
    (good / "frames/000001/rgb.png").unlink()
    with pytest.raises(SystemExit) as e:
        main(["validate", str(good), str(tmp_path / "missing")])
    assert e.value.code == 1
    out = capsys.readouterr().out
    assert "000001/rgb.png: missing" in out and "not a folder" in out


def test_eval_perfect_result(tmp_path, capsys):
    seq = write_seq(tmp_path / "s")
    from intertrack.data import read_sequence

    s = read_sequence(seq)
    h, o = s.gt_human(), s.gt_object()
    run = tmp_path / "run"
    run.mkdir()
    import torch

    from intertrack.ops import sample_surface

    dense = sample_surface(torch.tensor(o.canonical_vertices, dtype=torch.float64), torch.tensor(o.faces), 8192,
                           generator=torch.Generator().manual_seed(9)).points.numpy()  # fmt: skip
    np.savez(run / "result.npz", human_vertices=h.vertices, human_faces=h.faces, object_points_canonical=dense,
             R=o.R, t=o.t, scale=o.scale)  # fmt: skip
    assert main(["eval", str(run), str(seq), "--protocol", "metric"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    t = m["tracked"]["metric"]
    assert t["object"]["fscore@0.05"] > 0.99 and t["human"]["fscore@0.05"] > 0.99
    assert m["rotation"]["tracked"]["degrees"] < 1e-3
    assert "object rotation: 0.00 cm" in capsys.readouterr().out


def test_user_errors_are_one_line(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nope.npz"), str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("intertrack: error:") and "Traceback" not in err
    from intertrack.data import FormatError

    with pytest.raises(FormatError):  # --debug re-raises with the traceback
        main(["eval", str(tmp_path / "nope.npz"), str(tmp_path), "--debug"])


def test_import_video_saves_config(tmp_path):
    from PIL import Image

    for d in ("rgb", "hm", "om"):
        (tmp_path / d).mkdir()
    for i in range(2):
        Image.fromarray(np.full((8, 10, 3), 100 + i, np.uint8)).save(tmp_path / "rgb" / f"{i}.png")
        m = np.zeros((8, 10), np.uint8)
        m[2:5, 2:5] = 255
        Image.fromarray(m).save(tmp_path / "hm" / f"{i}.png")
        Image.fromarray(m[:, ::-1].copy()).save(tmp_path / "om" / f"{i}.png")
    out = tmp_path / "seq"
    rc = main(["import-video", str(tmp_path / "rgb"), "--human-masks", str(tmp_path / "hm"),
               "--object-masks", str(tmp_path / "om"), "--out", str(out), "--K", "10,10,5,4"])  # fmt: skip
    assert rc == 0 and main(["validate", str(out)]) == 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["command"] == "import-video" and cfg["args"]["K"] == "10,10,5,4"


def test_explain_metrics_small(tmp_path, capsys):
    out = tmp_path / "explain"
    assert main(["explain-metrics", "--out", str(out), "--num-frames", "3", "--noise-levels", "0.01"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["rows"]) == 2 * 4  # with/without per-frame jitter x four protocols
    rows = {(r["protocol"], r["frame_jitter"]): r for r in m["rows"]}
    # per-frame Procrustes undoes a per-frame similarity: jitter costs it nothing
    a, b = rows[("procrustes-frame", False)], rows[("procrustes-frame", True)]
    assert abs(a["combined_fscore@0.01"] - b["combined_fscore@0.01"]) < 0.02
    # ... while the metric protocol suffers from it
    assert rows[("metric", True)]["combined_fscore@0.01"] < rows[("metric", False)]["combined_fscore@0.01"] - 0.05
    assert (out / "metrics.md").read_text().startswith("| noise")
    assert (out / "config.yaml").is_file()


def test_track_and_train_commands(tmp_path, capsys):
    # `intertrack train corrae` and `intertrack track` are wired, and a bad sequence is one line
    with pytest.raises(SystemExit) as e:
        main(["train", "corrae", "--help"])
    assert e.value.code == 0
    assert "--v2v-weight" in capsys.readouterr().out
    assert main(["track", str(tmp_path / "missing"), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a folder" in err[0]
    seq = write_seq(tmp_path / "s")
    assert main(["track", str(seq), "--out", str(tmp_path / "run"), "--stages", "recon,objekt"]) == 2
    assert "unknown stage" in capsys.readouterr().err


# --- presets: the preset applies first, every flag given wins -----------------------------------


@pytest.fixture
def fake_track(monkeypatch):
    """`intertrack track` with run_track replaced: the sequence and TrackConfig it was given."""
    import intertrack.pipeline

    seen = {}

    def run_track(sequence, out, cfg):
        seen.update(sequence=sequence, out=out, cfg=cfg)
        return {}

    monkeypatch.setattr(intertrack.pipeline, "run_track", run_track)
    return seen


def _track_cfg(fake_track, tmp_path, *flags):
    assert main(["track", "SEQ", "--out", str(tmp_path / "run"), *flags]) == 0
    return fake_track["cfg"]


def test_a_flag_set_to_its_default_value_wins_over_the_preset(tmp_path, fake_track):
    # 300 is the fast preset's (the default) object steps: given explicitly, it stays 300
    for flags in (["--preset", "paper", "--object.steps", "300"], ["--object.steps", "300", "--preset=paper"]):
        cfg = _track_cfg(fake_track, tmp_path, *flags)
        assert cfg.object.opt.steps == 300
        # ... and the preset's other settings, in the same group and elsewhere, still apply
        assert (cfg.object.opt.num_points, cfg.object.opt.lr, cfg.joint.steps) == (8192, 6e-4, 2500)
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["args"]["preset"] == "paper"
    cfg = _track_cfg(fake_track, tmp_path, "--preset", "paper", "--landmarks", "mediapipe", "--hdm.snap")
    assert cfg.human.landmarks == "mediapipe" and cfg.hdm.snap  # the fast values, given: kept
    assert cfg.human.opt.steps == 5000


def test_the_paper_preset_alone_gives_the_papers_values(tmp_path, fake_track):
    from intertrack.configs import PRESETS

    cfg = _track_cfg(fake_track, tmp_path, "--preset", "paper")
    for path, values in PRESETS["paper"].items():
        obj = cfg
        for part in [p for p in path.split(".") if p]:  # "": TrackConfig's own fields
            obj = getattr(obj, part)
        assert {k: getattr(obj, k) for k in values} == values, path
    assert cfg.object.opt.steps == 16000 and cfg.human.opt.steps == 5000 and cfg.human.landmarks == "off"


def test_flags_the_preset_does_not_touch_and_the_fast_preset(tmp_path, fake_track):
    from intertrack.cli.commands import TrackOptions

    default = _track_cfg(fake_track, tmp_path)
    assert _track_cfg(fake_track, tmp_path, "--preset", "fast") == default  # fast: the defaults, nothing changes
    assert TrackOptions.from_preset("fast") == TrackOptions()
    cfg = _track_cfg(fake_track, tmp_path, "--preset", "paper", "--topnet-window", "16", "--object.visibility-gate",
                     "0.3", "--recon", "noisy-gt")  # fmt: skip
    assert (cfg.object.topnet_window, cfg.object.opt.visibility_gate, cfg.recon) == (16, 0.3, "noisy-gt")
    assert cfg.object.opt.steps == 16000
    cfg = _track_cfg(fake_track, tmp_path, "--topnet-window", "16")  # without a preset: the fast values
    assert cfg.object.topnet_window == 16 and cfg.object.opt.steps == default.object.opt.steps == 300


def test_the_parser_shows_the_presets_values_as_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["track", "--preset", "paper", "--help"])
    out = capsys.readouterr().out
    assert "(default: 16000)" in out and "Track the human and the object" in out  # the command's own help
    with pytest.raises(SystemExit):
        main(["track", "--help"])
    assert "(default: 16000)" not in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:  # an unknown preset: the parser's error
        main(["track", "SEQ", "--out", "RUN", "--preset", "slow"])
    assert e.value.code == 2


def test_track_dataset_takes_the_preset_the_same_way(tmp_path, monkeypatch):
    import intertrack.dataset_track

    seen = {}

    def track_dataset(dataset, out, cfg, **kw):
        seen.update(dataset=dataset, cfg=cfg, **kw)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.md").write_text("")
        return {"failed": [], "rows": []}

    monkeypatch.setattr(intertrack.dataset_track, "track_dataset", track_dataset)
    assert main(["track-dataset", "DS", "--out", str(tmp_path / "runs"), "--preset", "paper", "--object.steps", "300",
                 "--sequences", "2"]) == 0  # fmt: skip
    assert seen["cfg"].object.opt.steps == 300 and seen["cfg"].joint.steps == 2500 and seen["sequences"] == 2


# --- two-word commands never capture a positional argument --------------------------------------


def test_track_dataset_as_a_folder_name_is_a_sequence(tmp_path, fake_track):
    from pathlib import Path

    from intertrack.cli.commands import COMMANDS
    from intertrack.cli.main import resolve_command

    assert main(["track", "dataset", "--out", str(tmp_path / "run")]) == 0
    assert fake_track["sequence"] == Path("dataset")  # track's SEQ, not `track-dataset`
    assert resolve_command(["track", "dataset", "--out", "RUN"], COMMANDS) == ["track", "dataset", "--out", "RUN"]
    # the documented two-word forms: the first word is no command, or one without a positional argument
    assert resolve_command(["synth", "preview", "SEQ"], COMMANDS) == ["synth-preview", "SEQ"]
    assert resolve_command(["train", "hdm", "--out", "X"], COMMANDS) == ["train-hdm", "--out", "X"]
    assert resolve_command(["import", "video", "V"], COMMANDS) == ["import-video", "V"]
    assert resolve_command(["setup", "body"], COMMANDS) == ["setup-body"]
    assert resolve_command(["synth", "--out", "DS"], COMMANDS) == ["synth", "--out", "DS"]


# --- errors: the user's print one line, bugs a traceback and a request to report them -----------


def test_user_errors_print_one_line(tmp_path, fake_track, monkeypatch, capsys):
    import intertrack.pipeline
    from intertrack.errors import UserError

    for exc in (UserError("--rotations gt needs gt/object.npz"), FileNotFoundError("SEQ/x.png: missing")):
        def run_track(sequence, out, cfg, exc=exc):
            raise exc

        monkeypatch.setattr(intertrack.pipeline, "run_track", run_track)
        assert main(["track", "SEQ", "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"intertrack: error: {exc}"]
    assert main(["track-dataset", "DS", "--out", str(tmp_path / "r"), "--sequences", "0"]) == 2  # the CLI's own check
    assert capsys.readouterr().err.strip() == "intertrack: error: --sequences must be at least 1, got 0"
    assert main(["synth", "--out", str(tmp_path / "ds"), "--fps", "0"]) == 2  # a library check the CLI wraps
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--fps must be positive" in err[0] and not (tmp_path / "ds").exists()


def test_internal_errors_print_a_traceback_and_a_request_to_report_them(tmp_path, monkeypatch, capsys):
    import intertrack.pipeline

    for exc in (KeyError("human_vertices"), ValueError("operands could not be broadcast")):
        def run_track(sequence, out, cfg, exc=exc):
            raise exc

        monkeypatch.setattr(intertrack.pipeline, "run_track", run_track)
        assert main(["track", "SEQ", "--out", str(tmp_path / "run")]) == 1
        err = capsys.readouterr().err
        assert "Traceback (most recent call last)" in err and f"{type(exc).__name__}: " in err
        assert "in run_track" in err  # where it was raised
        assert err.strip().splitlines()[-1].startswith("intertrack: internal error:") and "please report it" in err
        with pytest.raises(type(exc)):  # --debug: every exception through, as it was raised
            main(["track", "SEQ", "--out", str(tmp_path / "run"), "--debug"])


def test_a_failed_task_is_the_users_error_when_its_own_error_is():
    from intertrack.cli.common import is_user_error
    from intertrack.data import FormatError
    from intertrack.engine import TaskError

    def failed(cause):
        e = TaskError("synth 00003_chair", 3, None, type(cause).__name__, str(cause))
        e.__cause__ = cause
        return e

    assert is_user_error(FormatError("x.obj: no triangles")) and is_user_error(FileNotFoundError("x"))
    assert is_user_error(failed(FormatError("x.obj: no triangles")))
    assert not is_user_error(failed(IndexError("index 7 is out of bounds")))
    assert not is_user_error(TaskError("synth 00003_chair", 3, None, "WorkerDied", "killed"))  # no cause
    assert not is_user_error(ValueError("a bug")) and not is_user_error(KeyError("a bug"))


# --- synth-mocap writes into the user cache, not the installed package --------------------------


def test_synth_mocap_writes_into_the_user_cache(tmp_path, monkeypatch, capsys):
    import hashlib

    import torch

    import intertrack.body
    from intertrack.synth.motion import mocap as M

    folder = tmp_path / "bvh"
    folder.mkdir()
    (folder / "a.bvh").write_text("HIERARCHY")
    monkeypatch.setenv("INTERTRACK_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(intertrack.body, "load_body_model", lambda *a, **k: None)
    monkeypatch.setattr(M, "read_bvh", lambda f: f)
    monkeypatch.setattr(M, "retarget", lambda model, clip, fps, steps, progress: M.RetargetedClip(
        clip.stem, fps, torch.zeros(2, 3), torch.zeros(2, 4, 3), torch.zeros(2, 3), 0.5))  # fmt: skip
    packaged = hashlib.sha256(M.PACKAGED.read_bytes()).hexdigest()
    assert main(["synth", "mocap", "--folder", str(folder)]) == 0
    out = tmp_path / "cache" / "mocap" / "mocap_anny.npz"
    assert [c.name for c in M.load_library(out)] == ["a"]
    assert hashlib.sha256(M.PACKAGED.read_bytes()).hexdigest() == packaged
    assert f"--out {M.PACKAGED}" in capsys.readouterr().out  # how to replace the packaged file
    assert main(["synth", "mocap", "--folder", str(folder), "--out", str(tmp_path / "mine.npz")]) == 0
    assert (tmp_path / "mine.npz").is_file()
    with pytest.raises(SystemExit):
        main(["synth", "mocap", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "user cache" in help_text and "synth/motion/data/mocap_anny.npz" in help_text


def test_track_scores_the_protocols_asked_for(tmp_path, fake_track, capsys):
    assert _track_cfg(fake_track, tmp_path).protocols == ("normalized",)
    assert len(_track_cfg(fake_track, tmp_path, "--protocols", "all").protocols) == 4
    assert _track_cfg(fake_track, tmp_path, "--protocols", "metric,normalized").protocols == ("metric", "normalized")
    assert main(["track", "SEQ", "--out", str(tmp_path / "run"), "--protocols", "normalised"]) == 2
    assert "unknown protocol(s) normalised" in capsys.readouterr().err
