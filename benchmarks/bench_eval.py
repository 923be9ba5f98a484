"""The evaluation of a finished tracking run (what `intertrack track` does after its stages:
every protocol for the track and for its input points, and the rotation errors), timed against
the previous implementation kept here, in the same process; the metrics must come out the same
(to 1e-9: ``normalized`` now divides the metric distances by the frame's scale instead of
searching scaled copies of the points).

Baseline: each protocol on its own, drawing its own samples, the combined part searched as the
union of the parts (two KD-tree searches of twice the size per frame). Now
(``eval.protocols.evaluate_protocols``): the samples drawn once per sample count, the search of
``metric`` shared with ``normalized``, the combined distances from the parts' trees
(``part_distances``: the other part searched only where it could be nearer).

Run: ``python benchmarks/bench_eval.py RUN [RUN ...]`` (run folders of `intertrack track` with
a GT sequence; ``--no-record`` to only print).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

import intertrack.eval.track as eval_track
from intertrack.data.result import TrackResult
from intertrack.data.sequence import IntertrackSequence
from intertrack.eval.protocols import (
    DEFAULT_THRESHOLDS,
    Part,
    SequenceScores,
    _normalize_frames,
    align_windows,
    frame_scores,
)
from intertrack.ops.knn import nearest
from intertrack.recon.points import PointsSeq

from common import record


def baseline_protocols(pred_human, pred_object, gt_human, gt_object, *, protocols, num_samples=None, seed=0,
                       window=300):  # fmt: skip
    """The previous implementation (no correspondences, as `intertrack track` calls it): every
    protocol on its own, the combined part searched as the union of the parts."""
    out = {}
    for protocol in protocols:
        thr = DEFAULT_THRESHOLDS[protocol]
        n = num_samples or (10_000 if protocol == "procrustes-window" else 8192)
        g = torch.Generator().manual_seed(seed)
        gh, go = gt_human.samples(n, g), gt_object.samples(n, g)
        ph, po = pred_human.samples(n, g), pred_object.samples(n, g)
        chamfer_scale = 100.0
        if protocol == "normalized":
            c, s = _normalize_frames(gh, go)
            gh, go, ph, po = ((x - c) / s[:, None, None] for x in (gh, go, ph, po))
            chamfer_scale = 1.0
        elif protocol in ("procrustes-frame", "procrustes-window"):
            ph, po = align_windows(ph, po, gh, go, 1 if protocol == "procrustes-frame" else window, g)
        scores = SequenceScores(protocol, thr, "")
        for part, pred, gt in [("human", ph, gh), ("object", po, go),
                               ("combined", torch.cat([ph, po], 1), torch.cat([gh, go], 1))]:  # fmt: skip
            scores.per_frame[part] = frame_scores(nearest(pred, gt).dists, nearest(gt, pred).dists, thr, chamfer_scale)
        out[protocol] = scores
    return out


def _evaluate(run: Path) -> dict:
    cfg = json.loads((run / "metrics.json").read_text())
    seq = IntertrackSequence(cfg["sequence"])
    res = TrackResult.load(run / "result.npz")
    pts = PointsSeq.load(run / "recon" / "points.npz")
    obj = Part(res.object_points_cam(), res.object_faces) if res.has_object else None
    return eval_track.evaluate_track(seq, Part(res.human_vertices, res.human_faces), obj, input_human=pts.human_points,
                                     input_object=pts.object_points,
                                     rotations={"tracked": res.R} if res.has_object else None)  # fmt: skip


def _flat(d: dict, prefix: str = "") -> dict[str, float]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for run in args.runs:
        t0 = time.perf_counter()
        new = _evaluate(run)
        t_new = time.perf_counter() - t0
        current = eval_track.evaluate_protocols
        eval_track.evaluate_protocols = baseline_protocols
        try:
            t0 = time.perf_counter()
            old = _evaluate(run)
            t_old = time.perf_counter() - t0
        finally:
            eval_track.evaluate_protocols = current
        a, b = _flat(new), _flat(old)
        if a.keys() != b.keys():
            raise SystemExit(f"{run}: the metrics' keys differ from the baseline's")
        worst = max((abs(a[k] - b[k]) for k in a if not math.isnan(a[k])), default=0.0)
        if worst > 1e-9:
            raise SystemExit(f"{run}: metrics differ from the baseline's (largest difference {worst:g})")
        frames = json.loads((run / "metrics.json").read_text())["num_frames"]
        rows.append(("evaluate_track", f"{run.name}: {frames} frames, 4 protocols x (track, input points)",
                     t_new * 1e3, t_old * 1e3))  # fmt: skip
        print(f"{run}: {t_new:.1f} s (baseline {t_old:.1f} s), the same metrics (largest difference {worst:.1e})")
    if not args.no_record:
        record(rows)


if __name__ == "__main__":
    main()
