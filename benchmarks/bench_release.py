"""The synthetic generator's last step of each interaction, :func:`~intertrack.synth.motion.solve.
release_penetration` (the held object moved off the rendered body), with its nearest-surface search
bounded to the contact range (``contact_range=0.05``, the default: vertices outside the object and
farther than 5 cm from it are not searched) against the unbounded search (``contact_range=None``,
every vertex within the object's diagonal), on the same solved interactions in one process. The
two must give the same translations and the same contacts (checked here, bit for bit).

Run: ``python benchmarks/bench_release.py [--categories chair table box toolbox]`` (writes its rows
into docs/results.md).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from intertrack.synth.generate import (
    SynthConfig,
    _Context,
    _solve,
    draw_interaction,
    interaction_sdf,
)
from intertrack.synth.motion.solve import release_penetration

from common import record


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--categories", nargs="+", default=["chair", "table", "box", "toolbox"])
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)  # as in a generator worker
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SynthConfig(out=Path(tmp), sequences=1, seed=args.seed, categories=tuple(args.categories))
        ctx = _Context(cfg)
        for index in range(len(args.categories)):
            category, instance_id, family, rng, gen = draw_interaction(index, cfg, ctx)
            it = _solve(index, "bench", category, instance_id, family, cfg, ctx, rng, gen)
            sdf = interaction_sdf(it.obj.mesh, index)
            # the solved translations are already released: start again from them, as _solve did from its own
            args_ = (it.v_world, it.sol.R_obj, it.sol.t_obj, sdf, np.asarray(it.script.moving, bool), it.obj.mesh.vertices)
            out = {}
            for name, rng_ in (("unbounded", None), ("bounded", 0.05)):
                t0 = time.perf_counter()
                t_free, d = release_penetration(*args_, contact_range=rng_)
                out[name] = (1000 * (time.perf_counter() - t0), t_free, (d < 0.02).numpy())
            same = np.array_equal(out["bounded"][1], out["unbounded"][1]) and np.array_equal(out["bounded"][2], out["unbounded"][2])
            if not same:
                raise SystemExit(f"{category}: the bounded search changed the result")
            case = f"{category} {family}, {cfg.frames} frames, {it.v_world.shape[1]} vertices: same translations and contacts"
            rows.append((f"synth release_penetration, {category}", case, out["bounded"][0], out["unbounded"][0]))
    record(rows)


if __name__ == "__main__":
    main()
