"""`intertrack prepare` on ProciGen-Video sequences used as plain videos: only rgb.png goes in,
with one box on frame 0 (the GT object mask's box grown by 5% + 3 px, as a user would draw it);
the GT masks score the result. Prints per-sequence mean IoU of the person and object masks per
frame, the checks that fired, and frames per second.

Run: ``python benchmarks/bench_prepare.py --dataset DS/test [--per-category 1] [--qc warn]``.

``--track RUNS`` goes on from the clip to the tracked result: each prepared sequence (the clip's
masks, the GT K) gets the GT of its source for scoring and is tracked by ``intertrack track``
(HDM points, all stages) into ``RUNS/<name>/prepared``; the source with its GT masks is tracked
into ``RUNS/<name>/gt-masks``. A second table gives F@1cm (normalized) of both: what the
front-end's masks cost the tracker.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = (a | b).sum()
    return float((a & b).sum() / u) if u else 1.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, required=True, help="a folder of sequences (e.g. DS/test)")
    ap.add_argument("--per-category", type=int, default=1, help="sequences per category")
    ap.add_argument("--names", default=None, help="only these comma-separated sequence names")
    ap.add_argument("--qc", choices=("warn", "stop"), default="warn")
    ap.add_argument("--max-side", type=int, default=640)
    ap.add_argument("--track", type=Path, default=None, help="also track each prepared clip and its source into this folder")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    from intertrack.data import read_sequence
    from intertrack.prepare.run import PrepareConfig, PrepareQCError, prepare_video

    seqs, seen = [], defaultdict(int)
    for d in sorted(p for p in args.dataset.iterdir() if (p / "sequence.json").is_file()):
        cat = read_sequence(d, validate=False).meta.category
        if args.names and d.name not in args.names.split(","):
            continue
        if seen[cat] < args.per_category:
            seen[cat] += 1
            seqs.append(d)
    print("| sequence | category | person IoU | object IoU | object IoU, last frame | frames failing a check | first stop (--qc stop) | frames/s |")
    print("|---|---|---|---|---|---|---|---|")
    rows, tracked = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for d in seqs:
            gt = read_sequence(d, validate=False)
            ys, xs = np.nonzero(gt.frame(0).object_mask)
            x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
            mw, mh = int(0.05 * (x1 - x0)) + 3, int(0.05 * (y1 - y0)) + 3
            box = f"{max(0, x0 - mw)},{max(0, y0 - mh)},{x1 - x0 + 1 + 2 * mw},{y1 - y0 + 1 + 2 * mh}"
            out = Path(tmp) / d.name
            stop = "-"
            if args.qc == "stop":
                try:
                    prepare_video(f"{d}/frames/*/rgb.png", out / "stop", box=box, fps=gt.meta.fps, progress=False,
                                  K=gt.meta.K, config=PrepareConfig(max_side=args.max_side))  # fmt: skip
                except PrepareQCError as e:
                    stop = str(e.frame)
            t0 = time.perf_counter()
            try:
                r = prepare_video(f"{d}/frames/*/rgb.png", out / "warn", box=box, fps=gt.meta.fps, progress=False,
                                  K=gt.meta.K, config=PrepareConfig(qc="warn", max_side=args.max_side))  # fmt: skip
            except ValueError as e:  # what a user would see, e.g. GrabCut finding nothing in a small box
                print(f"| {d.name} | {gt.meta.category} | - | - | - | - | - | failed: {e} |", flush=True)
                continue
            wall = time.perf_counter() - t0
            p = read_sequence(out / "warn")
            hi = [_iou(p.frame(i).human_mask, gt.frame(i).human_mask) for i in range(len(gt))]
            oi = [_iou(p.frame(i).object_mask, gt.frame(i).object_mask) for i in range(len(gt))]
            rows.append((gt.meta.category, np.mean(hi), np.mean(oi), r.fps))
            if args.track:
                tracked.append((d.name, *_track_both(d, out / "warn", args.track / d.name)))
            print(f"| {d.name} | {gt.meta.category} | {np.mean(hi):.3f} | {np.mean(oi):.3f} | {oi[-1]:.3f} | "
                  f"{len(r.qc_failed)} | {stop} | {r.fps:.1f} ({len(gt) / wall:.1f} with start-up) |", flush=True)  # fmt: skip
    if not rows:
        return
    a = np.array([r[1:] for r in rows])
    print(f"| **mean of {len(rows)}** | | **{a[:, 0].mean():.3f}** | **{a[:, 1].mean():.3f}** | | | | {a[:, 2].mean():.1f} |")
    if tracked:
        print("\nTracked (HDM points, all stages; F@1cm normalized, human / object / combined):\n")
        print("| sequence | GT masks: per-frame | GT masks: tracked | prepared: per-frame | prepared: tracked |")
        print("|---|---|---|---|---|")
        mean = ("**mean**", *(np.mean([t[k] for t in tracked], 0) for k in (1, 2)))
        for name, g, p in [*tracked, mean]:
            print(f"| {name} | " + " | ".join("/".join(f"{x:.3f}" for x in v) for v in (g[:3], g[3:], p[:3], p[3:])) + " |")


def _scores(metrics: dict) -> np.ndarray:
    """(input human, object, combined, tracked human, object, combined) F@1cm, normalized."""
    return np.array([metrics[run]["normalized"][part]["fscore@0.01"] for run in ("input_points", "tracked")
                     for part in ("human", "object", "combined")])  # fmt: skip


def _track_both(source: Path, prepared: Path, runs: Path) -> tuple[np.ndarray, np.ndarray]:
    """Track the source (GT masks) and the prepared clip (its own masks, the source's GT copied in
    for scoring); their F-scores."""
    from intertrack.pipeline import TrackConfig, run_track

    seq = runs / "prepared-seq"
    if seq.exists():
        shutil.rmtree(seq)
    shutil.copytree(prepared, seq)
    shutil.copytree(source / "gt", seq / "gt")
    meta = json.loads((seq / "sequence.json").read_text())
    meta["body_model"] = json.loads((source / "sequence.json").read_text()).get("body_model", "anny")
    (seq / "sequence.json").write_text(json.dumps(meta, indent=1))
    cfg = TrackConfig(overlay=False, recording=False, protocols=("normalized",))
    return (_scores(run_track(source, runs / "gt-masks", cfg)), _scores(run_track(seq, runs / "prepared", cfg)))


if __name__ == "__main__":
    main()
