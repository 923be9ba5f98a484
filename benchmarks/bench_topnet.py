"""TOPNet's object rotation on ProciGen-Video test splits: Chamfer (cm, the paper's form) / degrees per
category and mean, for several weight files, with GT bodies and GT visibility as input (window 64,
stride 1, SO(3) averaging), as the model card's test tables.

Run: ``python benchmarks/bench_topnet.py --dataset DS [DS2 ...] --weights A.safetensors [B ...]`` with
DS from ``intertrack synth --out DS --split test --sequences 10 --seed 1`` (default weights: the three
packaged files). Writes ``runs/bench_topnet/results.{json,md}`` and writes the milliseconds per
frame of each model into docs/results.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from intertrack.object.rotation import load_topnet
from intertrack.object.topnet_data import TopNetCache, build_cache
from intertrack.object.topnet_train import evaluate_topnet

from common import record

WEIGHTS = Path(__file__).resolve().parent.parent / "src" / "intertrack" / "weights"
DEFAULT = [WEIGHTS / f"topnet{s}.safetensors" for s in ("", "_frame", "_nohuman")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, nargs="+", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--weights", type=Path, nargs="+", default=DEFAULT)
    ap.add_argument("--window", type=int, default=64)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_topnet"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    results, rows, lines = {}, [], []
    for ds in args.dataset:
        cache = TopNetCache(build_cache(ds, args.split, args.out / f"cache_{ds.name}_{args.split}.npz", image_size=64,
                                        context=1.25, object_points=2048, progress=False))  # fmt: skip
        frames = cache.num_frames
        for w in args.weights:
            model = load_topnet(w)
            t0 = time.perf_counter()
            r = evaluate_topnet(model, cache, window=args.window)
            ms = (time.perf_counter() - t0) * 1000 / frames
            label = f"{w.parent.name}/{w.name}"
            results[f"{ds.name}/{label}"] = r
            cats = sorted(r["categories"])
            lines.append(f"| {ds.name} | {label} | " + " | ".join(
                f"{r['categories'][c]['chamfer_cm']:.2f} / {r['categories'][c]['deg']:.1f}" for c in cats)
                + f" | **{r['chamfer_cm']:.2f} / {r['deg']:.1f}** |")  # fmt: skip
            rows.append(("topnet rotation", f"{label} on {ds.name}/{args.split} ({frames} frames, GT bodies): "
                         f"{r['chamfer_cm']:.2f} cm / {r['deg']:.1f} deg", ms, None))  # fmt: skip
            print(lines[-1], flush=True)
    header = ["| data | weights | " + " | ".join(cats) + " | mean |", "|---|---|" + "---|" * (len(cats) + 1)]
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    (args.out / "results.md").write_text("\n".join(header + lines) + "\n")
    print("\n".join(header + lines))
    record(rows)


if __name__ == "__main__":
    main()
