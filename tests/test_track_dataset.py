"""``intertrack track-dataset`` on tiny sequences (noisy-gt points, a few optimisation steps, tiny
random CorrAE / TOPNet weights): the summary and its means, resuming without work, a failing
sequence, and the same runs on Ray."""

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from intertrack.dataset_track import (
    METRIC_COLUMNS,
    dataset_sequences,
    metrics_row,
    run_fingerprint,
    summarize,
    track_dataset,
)
from intertrack.human.optimize import HumanOptConfig
from intertrack.human.stage import HumanStageConfig
from intertrack.joint.optimize import JointOptConfig
from intertrack.object.optimize import ObjectOptConfig
from intertrack.object.stage import ObjectStageConfig
from intertrack.pipeline import STAGES, TrackConfig
from intertrack.recon.noisy_gt import NoisyGTConfig

from seq_fixture import tiny_track_weights, write_seq


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return tiny_track_weights(tmp_path_factory.mktemp("weights"))


def _cfg(weights, **kw) -> TrackConfig:
    corrae, topnet = weights
    args = dict(recon="noisy-gt", noisy=NoisyGTConfig(num_points=300),
                human=HumanStageConfig(opt=HumanOptConfig(steps=3, num_points=200), corrae_weights=corrae),
                object=ObjectStageConfig(opt=ObjectOptConfig(steps=4, num_points=200, target_points=200, render_size=32),
                                         topnet_weights=topnet),
                joint=JointOptConfig(steps=2), eval_samples=500, protocols=("normalized",), overlay=False,
                recording=False)  # fmt: skip
    return TrackConfig(**{**args, **kw})


def _cli_opts(weights) -> list[str]:
    corrae, topnet = weights
    return ["--recon", "noisy-gt", "--noisy.num-points", "300", "--human.steps", "3", "--human.num-points", "200",
            "--object.steps", "4", "--object.num-points", "200", "--object.target-points", "200",
            "--object.render-size", "32", "--joint.steps", "2", "--corrae-weights", str(corrae),
            "--topnet-weights", str(topnet), "--no-overlay", "--no-recording"]  # fmt: skip


def _dataset(root, categories, split="test"):
    for i, cat in enumerate(categories):
        seq = write_seq(root / split / f"{i:05d}_{cat}", t=3, seed=i)
        meta = json.loads((seq / "sequence.json").read_text())
        (seq / "sequence.json").write_text(json.dumps({**meta, "category": cat}))
    return root


def _empty_object_masks(seq):
    from PIL import Image

    for p in sorted(seq.glob("frames/*/object_mask.png")):
        Image.fromarray(np.zeros_like(np.asarray(Image.open(p)))).save(p)


def _naive_means(rows: list[dict], col: str) -> float | None:
    v = [r[col] for r in rows if r["status"] == "ok" and r.get(col) is not None]
    return sum(v) / len(v) if v else None


def _check_means(summary: dict) -> None:
    rows = summary["rows"]
    for col in (*METRIC_COLUMNS, "seconds"):
        assert summary["means"]["overall"][col] == pytest.approx(_naive_means(rows, col), rel=1e-12)
        for cat, m in summary["means"]["categories"].items():
            assert m[col] == pytest.approx(_naive_means([r for r in rows if r["category"] == cat], col), rel=1e-12)
    assert summary["means"]["overall"]["sequences"] == sum(r["status"] == "ok" for r in rows)


def test_track_dataset_summary_and_resume(tmp_path, weights, monkeypatch):
    ds = _dataset(tmp_path / "ds", ["box", "box", "chair"])
    runs = tmp_path / "runs"
    cfg = _cfg(weights)
    s = track_dataset(ds, runs, cfg, progress=False)
    assert [r["sequence"] for r in s["rows"]] == ["00000_box", "00001_box", "00002_chair"] and not s["failed"]
    for r in s["rows"]:
        assert r["status"] == "ok" and not r["cached"] and r["gt"] and r["num_frames"] == 3 and r["seconds"] > 0
        assert all(r[c] is not None and math.isfinite(r[c]) for c in METRIC_COLUMNS)
        m = json.loads((runs / r["sequence"] / "metrics.json").read_text())  # the row is the run's metrics.json
        assert r["tracked.object.fscore@0.01"] == m["tracked"]["normalized"]["object"]["fscore@0.01"]
        assert r["input_points.combined.fscore@0.01"] == m["input_points"]["normalized"]["combined"]["fscore@0.01"]
        assert r["rotation.tracked.degrees"] == m["rotation"]["tracked"]["degrees"]
    assert set(s["means"]["categories"]) == {"box", "chair"} and s["means"]["categories"]["box"]["sequences"] == 2
    _check_means(s)
    assert json.loads((runs / "summary.json").read_text())["means"] == s["means"]
    with open(runs / "summary.csv") as f:
        table = list(csv.DictReader(f))
    assert [t["row"] for t in table] == ["sequence"] * 3 + ["category mean"] * 2 + ["overall mean"]
    assert float(table[-1]["tracked.combined.fscore@0.01"]) == pytest.approx(s["means"]["overall"]["tracked.combined.fscore@0.01"])
    md = (runs / "summary.md").read_text()
    assert "00002_chair" in md and "**mean box** (2)" in md and "**mean** (3)" in md

    # a second run does no work: no task, no stage file rewritten, the same rows
    stamps = {p: p.stat().st_mtime_ns for p in runs.glob("*/*/*.npz")}
    assert len(stamps) == 3 * len(STAGES)  # recon, pose, human, object, joint

    def boom(*a, **k):
        raise AssertionError("re-ran a finished sequence")

    monkeypatch.setattr("intertrack.pipeline.run_track", boom)
    monkeypatch.setattr("intertrack.engine.map_tasks", boom)
    again = track_dataset(ds, runs, cfg, progress=False)
    monkeypatch.undo()
    assert all(r["cached"] for r in again["rows"]) and again["tracked_now"] == 0
    assert {p: p.stat().st_mtime_ns for p in runs.glob("*/*/*.npz")} == stamps
    for a, b in zip(s["rows"], again["rows"], strict=True):
        assert {c: a[c] for c in METRIC_COLUMNS} == {c: b[c] for c in METRIC_COLUMNS}
    _check_means(again)
    # what a finished run depends on: other settings, a rewritten sequence, retrained weights
    seq = ds / "test" / "00000_box"
    fp = run_fingerprint(seq, cfg)
    assert run_fingerprint(seq, cfg) == fp
    assert run_fingerprint(seq, _cfg(weights, joint=JointOptConfig(steps=3))) != fp
    assert run_fingerprint(seq, _cfg(weights, height_prior_weight=0.2)) != fp
    import os

    st = (seq / "sequence.json").stat()
    os.utime(seq / "sequence.json", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert run_fingerprint(seq, cfg) != fp
    fp = run_fingerprint(seq, cfg)
    st = weights[1].stat()
    os.utime(weights[1], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert run_fingerprint(seq, cfg) != fp


def test_failing_sequence_is_reported_and_the_others_finish(tmp_path, weights):
    ds = _dataset(tmp_path / "ds", ["box", "ball", "box"])
    _empty_object_masks(ds / "test" / "00001_ball")
    runs = tmp_path / "runs"
    s = track_dataset(ds, runs, _cfg(weights), workers=2, progress=False)  # two processes
    status = {r["sequence"]: r["status"] for r in s["rows"]}
    assert status == {"00000_box": "ok", "00001_ball": "failed", "00002_box": "ok"}
    bad = next(r for r in s["rows"] if r["status"] == "failed")
    assert "object_mask.png is empty in every frame" in bad["error"] and "run_track" in bad["traceback"]
    assert s["failed"] == [{"sequence": "00001_ball", "error": bad["error"]}]
    assert set(s["means"]["categories"]) == {"box"} and s["means"]["overall"]["sequences"] == 2
    _check_means(s)
    assert "Failed (1)" in (runs / "summary.md").read_text()
    assert (runs / "00000_box" / "track-dataset.json").is_file()
    assert not (runs / "00001_ball" / "track-dataset.json").exists()


def test_command_line(tmp_path, weights, capsys):
    # the recon stage only (quick): rows with timings and no metrics; a sequence without GT cannot
    # give noisy-gt points: it fails, the exit code is 1, the others are in the summary
    from intertrack.cli.main import main

    ds = _dataset(tmp_path / "ds", ["box", "ball", "box", "chair"])
    for f in ("human.npz", "object.npz"):
        (ds / "test" / "00001_ball" / "gt" / f).unlink()
    runs = tmp_path / "runs"
    args = ["track-dataset", str(ds), "--out", str(runs), "--sequences", "3", "--stages", "recon", *_cli_opts(weights)]
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 1
    io = capsys.readouterr()
    assert "1 of 3 sequences failed" in io.err and "00001_ball" in io.err and "| 00002_box | box |" in io.out
    s = json.loads((runs / "summary.json").read_text())
    assert [r["status"] for r in s["rows"]] == ["ok", "failed", "ok"]  # the first 3 of 4
    assert "noisy-gt needs gt/human.npz" in s["rows"][1]["error"]
    ok = [r for r in s["rows"] if r["status"] == "ok"]
    assert all(r["seconds"] > 0 and all(r[c] is None for c in METRIC_COLUMNS) for r in ok)
    assert s["means"]["overall"]["seconds"] == pytest.approx(sum(r["seconds"] for r in ok) / 2)
    assert (runs / "00000_box" / "recon" / "points.npz").is_file() and (runs / "config.yaml").is_file()
    assert s["config"]["recon"] == "noisy-gt" and s["config"]["human"]["opt"]["steps"] == 3
    # the same settings as `intertrack track` builds from the same options
    from intertrack.cli.commands import TrackOptions

    opts = dataclasses.replace(TrackOptions.from_preset("paper"), recon="noisy-gt", stages="recon")
    assert opts.config().object.opt.steps == 16000 and opts.config().stages == ("recon",)
    with pytest.raises(SystemExit) as e:  # resumed: the two finished ones are not run again
        main(args)
    s2 = json.loads((runs / "summary.json").read_text())
    assert [r["cached"] for r in s2["rows"]] == [True, False, True] and s2["tracked_now"] == 1


def test_rows_without_gt_and_listing_errors(tmp_path):
    # a run without GT has only its timings: a timing-only row, left out of the metric means
    row = {"sequence": "a", "category": "box", "status": "ok", "seconds": 4.0,
           **metrics_row({"num_frames": 5, "stage_seconds": {"recon": 1.0}})}  # fmt: skip
    assert not row["gt"] and all(row[c] is None for c in METRIC_COLUMNS) and row["num_frames"] == 5
    other = {"sequence": "b", "category": "box", "status": "ok", "seconds": 2.0, "gt": True,
             **{c: 0.5 for c in METRIC_COLUMNS}}  # fmt: skip
    m = summarize([row, other, {"sequence": "c", "category": "ball", "status": "failed", "seconds": 9.0}])
    assert m["overall"]["seconds"] == 3.0 and m["overall"]["tracked.human.fscore@0.01"] == 0.5
    assert m["overall"]["sequences"] == 2 and set(m["categories"]) == {"box"}
    with pytest.raises(FileNotFoundError, match="no such dataset"):
        dataset_sequences(tmp_path / "missing")
    (tmp_path / "empty" / "test").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no finished sequences"):
        dataset_sequences(tmp_path / "empty")
    flat = tmp_path / "flat"  # a folder of sequence folders, no split level
    write_seq(flat / "s1", t=2)
    write_seq(flat / "s0", t=2)
    assert [p.name for p in dataset_sequences(flat)] == ["s0", "s1"]
    assert [p.name for p in dataset_sequences(flat, limit=1)] == ["s0"]


def test_track_dataset_on_ray(tmp_path, weights):
    pytest.importorskip("ray")
    import ray

    assert not ray.is_initialized()
    ds = _dataset(tmp_path / "ds", ["box", "chair"])
    _empty_object_masks(ds / "test" / "00001_chair")
    s = track_dataset(ds, tmp_path / "runs", _cfg(weights), engine="ray", workers=2, progress=False)
    assert [r["status"] for r in s["rows"]] == ["ok", "failed"]
    assert "object_mask.png is empty in every frame" in s["rows"][1]["error"]
    assert all(s["rows"][0][c] is not None for c in METRIC_COLUMNS)
    assert not ray.is_initialized()  # the Ray it started is shut down
