"""Per-frame reconstruction on ProciGen-Video test sequences: F@1cm human / object / combined
(normalized protocol) and seconds per frame of HDM (several DDIM settings, the stage-1-only
ablation), the depth-map model (``depthmaps ...`` settings) and noisy-gt, all in one process.

Run: ``python benchmarks/bench_hdm.py --dataset DS`` with DS from
``intertrack synth --out DS --split test --sequences 10 --seed 1``. Frames: every ``--frame-stride``-th
frame of every sequence (the F-scores are per-frame means over those). ``--depth learned`` (default)
places the points with the learned depth, as `intertrack track` does; ``--depth gt`` uses the GT depth, as
HDM's BEHAVE numbers do (the normalized protocol then scores shape and layout alone). The metric
protocol's Chamfer (cm) shows what the learned depth costs. Writes ``runs/bench_hdm/results.{json,md}``
and writes the seconds per frame into docs/results.md (one row per setting, depth and seed).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from intertrack.data.sequence import find_sequences, read_sequence
from intertrack.eval.protocols import Part, evaluate_sequence
from intertrack.recon.depthmaps import DepthMapsConfig, depthmap_points
from intertrack.recon.hdm import HDMConfig, hdm_points
from intertrack.recon.noisy_gt import NoisyGTConfig, noisy_gt_points

from common import record

SETTINGS = {
    "hdm 25+15 (default)": HDMConfig(),
    "hdm 25+10": HDMConfig(stage2_steps=10),
    "hdm 25+20": HDMConfig(stage2_steps=20),
    "no silhouette snapping": HDMConfig(snap=False),
    "stage 1 only (25)": HDMConfig(stage2=False),
    "hdm 10+5": HDMConfig(steps=10, stage2_steps=5),
    "hdm 50+20": HDMConfig(steps=50, stage2_steps=20),
    "eta 0 (deterministic DDIM)": HDMConfig(eta=0.0),
    "eta 0.5": HDMConfig(eta=0.5),
    "one sample of 2048": HDMConfig(stage1_points=2048),
    "2 samples of 2048": HDMConfig(samples=2, stage1_points=2048),
    "2 samples of 4096": HDMConfig(samples=2),
    "3 samples of 2048": HDMConfig(samples=3, stage1_points=2048),
    "no silhouette guidance": HDMConfig(guide=False),
    "depthmaps (default)": DepthMapsConfig(),
    "depthmaps visible pixels only": DepthMapsConfig(amodal=False),
    "depthmaps without the mirrored pass": DepthMapsConfig(mirror=False),
    "depthmaps the same number per pixel": DepthMapsConfig(area_weighted=False),
    "depthmaps area clip 2": DepthMapsConfig(area_clip=2.0),
    "depthmaps area clip 8": DepthMapsConfig(area_clip=8.0),
}


def _score(points, seq, frames) -> dict:
    gh, go = seq.gt_human(), seq.gt_object()
    gt_h = Part(gh.vertices[frames], gh.faces)
    gt_o = Part(go.vertices_cam()[frames], go.faces)
    out = {}
    for protocol in ("normalized", "metric"):
        s = evaluate_sequence(Part(points.human_points), Part(points.object_points), gt_h, gt_o, protocol=protocol,
                              thresholds=(0.01,)).per_frame  # fmt: skip
        out[protocol] = {p: {k: v.tolist() for k, v in m.items()} for p, m in s.items()}
    return out


def _mean(per_seq: list[dict], protocol: str, part: str, key: str) -> float:
    """Mean over all scored frames of all sequences."""
    return float(np.mean([x for s in per_seq for x in s[protocol][part][key]]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--sequences", type=int, default=None)
    ap.add_argument("--frame-stride", type=int, default=16)
    ap.add_argument("--depth", choices=("learned", "gt"), default="learned")
    ap.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated names of SETTINGS to run")
    ap.add_argument("--seed", type=int, default=0, help="HDM's sampling seed (reruns with others show the scatter)")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_hdm"))
    ap.add_argument("--weights-stage1", type=Path, default=None, help="stage-1 weights to score (default: the packaged ones)")
    ap.add_argument("--weights-stage2", type=Path, default=None, help="stage-2 weights to score (default: the packaged ones)")
    ap.add_argument("--depthmaps-weights", type=Path, default=None, help="depth-map weights to score (default: the packaged ones)")
    args = ap.parse_args()
    weights = {"weights_stage1": args.weights_stage1, "weights_stage2": args.weights_stage2}
    seqs = find_sequences(args.dataset, args.split)[: args.sequences]
    if not seqs:
        raise SystemExit(f"no {args.split} sequences in {args.dataset}")
    names = [s.strip() for s in args.settings.split(",") if s.strip()]
    runs: dict[str, dict] = {}
    for name in ["noisy-gt", *names]:
        per_seq, secs, nframes = [], 0.0, 0
        for sd in seqs:
            seq = read_sequence(sd)
            frames = list(range(0, len(seq), args.frame_stride))
            t0 = time.perf_counter()
            if name == "noisy-gt":
                p = noisy_gt_points(seq, NoisyGTConfig(), progress=False)
                p = replace(p, human_points=p.human_points[frames], object_points=p.object_points[frames])
            elif isinstance(SETTINGS[name], DepthMapsConfig):
                cfg = replace(SETTINGS[name], depth=args.depth, seed=args.seed, weights=args.depthmaps_weights)
                p = depthmap_points(seq, cfg, frames=frames, progress=False)
            else:
                p = hdm_points(seq, replace(SETTINGS[name], depth=args.depth, seed=args.seed, **weights), frames=frames, progress=False)
            secs += time.perf_counter() - t0
            nframes += len(frames)
            per_seq.append(_score(p, seq, frames))
        runs[name] = {"seconds_per_frame": secs / nframes, "frames": nframes,
                      **{part: _mean(per_seq, "normalized", part, "fscore@0.01") for part in ("human", "object", "combined")},
                      "metric_chamfer_cm": _mean(per_seq, "metric", "combined", "chamfer")}  # fmt: skip
        print(name, json.dumps(runs[name]), flush=True)
    named = ", ".join(f"{k} {v}" for k, v in {**weights, "depthmaps": args.depthmaps_weights}.items() if v)
    lines = [f"Per frame{' (' + named + ')' if named else ''}, {len(seqs)} {args.split} sequences, every "
             f"{args.frame_stride}th frame, depth {args.depth} "
             f"(F@1cm, normalized protocol; 2-core CPU, {torch.get_num_threads()} threads)", "",
             "| source | human | object | combined | metric Chamfer (cm) | s / frame |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in runs.items():
        lines.append(f"| {name} | {r['human']:.3f} | {r['object']:.3f} | {r['combined']:.3f} | {r['metric_chamfer_cm']:.1f} | "
                     f"{r['seconds_per_frame']:.2f} |")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(runs, indent=1))
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    record([("depthmaps per frame" if name.startswith("depthmaps") else "hdm per frame", f"{name}{f', seed {args.seed}' if args.seed else ''}{', ' + named if named else ''}, depth {args.depth}: F@1cm comb {runs[name]['combined']:.3f} ({runs[name]['frames']} "
             f"{args.split} frames of {args.dataset.name})", runs[name]["seconds_per_frame"] * 1000, None) for name in names])  # fmt: skip


if __name__ == "__main__":
    main()
