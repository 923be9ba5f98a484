"""`make demo`: the bundled example clip through the tool as a user runs it, with the defaults.

    intertrack prepare examples/backpack_carry/clip.mp4 --out runs/demo/seq --box X,Y,W,H --K FX,FY,CX,CY
    (the clip's ground truth copied into runs/demo/seq/gt/, so that the run can be scored)
    intertrack track runs/demo/seq --out runs/demo/track

and ends by saying where the overlay and the recording are and how the track scores beside its
per-frame input. Each command is printed before it runs; a rerun resumes (both commands cache).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(cmd: list[str]) -> None:
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    res = subprocess.run(cmd, check=False)
    if res.returncode != 0:
        sys.exit(f"demo: the command above failed (exit {res.returncode})")


def scores_table(metrics: dict) -> str:
    rows = ["| F@1cm, normalized protocol | human | object | combined |", "|---|---|---|---|"]
    for key, name in (("input_points", "per-frame input"), ("tracked", "track")):
        m = metrics[key]["normalized"]
        rows.append(f"| {name} | " + " | ".join(f"{m[p]['fscore@0.01']:.3f}" for p in ("human", "object", "combined")) + " |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", type=Path, default=ROOT / "examples" / "backpack_carry")
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    ap.add_argument("--intertrack", default=str(Path(sys.executable).parent / "intertrack"))
    args = ap.parse_args()
    ex = json.loads((args.example / "example.json").read_text())
    seq, run_dir = args.out / "seq", args.out / "track"
    t0 = time.time()
    run([args.intertrack, "prepare", str(args.example / ex["video"]), "--out", str(seq), "--box", ex["box"],
         "--K", ex["K"], "--category", ex["category"]])  # fmt: skip
    print(f"(copying the clip's ground truth to {seq / 'gt'} so that the track can be scored)", flush=True)
    shutil.copytree(args.example / "gt", seq / "gt", dirs_exist_ok=True)
    run([args.intertrack, "track", str(seq), "--out", str(run_dir)])
    metrics = json.loads((run_dir / "metrics.json").read_text())
    print(f"\ndemo done in {time.time() - t0:.0f} s")
    print(f"  the sequence intertrack prepare made: {seq} (contact sheet {seq / 'preview.png'})")
    print(f"  overlay: {run_dir / 'overlay.mp4'} (first frame {run_dir / 'overlay.png'})")
    print(f"  recording: {run_dir / 'result.rrd'} (open with `rerun {run_dir / 'result.rrd'}`)")
    print(f"  result: {run_dir / 'result.npz'}, scores {run_dir / 'metrics.json'}\n")
    print(scores_table(metrics))


if __name__ == "__main__":
    main()
