import json

import numpy as np
import pytest
import yaml

from intertrack.cli.main import main

from seq_fixture import write_seq


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "validate", "import-behave", "import-video", "eval", "setup-body", "info"):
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


def test_demo_small(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--num-frames", "3", "--noise-levels", "0.01"]) == 0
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
