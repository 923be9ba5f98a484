"""PVCNN's trilinear devoxelization on a CPU: the sparse-matrix product (``devoxelize``'s path for
network inputs) against the 8 gathers it replaced (``_devoxelize_gather``, still the path when the
points need a gradient), in the same process, one thread:

- ``devoxelize`` alone at CorrAE's three PVConv sizes, forward and forward + backward;
- a CorrAE training step (batch 32, 1,024 points, forward + backward) and a CorrAE forward;
- HDM training steps of both stages (batch 8, 2,048 points, the defaults of ``intertrack train
  hdm``) on frames of a crop cache (``--hdm-cache OUT/train112.npz``, which that command builds);
- HDM on two frames of a sequence (``--sequence SEQ``; the packaged weights, default DDIM steps),
  with the mean Chamfer distance between the two paths' points. They are two samples, not one:
  farthest point sampling in HDM's set abstractions picks other points when a distance changes in
  the 7th digit, and the denoising trajectory follows (each path alone gives the same bytes run
  after run); ``bench_hdm.py`` on 40 test frames scores both alike.

Run: ``python benchmarks/bench_pvcnn.py [--hdm-cache CACHE] [--sequence DS/test/00000_chair_push]``;
appends rows to BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import intertrack.models.pvcnn as pvcnn
from intertrack.models import CorrAE, CorrAEConfig

from common import record

SPARSE, GATHER = pvcnn.devoxelize, pvcnn._devoxelize_gather


def _with(fn, body):
    """Run ``body()`` with PVConv's devoxelization swapped for ``fn``."""
    pvcnn.devoxelize = fn
    try:
        return body()
    finally:
        pvcnn.devoxelize = SPARSE


def _paired(a, b, repeat: int) -> tuple[float, float]:
    """Median ms of ``a()`` and of ``b()``, timed in turns (one warm-up each) so that a slow spell
    of the machine hits both."""
    a(), b()
    ta, tb = [], []
    for _ in range(repeat):
        for f, ts in ((a, ta), (b, tb)):
            t0 = time.perf_counter()
            f()
            ts.append((time.perf_counter() - t0) * 1000)
    return float(np.median(ta)), float(np.median(tb))


def _hdm_training(cache_path: Path, repeat: int) -> list[tuple]:
    """Forward + backward of both stages' training losses on one fixed batch of the cache."""
    from intertrack.models.hdm import HDMStage1, HDMStage2
    from intertrack.recon.hdm_data import HDMCache
    from intertrack.recon.hdm_train import (
        HDMTrainConfig,
        net_config,
        stage1_batch,
        stage1_loss,
        stage2_batch,
        stage2_loss,
    )

    cfg = HDMTrainConfig(data=(cache_path.parent,))
    cache = HDMCache(cache_path)
    rng = np.random.default_rng(0)
    idx = rng.choice(len(cache), cfg.batch, replace=False)
    torch.manual_seed(0)
    s1, s2 = HDMStage1(net_config(cfg)), HDMStage2(net_config(cfg))
    b1 = stage1_batch(cache, idx, cfg.points, rng)[:4]
    b2 = stage2_batch(cache, idx, cfg.points // 2, rng, cfg.part_jitter)

    def step1():
        s1.zero_grad()
        stage1_loss(s1, *b1, cfg, torch.Generator().manual_seed(0))[0].backward()

    def step2():
        s2.zero_grad()
        stage2_loss(s2, *b2, torch.Generator().manual_seed(0))[0].backward()

    rows = []
    for name, body in (("HDM stage-1 training step", step1), ("HDM stage-2 training step", step2)):
        t = _paired(lambda body=body: _with(SPARSE, body), lambda body=body: _with(GATHER, body), repeat)
        rows.append((name, f"batch {cfg.batch}, {cfg.points} points, {cfg.image_size} px crops", *t))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path, default=None, help="also time HDM on two frames of this sequence")
    ap.add_argument("--hdm-cache", type=Path, default=None, help="also time HDM training steps on this crop cache")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    rows = []
    for c, r in ((32, 12), (64, 8), (128, 4)):
        grid = torch.randn(32, c, r, r, r, generator=g)
        pts = torch.rand(32, 1024, 3, generator=g) * 2 - 1
        diff = (SPARSE(grid, pts) - GATHER(grid, pts)).abs().max().item()

        def fwd_bwd(fn, grid=grid, pts=pts):
            x = grid.clone().requires_grad_(True)
            fn(x, pts).sum().backward()

        case = f"B 32, C {c}, R {r}, 1,024 points (max |diff| {diff:.1e})"
        rows.append(("devoxelize forward", case, *_paired(lambda grid=grid, pts=pts: SPARSE(grid, pts),
                                                          lambda grid=grid, pts=pts: GATHER(grid, pts), args.repeat)))  # fmt: skip
        rows.append(("devoxelize forward + backward", case,
                     *_paired(lambda: fwd_bwd(SPARSE), lambda: fwd_bwd(GATHER), args.repeat)))  # fmt: skip
    torch.manual_seed(0)
    model = CorrAE(CorrAEConfig())
    x = torch.rand(32, 1024, 3, generator=g) * 2 - 1

    def step():
        model.zero_grad()
        model.forward_normalized(x).square().mean().backward()

    def forward():
        with torch.no_grad():
            model.forward_normalized(x)

    for name, body in (("CorrAE training step", step), ("CorrAE forward", forward)):
        t = _paired(lambda body=body: _with(SPARSE, body), lambda body=body: _with(GATHER, body), args.repeat)
        rows.append((name, "batch 32, 1,024 points, 1,229 vertices", *t))
    if args.hdm_cache is not None:
        rows += _hdm_training(args.hdm_cache, args.repeat)
    if args.sequence is not None:
        from intertrack.data.sequence import read_sequence
        from intertrack.recon.hdm import HDMConfig, hdm_points

        seq = read_sequence(args.sequence)
        cfg = HDMConfig()
        frames = [0, len(seq) // 2]
        out, secs = {}, {}
        for fn in (GATHER, SPARSE, GATHER, SPARSE):  # twice each, interleaved: the second of each counts
            t0 = time.perf_counter()
            out[fn] = _with(fn, lambda: hdm_points(seq, cfg, frames=frames, progress=False))
            secs[fn] = time.perf_counter() - t0
        from dataclasses import replace

        from intertrack.ops.knn import chamfer_distance

        other_seed = _with(GATHER, lambda: hdm_points(seq, replace(cfg, seed=cfg.seed + 1), frames=frames, progress=False))

        def cd(a, b) -> str:
            return "/".join(f"{float(chamfer_distance(torch.from_numpy(getattr(a, k)), torch.from_numpy(getattr(b, k))).mean()) * 1000:.1f}"
                            for k in ("human_points", "object_points"))  # fmt: skip

        case = (f"{args.sequence.name}, 2 frames, {cfg.steps} + {cfg.stage2_steps} DDIM steps (Chamfer human/object "
                f"between the paths' samples {cd(out[SPARSE], out[GATHER])} mm; the gather path's at two seeds "
                f"{cd(other_seed, out[GATHER])} mm)")  # fmt: skip
        rows.append(("HDM per-frame recon", case, secs[SPARSE] * 1000, secs[GATHER] * 1000))
    record(rows)


if __name__ == "__main__":
    main()
