"""ProciGen-Video generation speed, old look vs new look, in one process: seconds per interaction and
frames per second end to end (optimisation + rendering + sensor + writing) with 1 and with 4 views,
and the per-frame cost of a view (the difference between 4 and 1 views, over the extra frames).

Old look: ``--no-room --no-textures --light random --no-sensor`` (the colour-noise backgrounds and
flat colours of the first generator, with today's colour pipeline); new look: the defaults (room,
floor shadows, occluders, textures, HDRI light, sensor model).

Baseline (``--baseline``, on by default): the new look as the generator ran before the renderer
fixes of 2026-12-15, rebuilt in this process: pyrender's shader programs compiled anew for every
primitive of every pass (its program cache never hit on OSMesa, :func:`intertrack.synth.render.
_cache_programs`), the GL context made anew every 32 frames and every view (what bounded the
memory those programs took), PNGs at zlib level 6.

Run: ``python benchmarks/bench_synth.py [--interactions N]`` (appends rows to BENCHMARKS.md and
prints a table).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import tempfile
import time
from pathlib import Path

from intertrack.synth.generate import SynthConfig, _Context, generate_interaction

from common import record

LOOKS = {"old": {"room": False, "textures": False, "light": "random", "sensor": False}, "new": {},
         "new, baseline": {}}  # fmt: skip


@contextlib.contextmanager
def _as_before(ctx: _Context):
    """The generator before the renderer fixes (see the module doc), for the baseline rows."""
    import intertrack.data.files as files
    import intertrack.synth.generate as generate
    import intertrack.synth.render as render

    cache, level = render._cache_programs, files.PNG_COMPRESS_LEVEL
    r = ctx.renderer
    render_frame, write_view, frames = r.render, generate._write_view, [0]

    def recycled(*a, **k):
        if frames[0] >= 32:
            r.reset()
            frames[0] = 0
        frames[0] += 1
        return render_frame(*a, **k)

    def fresh_view(*a, **k):
        r.reset()
        frames[0] = 0
        return write_view(*a, **k)

    render._cache_programs, files.PNG_COMPRESS_LEVEL = (lambda renderer: None), 6
    r.render, generate._write_view = recycled, fresh_view
    r.reset()  # a context whose program cache misses
    try:
        yield
    finally:
        render._cache_programs, files.PNG_COMPRESS_LEVEL = cache, level
        del r.render
        generate._write_view = write_view
        r.reset()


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
                cfg = dataclasses.replace(base, out=Path(tmp) / f"{look}{views}".replace(", ", "_"), views=views, **opts)
                with _as_before(ctx) if "baseline" in look else contextlib.nullcontext():
                    t0 = time.perf_counter()
                    for i in range(args.interactions):
                        generate_interaction(i, cfg, ctx)
                    secs[views] = (time.perf_counter() - t0) / args.interactions
            per_view_frame = (secs[4] - secs[1]) / (3 * args.frames)
            fps = {v: v * args.frames / s for v, s in secs.items()}
            table.append((look, secs[1], fps[1], secs[4], fps[4], per_view_frame * 1000))
    base_row = {t[0]: t for t in table}.get("new, baseline")
    for look, s1, f1, s4, f4, ms in table:
        b = base_row if look == "new" else None  # the new look's rows carry the baseline's times
        rows += [(f"synth interaction, {look} look, 1 view", f"{args.frames} frames, {base.width}x{base.height}: {f1:.2f} frames/s end to end", s1 * 1000, b and b[1] * 1000),
                 (f"synth interaction, {look} look, 4 views", f"{4 * args.frames} frames: {f4:.2f} frames/s end to end", s4 * 1000, b and b[3] * 1000),
                 (f"synth view frame, {look} look", "render + sensor + write, per frame of an extra view", ms, b and b[5])]  # fmt: skip
    record(rows)
    print("| look | s / interaction, 1 view | frames/s | s / interaction, 4 views | frames/s | ms per extra view frame |")
    print("|---|---|---|---|---|---|")
    for look, s1, f1, s4, f4, ms in table:
        print(f"| {look} | {s1:.1f} | {f1:.2f} | {s4:.1f} | {f4:.2f} | {ms:.0f} |")


if __name__ == "__main__":
    main()
