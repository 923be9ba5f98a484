"""ProciGen-Video generation speed in one process: the interaction optimisation, the cost of one
rendered view frame (render + sensor + writing), and frames per second end to end (optimisation +
rendering + writing) of an interaction written from 1 and from 4 cameras.

Each setting generates ``--interactions`` interactions with 4 views, timing the optimisation and
each view on their own (1 view end to end = optimisation + the first view; 4 views = optimisation +
all four), so that the ratios do not rest on differences of totals taken under changing load.

Settings: the old look (``--no-room --no-textures --light random --no-sensor``: the colour-noise
backgrounds and flat colours of the first generator, with today's colour pipeline); the new look
(the defaults: room, floor shadows, occluders, textures, HDRI light, sensor model); and its
baseline, the new look as the generator ran before the renderer fixes of 2026-12-15, rebuilt in
this process: pyrender's shader programs compiled anew for every primitive of every pass (its
program cache never hit on OSMesa, :func:`intertrack.synth.render._cache_programs`), the GL
context made anew every 32 frames and every view (what bounded the memory those programs took),
PNGs at zlib level 6. ``new, handheld``: the new look with every view filmed handheld
(``--handheld-share 1``: the room rendered every frame instead of once per view), its rows against
the new look's.

``--floor-shadows`` times only a frame's floor shadows (``Renderer._room_with_shadows``: the shadow
pass, its blur, the contact blob and the composite, on a 480x360 frame of an upright 1.7 m person
and a box on a floor, 2.5-4 m away) against the same work over the whole frame as before
2026-12-18 (scipy's blur of the full frame and the full-frame composite; the same bytes).

Run: ``python benchmarks/bench_synth.py [--interactions N] [--frames T] [--looks new "new, handheld"]
[--floor-shadows]`` (writes its rows into docs/results.md and prints a table).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from intertrack.synth.generate import SynthConfig, _Context, generate_interaction

from common import record, timeit

LOOKS = {"old": {"room": False, "textures": False, "light": "random", "sensor": False}, "new": {},
         "new, baseline": {}, "new, handheld": {"handheld_share": 1.0}}  # fmt: skip
BASELINES = {"new": "new, baseline", "new, handheld": "new"}
"""Which setting's rows each setting's rows are compared with."""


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


def _box(ext, centre):
    import trimesh

    m = trimesh.creation.box(extents=ext)
    return np.asarray(m.vertices) + np.asarray(centre), np.asarray(m.faces)


def bench_floor_shadows() -> None:
    """Rows for one frame's floor shadows, on the support box against the whole frame."""
    from scipy import ndimage

    import intertrack.synth.render as render
    from intertrack.structures import Camera
    from intertrack.synth.room import RoomPart

    r = render.Renderer(Camera.from_fov(480, 360, 60))
    floor_v = np.array([[-6.0, 1.0, 0.2], [6.0, 1.0, 0.2], [6.0, 1.0, 12.0], [-6.0, 1.0, 12.0]])
    floor = RoomPart(floor_v, np.array([[0, 1, 2], [0, 2, 3]]), np.tile([180, 180, 180, 255], (4, 1)).astype(np.uint8), 0.8, None, "floor")
    rows = []
    for dist in (2.5, 4.0):
        light = render.Lighting(np.array([-0.5, 1.0, 0.6]) / np.linalg.norm([-0.5, 1.0, 0.6]), 2.5, 0.3)
        view = r.render_room([floor], lighting=light, floor_point=np.array([0.0, 1.0, 0.0]), floor_normal=np.array([0.0, -1.0, 0.0]))
        meshes = (_box((0.5, 1.7, 0.3), (0.0, 0.15, dist)), _box((0.4, 0.3, 0.3), (0.3, 0.85, dist - 0.3)))
        new = timeit(lambda: r._room_with_shadows(view, light, *meshes), repeat=21, warmup=3)  # noqa: B023
        out_new = r._room_with_shadows(view, light, *meshes)
        shaded = int((np.abs(out_new - view.rgb).max(-1) > 1).sum())
        if not shaded:
            raise RuntimeError("no floor pixel was shaded: the benchmark's scene is wrong")
        blur, box = render.gaussian_blur_support, render._support_box
        render.gaussian_blur_support = lambda img, sigma, truncate=4.0: ndimage.gaussian_filter(img, sigma, truncate=truncate)
        render._support_box = lambda img, pad: (0, img.shape[0], 0, img.shape[1]) if img.any() else None
        try:
            old = timeit(lambda: r._room_with_shadows(view, light, *meshes), repeat=21, warmup=3)  # noqa: B023
            same = np.array_equal(out_new, r._room_with_shadows(view, light, *meshes))
        finally:
            render.gaussian_blur_support, render._support_box = blur, box
        rows.append(("synth floor shadows", f"480x360, person at {dist} m: {shaded} px shaded, on the shadows' box vs the whole frame (same bytes: {same})", new, old))
    record(rows)


def main() -> None:
    import intertrack.synth.generate as generate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interactions", type=int, default=1, help="interactions per setting")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--looks", nargs="+", default=list(LOOKS), choices=list(LOOKS), help="settings to run (quote each)")
    ap.add_argument("--floor-shadows", action="store_true", help="time only the floor shadows of a frame (see the module doc)")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as in a generator worker (intertrack.synth.generate._init_worker)
    if args.floor_shadows:
        bench_floor_shadows()
        return
    views, rows, table = 4, [], []
    timings: dict[str, list[float]] = {}
    solve, write_view = generate._solve, generate._write_view

    def timed(key, fn):
        def run(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            timings.setdefault(key, []).append(time.perf_counter() - t0)
            return out

        return run

    with tempfile.TemporaryDirectory() as tmp:
        base = SynthConfig(out=Path(tmp), sequences=args.interactions, frames=args.frames, categories=("box", "chair"), views=views)
        ctx = _Context(dataclasses.replace(base, room=True))  # one context (the furniture library) serves every setting
        for look in args.looks:
            opts = LOOKS[look]
            cfg = dataclasses.replace(base, out=Path(tmp) / look.replace(", ", "_"), **opts)
            timings.clear()
            with _as_before(ctx) if "baseline" in look else contextlib.nullcontext():
                generate._solve, generate._write_view = timed("solve", generate._solve), timed("view", generate._write_view)
                try:
                    for i in range(args.interactions):
                        generate_interaction(i, cfg, ctx)
                finally:
                    generate._solve, generate._write_view = solve, write_view
            opt = float(np.mean(timings["solve"]))
            per_view = np.asarray(timings["view"]).reshape(args.interactions, views)
            frame_ms = 1000 * float(per_view.mean()) / args.frames
            fps1 = args.frames / (opt + float(per_view[:, 0].mean()))
            fps4 = views * args.frames / (opt + float(per_view.sum(1).mean()))
            table.append((look, opt, frame_ms, fps1, fps4))
    by_look = {t[0]: t for t in table}
    for look, _opt, frame_ms, fps1, fps4 in table:
        b = by_look.get(BASELINES.get(look, ""))  # rows carry their baseline's
        tag = f"{look} look, {args.frames} frames, {base.width}x{base.height}"
        rows += [(f"synth view frame, {look} look", "render + sensor + write, per frame of a view", frame_ms, b and b[2]),
                 (f"synth interaction, {look} look, 1 view", f"{tag}: {fps1:.2f} frames/s end to end", 1000 * args.frames / fps1, b and 1000 * args.frames / b[3]),
                 (f"synth interaction, {look} look, 4 views", f"{tag}: {fps4:.2f} frames/s end to end", 1000 * views * args.frames / fps4, b and 1000 * views * args.frames / b[4])]  # fmt: skip
    record(rows)
    print("| setting | optimisation (s) | ms per view frame | frames/s, 1 view | frames/s, 4 views |")
    print("|---|---|---|---|---|")
    for look, opt, frame_ms, fps1, fps4 in table:
        print(f"| {look} | {opt:.1f} | {frame_ms:.0f} | {fps1:.2f} | {fps4:.2f} |")


if __name__ == "__main__":
    main()
