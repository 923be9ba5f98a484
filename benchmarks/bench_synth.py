"""ProciGen-Video generation speed: seconds per 64-frame sequence (default settings) and rendered
frames per second. Run: ``python benchmarks/bench_synth.py`` (appends rows to BENCHMARKS.md)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from intertrack.synth.generate import SynthConfig, _Context, generate_interaction

from common import record


def main(n: int = 2) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SynthConfig(out=Path(tmp), sequences=n, categories=("box", "chair"))
        ctx = _Context(cfg)
        t0 = time.perf_counter()
        paths = [p for i in range(n) for p in generate_interaction(i, cfg, ctx)]
        per_seq = (time.perf_counter() - t0) / n
        # rendering alone: re-render the first sequence's GT
        from intertrack.data import read_sequence

        s = read_sequence(paths[0])
        h, o = s.gt_human(), s.gt_object()
        from intertrack.synth.appearance import body_appearance
        from intertrack.synth.render import Lighting

        body = body_appearance(ctx.full, np.random.default_rng(0))
        oc = np.full((len(o.canonical_vertices), 4), 200, np.uint8)
        light = Lighting(np.array([0.0, 0.5, 1.0]))
        t0 = time.perf_counter()
        for t in range(len(s)):
            ctx.renderer.render((h.vertices[t], h.faces, body.colors, body.roughness), (o.vertices_cam(t), o.faces, oc), lighting=light)
        fps = len(s) / (time.perf_counter() - t0)
    record([
        ("synth sequence", f"{cfg.frames} frames, {cfg.width}x{cfg.height}, {cfg.optimisation_steps} optimisation steps", per_seq * 1000, None),
        ("synth rendering", f"{cfg.width}x{cfg.height}, rgb+depth+masks (3 passes): {fps:.1f} frames/s", 1000 / fps, None),
    ])  # fmt: skip


if __name__ == "__main__":
    main()
