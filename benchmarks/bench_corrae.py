"""CorrAE's held-out error split by view: the model card's 256 validation bodies (random Anny bodies,
seed 1,000,003, as ``intertrack train corrae`` validates) seen as in training (80% camera-like views,
20% any rotation), from camera-like views only (what the tracker sees: people upright in a
camera's view) and from any rotation only. Prints mean / 95th-percentile v2v and Chamfer (cm).

Run: ``python benchmarks/bench_corrae.py [--weights W ...]`` (default: the packaged weights).
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import torch

import intertrack.human.corrae_data as corrae_data
from intertrack.human.corrae_train import evaluate_corrae
from intertrack.models.corrae import load_corrae

VIEWS = {"as in training (20% any)": 0.2, "camera-like only": 0.0, "any rotation only": 1.0}
"""Column -> share of uniformly random rotations among the views."""
VAL_SEED = 1_000_003  # the loop seed (0) + 1,000,003, as train_corrae draws its validation bodies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, nargs="+", default=[None], help="CorrAE safetensors (default: packaged)")
    ap.add_argument("--bodies", type=int, default=256)
    ap.add_argument("--num-points", type=int, default=1024, help="input points per body (as trained)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    view_rotations = corrae_data.view_rotations
    print("| weights | " + " | ".join(VIEWS) + " |")
    print("|---|" + "---|" * len(VIEWS))
    for w in args.weights:
        model = load_corrae(w)
        cells = []
        for share in VIEWS.values():
            corrae_data.view_rotations = functools.partial(view_rotations, any_fraction=share)
            try:
                pts, tgt = corrae_data.BodyPointSampler(num_points=args.num_points).sample(
                    args.bodies, torch.Generator().manual_seed(VAL_SEED))
            finally:
                corrae_data.view_rotations = view_rotations
            m = evaluate_corrae(model, pts, tgt)
            cells.append(f"{m['v2v_cm']:.1f} / {m['v2v_cm_p95']:.1f} / {m['chamfer_cm']:.1f}")
        print(f"| {w or 'packaged'} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
