"""The paper's human ablation (its Table 6) on ProciGen-Video test sequences with the noisy-gt source:

    NICP-style registration (no learned correspondence) + our optimisation
    ours: CorrAE + body fit + our optimisation
    CorrAE latent-code optimisation

plus the per-frame input points. Human F@1cm (normalized protocol), Chamfer (normalised x100 and
metric cm) and seconds per frame to get correspondence, all measured in this one run.

Run: ``python benchmarks/bench_human.py --dataset DS [--sequences N]`` (DS from
``intertrack synth --split test``). Writes its row into docs/results.md and
``runs/bench_human/results.{json,md}``; the last line printed is the speed ratio NICP / ours.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from intertrack.data.sequence import find_sequences
from intertrack.human.stage import HumanStageConfig
from intertrack.pipeline import TrackConfig, run_track
from intertrack.recon.noisy_gt import NoisyGTConfig

from common import record

METHODS = {"nicp": "NICP-style + our opt.", "latent": "ours, opt. latent", "corrae": "ours (CorrAE + body opt.)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--sequences", type=int, default=None, help="first N sequences of the split (default: all)")
    ap.add_argument("--methods", default="nicp,latent,corrae")
    ap.add_argument("--severity", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_human"))
    args = ap.parse_args()
    seqs = find_sequences(args.dataset, args.split)[: args.sequences]
    if not seqs:
        raise SystemExit(f"no {args.split} sequences in {args.dataset}")
    methods = [m.strip() for m in args.methods.split(",")]
    rows: dict[str, list[dict]] = {m: [] for m in ["input", *methods]}
    t_start = time.time()
    for seq in seqs:
        for m in methods:
            cfg = TrackConfig(stages=("recon", "human"), recon="noisy-gt", noisy=NoisyGTConfig(severity=args.severity),
                              human=HumanStageConfig(method=m), overlay=False, recording=False,
                              protocols=("normalized", "metric"))  # fmt: skip
            run = args.out / seq.name / m
            met = run_track(seq, run, cfg)
            n = met["num_frames"]
            with np.load(run / "human" / "track.npz") as d:
                timings = json.loads(str(d["timings"]))
            rows[m].append({"seq": seq.name, **met["tracked"]["normalized"]["human"],
                            "metric_chamfer_cm": met["tracked"]["metric"]["human"]["chamfer"],
                            "corr_s_per_frame": timings["correspondence"] / n,
                            "total_s_per_frame": timings["total"] / n})  # fmt: skip
            print(f"{seq.name} {m}: F@1cm {met['tracked']['normalized']['human']['fscore@0.01']:.3f} "
                  f"input {met['input_points']['normalized']['human']['fscore@0.01']:.3f}  ({time.time() - t_start:.0f} s)", flush=True)
        rows["input"].append({"seq": seq.name, **met["input_points"]["normalized"]["human"],
                              "metric_chamfer_cm": met["input_points"]["metric"]["human"]["chamfer"]})  # fmt: skip

    def mean(m: str, k: str) -> float:
        return float(np.mean([r[k] for r in rows[m]]))

    lines = [f"Human ablation on {len(seqs)} ProciGen-Video {args.split} sequences, noisy-gt severity {args.severity}",
             "", "| method | F@1cm (normalized) | F@2cm | Chamfer (norm. x100) | Chamfer (metric, cm) | correspondence s/frame | total s/frame |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    lines.append(f"| per-frame input points | {mean('input', 'fscore@0.01'):.3f} | {mean('input', 'fscore@0.02'):.3f} | "
                 f"{100 * mean('input', 'chamfer'):.2f} | {mean('input', 'metric_chamfer_cm'):.2f} | - | - |")
    for m in methods:
        lines.append(f"| {METHODS[m]} | {mean(m, 'fscore@0.01'):.3f} | {mean(m, 'fscore@0.02'):.3f} | {100 * mean(m, 'chamfer'):.2f} | "
                     f"{mean(m, 'metric_chamfer_cm'):.2f} | {mean(m, 'corr_s_per_frame'):.4f} | {mean(m, 'total_s_per_frame'):.3f} |")
    table = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.md").write_text(table + "\n")
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    print(table)
    if "nicp" in methods and "corrae" in methods:
        ours, nicp = mean("corrae", "corr_s_per_frame"), mean("nicp", "corr_s_per_frame")
        record([("human correspondence per frame: CorrAE+fit vs NICP-style fit",
                 f"{len(seqs)} test seqs: F@1cm ours {mean('corrae', 'fscore@0.01'):.3f} / NICP {mean('nicp', 'fscore@0.01'):.3f}",
                 ours * 1000, nicp * 1000)])  # fmt: skip
        print(f"speed ratio NICP-style / CorrAE correspondence: {nicp / ours:.1f}x ({nicp:.3f} s vs {ours:.3f} s per frame)")


if __name__ == "__main__":
    main()
