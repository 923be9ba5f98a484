"""How much of the tracker's score with HDM's learned depth is the depth: the GT-depth runs of
``bench_track.py`` (HDM's points and the finished track) scored as they are and after scaling each
frame about the camera centre by the learned depth / the GT depth of that frame (projections
unchanged). If the scaled GT-depth track scores like the learned-depth track, the learned-depth
runs differ from the GT-depth ones by the depth alone. (HDM's scaled points equal its learned-depth
points: the depth only scales a unit-depth cloud; that row checks the runs are of one sample.)

    python benchmarks/bench_track.py --dataset DS --recon hdm --no-template --out RUNS
    python benchmarks/bench_track.py --dataset DS --recon hdm --hdm-depth gt --no-template --out RUNS
    python benchmarks/bench_depth_bias.py --dataset DS --runs RUNS

Reads ``RUNS/<seq>/hdm`` (learned depth) and ``RUNS/<seq>/hdm-gtdepth``; writes its rows
into docs/results.md (benchmarks/common.py: record).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from intertrack.data.result import TrackResult
from intertrack.data.sequence import find_sequences, read_sequence
from intertrack.eval import Part
from intertrack.eval.track import evaluate_track
from intertrack.recon.points import PointsSeq

from common import record

PARTS = ("human", "object", "combined")


def _scores(seq, human: np.ndarray, obj: np.ndarray, faces: np.ndarray | None = None) -> list[float]:
    m = evaluate_track(seq, Part(human, faces), Part(obj), protocols=("normalized",))["tracked"]["normalized"]
    return [m[p]["fscore@0.01"] for p in PARTS]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True, help="bench_track.py's --out with hdm and hdm-gtdepth runs")
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    seqs = find_sequences(args.dataset, args.split)
    rows: dict[str, list[list[float]]] = {}
    t0 = time.perf_counter()
    for path in seqs:
        learned, gt = args.runs / path.name / "hdm", args.runs / path.name / "hdm-gtdepth"
        if not all((run / f).is_file() for run in (learned, gt) for f in ("result.npz", "recon/points.npz")):
            print(f"{path.name}: skipped (no finished hdm and hdm-gtdepth runs in {args.runs})")
            continue
        seq = read_sequence(path)
        p_l, p_g = PointsSeq.load(learned / "recon" / "points.npz"), PointsSeq.load(gt / "recon" / "points.npz")
        k = (np.asarray(p_l.info["depth_m"]) / np.asarray(p_g.info["depth_m"]))[:, None, None].astype(np.float32)
        r = TrackResult.load(gt / "result.npz")
        r_l = TrackResult.load(learned / "result.npz")
        sets = {
            "HDM per frame, GT depth": (p_g.human_points, p_g.object_points, None),
            "HDM per frame, GT depth x (learned / GT)": (p_g.human_points * k, p_g.object_points * k, None),
            "HDM per frame, learned depth": (p_l.human_points, p_l.object_points, None),
            "track, GT depth": (r.human_vertices, r.object_points_cam(), r.human_faces),
            "track, GT depth x (learned / GT)": (r.human_vertices * k, r.object_points_cam() * k, r.human_faces),
            "track, learned depth": (r_l.human_vertices, r_l.object_points_cam(), r_l.human_faces),
        }
        for name, (h, o, f) in sets.items():
            rows.setdefault(name, []).append(_scores(seq, h, o, f))
        print(f"{path.name}: learned / GT depth {float(k.mean()):.3f}", flush=True)
    if not rows:
        raise SystemExit("no sequence had both runs")
    n = len(next(iter(rows.values())))
    ms = (time.perf_counter() - t0) * 1000 / n / len(rows)
    print(f"{n} {args.split} sequences of {args.dataset.name}, F@1cm normalized\n\n| points | human | object | combined |\n|---|---|---|---|")
    for name, v in rows.items():
        print(f"| {name} | " + " | ".join(f"{x:.3f}" for x in np.mean(v, 0)) + " |")
    record([("depth bias (scoring, ms per set)", f"{name}: F@1cm h/o/c " + " / ".join(f"{x:.3f}" for x in np.mean(v, 0))
             + f" ({n} {args.split} seqs of {args.dataset.name})", ms, None) for name, v in rows.items()])  # fmt: skip


if __name__ == "__main__":
    main()
