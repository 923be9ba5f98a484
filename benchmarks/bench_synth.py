"""ProciGen-Video generation speed, old look vs new look, in one process: seconds per interaction and
frames per second end to end (optimisation + rendering + sensor + writing) with 1 and with 4 views,
and the per-frame cost of a view (the difference between 4 and 1 views, over the extra frames).

Old look: ``--no-room --no-textures --light random --no-sensor`` (the colour-noise backgrounds and
flat colours of the first generator, with today's colour pipeline); new look: the defaults (room,
floor shadows, occluders, textures, HDRI light, sensor model).

Run: ``python benchmarks/bench_synth.py [--interactions N]`` (appends rows to BENCHMARKS.md and
prints a table).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from intertrack.synth.generate import SynthConfig, _Context, generate_interaction

from common import record

LOOKS = {"old": {"room": False, "textures": False, "light": "random", "sensor": False}, "new": {}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interactions", type=int, default=1, help="interactions per setting")
    ap.add_argument("--frames", type=int, default=64)
    args = ap.parse_args()
    rows, table = [], []
    with tempfile.TemporaryDirectory() as tmp:
        base = SynthConfig(out=Path(tmp), sequences=args.interactions, frames=args.frames, categories=("box", "chair"))
        ctx = _Context(dataclasses.replace(base, room=True))  # one context (the furniture library) serves both looks
        for look, opts in LOOKS.items():
            secs = {}
            for views in (1, 4):
                cfg = dataclasses.replace(base, out=Path(tmp) / f"{look}{views}", views=views, **opts)
                t0 = time.perf_counter()
                for i in range(args.interactions):
                    generate_interaction(i, cfg, ctx)
                secs[views] = (time.perf_counter() - t0) / args.interactions
            per_view_frame = (secs[4] - secs[1]) / (3 * args.frames)
            fps = {v: v * args.frames / s for v, s in secs.items()}
            table.append((look, secs[1], fps[1], secs[4], fps[4], per_view_frame * 1000))
            rows += [(f"synth interaction, {look} look, 1 view", f"{args.frames} frames, {base.width}x{base.height}: {fps[1]:.2f} frames/s end to end", secs[1] * 1000, None),
                     (f"synth interaction, {look} look, 4 views", f"{4 * args.frames} frames: {fps[4]:.2f} frames/s end to end", secs[4] * 1000, None),
                     (f"synth view frame, {look} look", "render + sensor + write, per frame of an extra view", per_view_frame * 1000, None)]  # fmt: skip
    record(rows)
    print("| look | s / interaction, 1 view | frames/s | s / interaction, 4 views | frames/s | ms per extra view frame |")
    print("|---|---|---|---|---|---|")
    for look, s1, f1, s4, f4, ms in table:
        print(f"| {look} | {s1:.1f} | {f1:.2f} | {s4:.1f} | {f4:.2f} | {ms:.0f} |")


if __name__ == "__main__":
    main()
