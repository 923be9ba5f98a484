"""Track every sequence of a dataset (``intertrack track-dataset``): one task per sequence on the
execution engine (:mod:`intertrack.engine`: in this process, local processes or Ray), each
``run_track(sequence, RUNS/<name>, cfg)``, and one summary table.

    RUNS/<name>/...                 the sequence's run folder (pipeline.py), as ``intertrack track`` writes it
    RUNS/<name>/track-dataset.json  written when the run finished: fingerprint of its inputs + its row
    RUNS/summary.{json,md,csv}      per-sequence rows, per-category and overall means, the failures

Resumable: a sequence whose ``track-dataset.json`` holds the fingerprint of the current settings,
sequence files and weight files (and whose stage folders are still there) is not run again (no
worker starts for it); otherwise ``run_track`` runs and its stage caches skip what is unchanged. A
failing sequence is recorded (name, error, traceback) and the others go on.

Rows: F@1cm of the track (``tracked``) and of its per-frame input points (``input_points``) for the
human, the object and both (``combined``) under the normalized protocol, the object rotation error of
the track (degrees; cm in the paper's Chamfer form), and seconds; the keys are metrics.json's. A
sequence without GT has a timing-only row. Means are plain means over the finished rows that have
the value (failed rows are left out).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from intertrack.data.files import atomic_path, write_json_atomic
from intertrack.data.sequence import finished_sequences
from intertrack.pipeline import TrackConfig

__all__ = ["METRIC_COLUMNS", "SequenceJob", "absolute_paths", "dataset_sequences", "metrics_row", "run_fingerprint", "summarize",
           "summary_markdown", "track_dataset", "track_sequence", "write_summary"]

log = logging.getLogger(__name__)

PROTOCOL = "normalized"
METRIC_COLUMNS: dict[str, tuple[str, ...]] = {
    **{f"{run}.{part}.fscore@0.01": (run, PROTOCOL, part, "fscore@0.01")
       for run in ("tracked", "input_points") for part in ("human", "object", "combined")},
    "rotation.tracked.degrees": ("rotation", "tracked", "degrees"),
    "rotation.tracked.chamfer_cm": ("rotation", "tracked", "chamfer_cm"),
}  # fmt: skip
"""Summary column -> its path in metrics.json (F-scores under the normalized protocol)."""
COLUMNS = ("sequence", "category", "status", "cached", "gt", "num_frames", "seconds", *METRIC_COLUMNS, "error")
MARKER = "track-dataset.json"


def dataset_sequences(dataset: str | os.PathLike, split: str = "test", limit: int | None = None) -> list[Path]:
    """Finished sequences (with ``sequence.json``) of ``dataset/<split>/`` (``intertrack synth``'s
    layout), or of ``dataset/`` itself when it has no ``<split>`` folder; sorted by name, the first
    ``limit``."""
    root = Path(dataset)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    base = root / split if (root / split).is_dir() else root
    seqs = finished_sequences(base)
    if not seqs:
        where = f"{root / split} or {root}" if base == root else str(base)
        raise FileNotFoundError(f"no finished sequences (*/sequence.json) in {where}")
    if limit is not None:
        if limit < 1:
            raise ValueError(f"--sequences must be at least 1, got {limit}")
        seqs = seqs[:limit]
    return seqs


def _plain(obj):
    return json.loads(json.dumps(obj, default=str))


def absolute_paths(obj):
    """A copy of a (nested) settings dataclass with every path made absolute: a task may run in
    another working directory (a Ray cluster's node)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: absolute_paths(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                                           if f.init})  # fmt: skip
    return obj.absolute() if isinstance(obj, Path) else obj


def _file_id(p: Path) -> str | None:
    from intertrack.models.weights import file_id

    return file_id(p) if p.is_file() else None


def run_fingerprint(sequence: Path, cfg: TrackConfig) -> str:
    """What a finished run depends on: the settings, the sequence's files (sequence.json is written
    last, so a rewritten sequence changes it; the GT) and the weight files of the stages that run."""
    from intertrack.human.stage import corrae_weights_id
    from intertrack.object.stage import topnet_weights_id
    from intertrack.pipeline import with_source_defaults
    from intertrack.recon.hdm import hdm_weights_ids

    cfg = with_source_defaults(cfg)
    settings = _plain(dataclasses.asdict(dataclasses.replace(cfg, redo=False)))
    if settings.get("person_height") is None:  # absent when unset, so runs finished before the option stay finished
        settings.pop("person_height", None)
    files = [_file_id(sequence / f) for f in ("sequence.json", "gt/human.npz", "gt/object.npz")]
    weights: list = []
    if cfg.recon == "hdm":
        weights += hdm_weights_ids(cfg.hdm)
    elif cfg.recon == "depthmaps":
        from intertrack.recon.depthmaps import depthmaps_weights_ids

        weights += depthmaps_weights_ids(cfg.depthmaps)
    if "human" in cfg.stages and cfg.human.method != "nicp":
        weights.append(corrae_weights_id(cfg.human.corrae_weights))
    if "object" in cfg.stages and cfg.object.rotations == "topnet":
        weights.append(topnet_weights_id(cfg.object.topnet_weights))
    if cfg.object.template is not None:
        weights.append(_file_id(Path(cfg.object.template)))
    key = [str(sequence.resolve()), files, settings, weights]
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _finished_row(run: Path, fingerprint: str | None, cfg: TrackConfig) -> dict | None:
    """The recorded row of a finished run with this fingerprint, or None."""
    marker = run / MARKER
    if fingerprint is None or cfg.redo or not marker.is_file():
        return None
    try:
        m = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return None
    if m.get("fingerprint") != fingerprint or not all((run / s / "stage.json").is_file() for s in cfg.stages):
        return None
    return m.get("row")


@dataclass(frozen=True)
class SequenceJob:
    """One task of ``track-dataset``: track ``sequence`` into ``run``."""

    sequence: Path
    run: Path
    cfg: TrackConfig
    fingerprint: str | None


def _get(d: dict, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return float(d) if isinstance(d, (int, float)) else None


def metrics_row(metrics: dict) -> dict:
    """The summary's metric columns from a run's metrics (None where a value is absent)."""
    row = {col: _get(metrics, path) for col, path in METRIC_COLUMNS.items()}
    row["num_frames"] = metrics.get("num_frames")
    row["stage_seconds"] = metrics.get("stage_seconds", {})
    row["gt"] = "tracked" in metrics or "input_points" in metrics
    return row


def track_sequence(job: SequenceJob) -> dict:
    """The task: ``run_track`` and the row of its metrics; records the finished run in
    ``<run>/track-dataset.json``."""
    from intertrack.pipeline import run_track

    t0 = time.time()
    metrics = run_track(job.sequence, job.run, job.cfg)
    row = {**metrics_row(metrics), "seconds": round(time.time() - t0, 2)}
    if job.fingerprint is not None:
        write_json_atomic(job.run / MARKER, {"fingerprint": job.fingerprint, "sequence": str(job.sequence),
                                             "config": _plain(dataclasses.asdict(job.cfg)), "row": row})  # fmt: skip
    return row


def _category(seq: Path) -> str:
    try:
        return str(json.loads((seq / "sequence.json").read_text()).get("category", "?"))
    except (OSError, json.JSONDecodeError):
        return "?"


def track_dataset(
    dataset: str | os.PathLike,
    out: str | os.PathLike,
    cfg: TrackConfig,
    *,
    split: str = "test",
    sequences: int | None = None,
    engine: str = "local",
    workers: int | None = 1,
    address: str | None = None,
    progress: bool = True,
) -> dict:
    """Track the sequences of ``dataset`` (see :func:`dataset_sequences`) into ``out/<name>``, one
    engine task each; write ``out/summary.{json,md,csv}`` and return the summary (``failed`` lists
    the sequences that failed, with their errors)."""
    from intertrack.engine import check_engine, map_tasks

    check_engine(engine)
    out = Path(out)
    seqs = dataset_sequences(dataset, split, sequences)
    cfg = absolute_paths(cfg)
    rows: dict[int, dict] = {}
    todo: list[tuple[int, SequenceJob]] = []
    for i, seq in enumerate(seqs):
        seq, run = seq.absolute(), (out / seq.name).absolute()
        base = {"sequence": seq.name, "category": _category(seq), "status": "ok", "cached": False, "error": None}
        try:
            fp = run_fingerprint(seq, cfg)
        except (OSError, ValueError) as e:  # e.g. a missing weights file: the task reports it
            log.debug("%s: no fingerprint (%s)", seq.name, e)
            fp = None
        done = _finished_row(run, fp, cfg)
        if done is not None:
            rows[i] = {**base, **done, "cached": True}
        else:
            rows[i] = base
            todo.append((i, SequenceJob(seq, run, cfg, fp)))
    if len(todo) < len(seqs):
        log.info("%d of %d sequences already tracked with these settings", len(seqs) - len(todo), len(seqs))
    t0 = time.time()
    if todo:
        jobs = [j for _, j in todo]
        for k, res in map_tasks(track_sequence, jobs, engine=engine, workers=workers, address=address,
                                desc="track-dataset", unit="seq", progress=progress, label=lambda j: j.sequence.name,
                                on_error="return"):  # fmt: skip
            i = todo[k][0]
            if isinstance(res, Exception):
                tb = getattr(res, "remote_traceback", "")
                err = f"{res.error_type}: {res.message}" if hasattr(res, "error_type") else str(res)
                rows[i] = {**rows[i], "status": "failed", "error": err, "traceback": tb}
                log.warning("%s failed: %s", seqs[i].name, err)
            else:
                rows[i] = {**rows[i], **res}
    ordered = [rows[i] for i in range(len(seqs))]
    summary = {
        "dataset": str(dataset), "split": split, "out": str(out), "protocol": PROTOCOL,
        "engine": engine, "workers": workers, "wall_seconds": round(time.time() - t0, 2),
        "tracked_now": len(todo), "config": _plain(dataclasses.asdict(cfg)),
        "columns": {c: "/".join(p) for c, p in METRIC_COLUMNS.items()},
        "rows": ordered, "means": summarize(ordered),
        "failed": [{"sequence": r["sequence"], "error": r["error"]} for r in ordered if r["status"] == "failed"],
    }  # fmt: skip
    write_summary(out, summary)
    return summary


def _mean(values: Iterable) -> float | None:
    v = [x for x in values if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)]
    return sum(v) / len(v) if v else None


def summarize(rows: list[dict]) -> dict:
    """Means of the metric columns and seconds over the finished rows: ``overall`` and per
    ``categories`` (each with ``sequences``, the number of rows it averages)."""
    ok = [r for r in rows if r.get("status") == "ok"]

    def means(rs: list[dict]) -> dict:
        return {"sequences": len(rs), "seconds": _mean(r.get("seconds") for r in rs),
                **{c: _mean(r.get(c) for r in rs) for c in METRIC_COLUMNS}}  # fmt: skip

    cats = sorted({r["category"] for r in ok})
    return {"overall": means(ok), "categories": {c: means([r for r in ok if r["category"] == c]) for c in cats}}


def _fmt(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _pair(r: dict, part: str) -> str:
    a, b = r.get(f"input_points.{part}.fscore@0.01"), r.get(f"tracked.{part}.fscore@0.01")
    return "-" if a is None and b is None else f"{_fmt(a)} -> {_fmt(b)}"


def summary_markdown(summary: dict) -> str:
    """The summary as a Markdown page (rows, category means, overall mean, failures)."""
    rows, means = summary["rows"], summary["means"]
    head = ("| sequence | category | human F@1cm | object F@1cm | combined F@1cm | rotation (deg) | rotation (cm) "
            "| seconds |\n|---|---|---|---|---|---|---|---|")  # fmt: skip

    def line(name: str, cat: str, r: dict) -> str:
        return (f"| {name} | {cat} | {_pair(r, 'human')} | {_pair(r, 'object')} | {_pair(r, 'combined')} | "
                f"{_fmt(r.get('rotation.tracked.degrees'), 1)} | {_fmt(r.get('rotation.tracked.chamfer_cm'), 2)} | "
                f"{_fmt(r.get('seconds'), 1)} |")  # fmt: skip

    cfg = summary.get("config", {})
    lines = [f"Tracking {len(rows)} sequences of {summary['dataset']} ({summary['split']}; recon {cfg.get('recon')}, "
             f"stages {','.join(cfg.get('stages', []))}): F@1cm under the {summary['protocol']} protocol, input "
             "points -> track; object rotation error of the track; seconds per sequence.", "", head]  # fmt: skip
    for r in rows:
        if r["status"] == "ok":
            lines.append(line(r["sequence"] + (" (cached)" if r.get("cached") else ""), r["category"], r))
        else:
            lines.append(f"| {r['sequence']} | {r['category']} | failed | | | | | |")
    for cat, m in means["categories"].items():
        lines.append(line(f"**mean {cat}** ({m['sequences']})", cat, m))
    lines.append(line(f"**mean** ({means['overall']['sequences']})", "all", means["overall"]))
    if summary["failed"]:
        lines += ["", f"Failed ({len(summary['failed'])}):", ""]
        lines += [f"- {f['sequence']}: {f['error']}" for f in summary["failed"]]
    return "\n".join(lines) + "\n"


def _csv_text(summary: dict) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["row", *COLUMNS], extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in summary["rows"]:
        w.writerow({"row": "sequence", **r})
    for cat, m in summary["means"]["categories"].items():
        w.writerow({"row": "category mean", "sequence": f"{m['sequences']} sequences", "category": cat, **m})
    m = summary["means"]["overall"]
    w.writerow({"row": "overall mean", "sequence": f"{m['sequences']} sequences", "category": "all", **m})
    return buf.getvalue()


def write_summary(out: str | os.PathLike, summary: dict) -> list[Path]:
    """Write ``out/summary.json``, ``summary.md`` and ``summary.csv`` (atomically)."""
    out = Path(out)
    write_json_atomic(out / "summary.json", summary)
    paths = [out / "summary.json"]
    for name, text in (("summary.md", summary_markdown(summary)), ("summary.csv", _csv_text(summary))):
        with atomic_path(out / name) as tmp:
            tmp.write_text(text)
        paths.append(out / name)
    return paths

