"""Long videos: peak memory and seam smoothness of windowed tracking against sequence length.

A long sequence is a 64-frame one played back and forth (frames 0..63, 62..1, 0..63, ...; the frame
folders are links, the GT indexed the same way), so its motion is continuous. Its recon (noisy-gt,
made once per length in a process of its own) is cached in the run folder; the GT is then moved out
of the sequence so that the measured process runs the human, object and joint stages and writes
result.npz without scoring (scoring loads the whole GT). Each length runs in a fresh process that
samples its anonymous resident memory (``RssAnon``: what the process allocated, not the files it
maps) every 20 ms; ``VmHWM`` (the peak of all its resident memory, mapped files and libraries
included) is reported beside it. (``ru_maxrss`` is not: a child starts with its parent's resident
size, and the parent has made the recon.)

    python benchmarks/bench_long.py --seq SEQ --out OUT --frames 64 128 256 512 [--window 64 --overlap 8]

The peak of each stage is the largest anonymous memory from its start to its end (what the process
held before it included).

Seams: the mean vertex acceleration (cm/frame^2) of the tracked body at the frames whose
acceleration spans a window seam, against the frames inside windows, and against the same frames
of a run with windows off (``--reference FRAMES``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np


def loop_sequence(src: Path, dst: Path, frames: int) -> Path:
    """``src`` played back and forth to ``frames`` frames (frame folders linked, GT indexed)."""
    from intertrack.data.sequence import read_sequence

    if (dst / "sequence.json").is_file():
        return dst
    seq = read_sequence(src)
    n = len(seq)
    period = list(range(n)) + list(range(n - 2, 0, -1))
    idx = np.array([period[i % len(period)] for i in range(frames)])
    (dst / "frames").mkdir(parents=True, exist_ok=True)
    for i, j in enumerate(idx):
        os.symlink(seq.frame_dir(int(j)).resolve(), dst / "frames" / f"{i:06d}")
    (dst / "gt").mkdir(exist_ok=True)
    for name in ("human", "object", "camera"):
        p = src / "gt" / f"{name}.npz"
        if not p.is_file():
            continue
        with np.load(p) as z:
            arrays = {k: (z[k][idx] if z[k].ndim and z[k].shape[0] == n and k not in ("faces", "canonical_vertices") else z[k])
                      for k in z.files}  # fmt: skip
        np.savez(dst / "gt" / f"{name}.npz", **arrays)
    meta = json.loads((src / "sequence.json").read_text())
    meta["num_frames"] = frames
    (dst / "sequence.json").write_text(json.dumps(meta))
    return dst


def _config(window: int, overlap: int, stages: tuple[str, ...]):
    from intertrack.human.optimize import HumanOptConfig
    from intertrack.human.stage import HumanStageConfig
    from intertrack.joint.optimize import JointOptConfig
    from intertrack.object.optimize import ObjectOptConfig
    from intertrack.object.stage import ObjectStageConfig
    from intertrack.ops.windows import WindowConfig
    from intertrack.pipeline import TrackConfig

    # few steps: memory does not depend on them, and the seams are compared with a run of the same steps
    return TrackConfig(recon="noisy-gt", stages=stages, window=WindowConfig(window, overlap) if window else WindowConfig(0),
                       human=HumanStageConfig(landmarks="off", opt=HumanOptConfig(steps=30, stop_tol=0.0)),
                       object=ObjectStageConfig(opt=ObjectOptConfig(steps=30)), joint=JointOptConfig(steps=10),
                       overlay=False, recording=False)  # fmt: skip


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def _anon_kb() -> int:
    return _status_kb("RssAnon")


def measure(seq: Path, run: Path, window: int, overlap: int) -> dict:
    """In this process: the stages after the recon on ``seq`` (its recon already cached in ``run``), with
    the peak anonymous memory of the whole run and of each stage (from its start to its end)."""
    import intertrack.joint.stage as joint_stage
    import intertrack.pipeline as pipeline
    from intertrack.pipeline import run_track

    peak, overall, stage_peaks = [_anon_kb()], [_anon_kb()], {}
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            now = _anon_kb()
            peak[0], overall[0] = max(peak[0], now), max(overall[0], now)
            time.sleep(0.02)

    def per_stage(name, fn):
        def run(*a, **k):
            peak[0] = _anon_kb()
            try:
                return fn(*a, **k)
            finally:
                stage_peaks[name] = max(peak[0], _anon_kb())

        return run

    pipeline.run_human_stage = per_stage("human", pipeline.run_human_stage)
    pipeline.run_object_stage = per_stage("object", pipeline.run_object_stage)
    joint_stage.run_joint_stage = per_stage("joint", joint_stage.run_joint_stage)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.time()
    run_track(seq, run, _config(window, overlap, ("recon", "human", "object", "joint")))
    wall = time.time() - t0
    stop.set()
    th.join()
    overall[0] = max(overall[0], peak[0])
    stages = {s: json.loads((run / s / "stage.json").read_text())["seconds"] for s in ("human", "object", "joint")}
    return {"frames": int(json.loads((seq / "sequence.json").read_text())["num_frames"]), "window": window,
            "peak_anon_mb": round(overall[0] / 1024, 1), "vm_hwm_mb": round(_status_kb("VmHWM") / 1024, 1),
            "stage_peak_anon_mb": {k: round(v / 1024, 1) for k, v in stage_peaks.items()},
            "seconds": round(wall, 1), "stage_seconds": {k: round(v, 1) for k, v in stages.items()}}  # fmt: skip


def seams(run: Path, reference: Path | None) -> dict:
    """Mean vertex acceleration (cm/frame^2) of the tracked body at the seams and inside the windows."""
    from intertrack.ops.windows import HOLD

    with np.load(run / "human" / "track.npz") as z:
        v = z["vertices_tracking"].astype(np.float64)
        wins = json.loads(str(z["log"]))["windows"]
    acc = np.linalg.norm(v[2:] - 2 * v[1:-1] + v[:-2], axis=-1).mean(1) * 100  # index i: centred on frame i + 1
    near = sorted({a + HOLD + d - 1 for a, _ in wins[1:] for d in (-2, -1, 0)} & set(range(len(acc))))
    inside = [i for i in range(len(acc)) if i not in near]
    out = {"seam_acc": round(float(acc[near].mean()), 3), "inside_acc": round(float(acc[inside].mean()), 3),
           "seam_frames": len(near)}  # fmt: skip
    if reference is not None:
        with np.load(reference / "human" / "track.npz") as z:
            r = z["vertices_tracking"].astype(np.float64)
        racc = np.linalg.norm(r[2:] - 2 * r[1:-1] + r[:-2], axis=-1).mean(1) * 100
        out.update(reference_seam_acc=round(float(racc[near].mean()), 3), reference_inside_acc=round(float(racc[inside].mean()), 3))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", type=Path, required=True, help="a sequence with GT (looped to each length)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", type=int, nargs="+", default=[64, 128, 256, 512])
    ap.add_argument("--window", type=int, default=64)
    ap.add_argument("--overlap", type=int, default=8)
    ap.add_argument("--reference", type=int, nargs="*", default=[], help="lengths also run with windows off")
    ap.add_argument("--measure", nargs=3, metavar=("SEQ", "RUN", "WINDOW"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        seq, run, window = args.measure
        print(json.dumps(measure(Path(seq), Path(run), int(window), args.overlap)))
        return
    from intertrack.pipeline import run_track

    rows = []
    for n in args.frames:
        seq = loop_sequence(args.seq, args.out / f"seq{n}", n)
        for window in ([0] if n in args.reference else []) + [args.window]:  # the reference first: the seams compare with it
            run = args.out / f"run{n}_w{window}"
            if (seq / "gt_moved").exists():
                shutil.move(seq / "gt_moved", seq / "gt")
            run_track(seq, run, _config(window, args.overlap, ("recon",)))  # the recon, with the GT, in this process
            shutil.move(seq / "gt", seq / "gt_moved")
            res = subprocess.run([sys.executable, __file__, "--measure", str(seq), str(run), str(window), "--overlap",
                                  str(args.overlap), "--seq", str(args.seq), "--out", str(args.out)],
                                 capture_output=True, text=True, check=True)  # fmt: skip
            row = json.loads(res.stdout.strip().splitlines()[-1])
            if window and len(json.loads(str(np.load(run / "human" / "track.npz")["log"])).get("windows", [])) > 1:
                ref = args.out / f"run{n}_w0"
                row.update(seams(run, ref if n in args.reference else None))
            rows.append(row)
            print(json.dumps(row), flush=True)
        shutil.move(seq / "gt_moved", seq / "gt")
    (args.out / "bench_long.json").write_text(json.dumps(rows, indent=1))
    from common import record

    def peaks(r: dict) -> str:
        sp = r.get("stage_peak_anon_mb")
        return f" ({sp['human']:.0f} / {sp['object']:.0f} / {sp['joint']:.0f})" if sp else ""

    record([("long video: ms a frame", f"{r['frames']} frames, windows {r['window'] or 'off'}: peak {r['peak_anon_mb']:.0f} MB{peaks(r)}, "
             f"human / object / joint {r['stage_seconds']['human']:.0f} / {r['stage_seconds']['object']:.0f} / "
             f"{r['stage_seconds']['joint']:.0f} s", 1000 * r["seconds"] / r["frames"], None) for r in rows])  # fmt: skip


if __name__ == "__main__":
    main()
