"""The point-network ops on a CPU, today's against what they replaced, in the same process, one
thread:

- PVCNN's trilinear devoxelization: one sparse-matrix product (``devoxelize``'s path for network
  inputs) against the 8 gathers before it (``_devoxelize_gather``, still the path when the points
  need a gradient), at CorrAE's three PVConv sizes, forward and forward + backward;
- HDM's neighbour searches (``group_knn``, ``three_nn_interpolate``): k-d trees against the dense
  distance matrix + top-k they replaced (:func:`dense_group_knn`, :func:`dense_three_nn` here),
  at HDM's sizes; its farthest point sampling: the numpy loop against the torch loop
  (``_fps_torch``, still the path off the CPU), with a check that they pick the same points;
- whole models, all of today's ops against all of the old ones ("before"): a CorrAE training step
  (batch 32, 1,024 points) and forward; HDM training steps of both stages (batch 8, 2,048 points,
  the defaults of ``intertrack train hdm``) on frames of a crop cache (``--hdm-cache
  OUT/train112.npz``, which that command builds); HDM on two frames of a sequence (``--sequence
  SEQ``; the packaged weights, default DDIM steps), with the Chamfer distance between the two
  versions' points and, for scale, between two seeds of the old version. They are two samples, not
  one: farthest point sampling in HDM's set abstractions picks other points when a distance changes
  in the 7th digit, and the denoising trajectory follows (each version alone gives the same bytes
  run after run); ``bench_hdm.py`` on 40 test frames scores them alike.

Run: ``python benchmarks/bench_pointops.py [--hdm-cache CACHE] [--sequence DS/test/00000_chair_push]``;
writes its rows into docs/results.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import intertrack.models.hdm as hdm
import intertrack.models.pvcnn as pvcnn
from intertrack.models import CorrAE, CorrAEConfig
from intertrack.ops.pointnet2 import (
    _fps_torch,
    farthest_point_sample,
    gather,
    group_knn,
    three_nn_interpolate,
)

from common import record

SPARSE, GATHER = pvcnn.devoxelize, pvcnn._devoxelize_gather


@torch.no_grad()
def dense_group_knn(centres, points, k: int, *, radius: float | None = None):
    """``group_knn`` before k-d trees: the dense distance matrix and top-k."""
    k = min(k, points.shape[1])
    dk, idx = torch.cdist(centres, points).topk(k, dim=-1, largest=False)
    return torch.where(dk <= radius, idx, idx[..., :1]) if radius is not None else idx


def dense_three_nn(dst, src, feats, *, eps: float = 1e-8):
    """``three_nn_interpolate`` before k-d trees."""
    k = min(3, src.shape[1])
    with torch.no_grad():
        d, idx = torch.cdist(dst, src).topk(k, dim=-1, largest=False)
        w = 1.0 / (d + eps)
        w = w / w.sum(-1, keepdim=True)
    return (gather(feats, idx) * w[:, None]).sum(-1)


def torch_fps(points, m: int, *, start: int = 0):
    """``farthest_point_sample`` before the numpy loop."""
    return _fps_torch(points.detach(), m, start)


TODAY = {"devoxelize": SPARSE, "group_knn": group_knn, "three_nn_interpolate": three_nn_interpolate,
         "farthest_point_sample": farthest_point_sample}  # fmt: skip
BEFORE = {"devoxelize": GATHER, "group_knn": dense_group_knn, "three_nn_interpolate": dense_three_nn,
          "farthest_point_sample": torch_fps}  # fmt: skip
HDM_OPS = ("group_knn", "three_nn_interpolate", "farthest_point_sample")


def _with(ops: dict, body):
    """Run ``body()`` with the models using ``ops`` (TODAY or BEFORE)."""
    pvcnn.devoxelize = ops["devoxelize"]
    for name in HDM_OPS:
        setattr(hdm, name, ops[name])
    try:
        return body()
    finally:
        pvcnn.devoxelize = SPARSE
        for name in HDM_OPS:
            setattr(hdm, name, TODAY[name])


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
        HDM_LOOP,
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
    idx = rng.choice(len(cache), HDM_LOOP.batch, replace=False)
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
        t = _paired(lambda body=body: _with(TODAY, body), lambda body=body: _with(BEFORE, body), repeat)
        rows.append((name, f"batch {HDM_LOOP.batch}, {cfg.points} points, {cfg.image_size} px crops", *t))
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

        case = f"B 32, C {c}, R {r}, 1,024 points: max |diff| {diff:.1e}"
        rows.append(("devoxelize forward", case, *_paired(lambda grid=grid, pts=pts: SPARSE(grid, pts),
                                                          lambda grid=grid, pts=pts: GATHER(grid, pts), args.repeat)))  # fmt: skip
        rows.append(("devoxelize forward + backward", case,
                     *_paired(lambda: fwd_bwd(SPARSE), lambda: fwd_bwd(GATHER), args.repeat)))  # fmt: skip
    for b, n, m, c in ((4, 16384, 512, 32), (4, 8192, 512, 32), (4, 2048, 512, 32), (4, 512, 128, 64)):
        dst, src = torch.randn(b, n, 3, generator=g), torch.randn(b, m, 3, generator=g)
        f = torch.randn(b, c, m, generator=g)
        case = f"B {b}, {n:,} points from {m} centres, C {c}"
        rows.append(("three_nn_interpolate", case, *_paired(lambda dst=dst, src=src, f=f: three_nn_interpolate(dst, src, f),
                                                            lambda dst=dst, src=src, f=f: dense_three_nn(dst, src, f), args.repeat)))  # fmt: skip
    for b, m, n in ((4, 512, 2048), (4, 128, 512), (4, 32, 128)):
        cen, pts = torch.randn(b, m, 3, generator=g), torch.randn(b, n, 3, generator=g)
        same = torch.equal(group_knn(cen, pts, 16, radius=1.0), dense_group_knn(cen, pts, 16, radius=1.0))
        case = f"B {b}, {m} centres, 16 of {n:,} points (same groups: {same})"
        rows.append(("group_knn", case, *_paired(lambda cen=cen, pts=pts: group_knn(cen, pts, 16, radius=1.0),
                                                 lambda cen=cen, pts=pts: dense_group_knn(cen, pts, 16, radius=1.0), args.repeat)))  # fmt: skip
    for b, n, m in ((4, 2048, 512), (4, 512, 128), (4, 128, 32)):
        pts = torch.randn(b, n, 3, generator=g)
        same = torch.equal(farthest_point_sample(pts, m), torch_fps(pts, m))
        case = f"B {b}, {m} of {n:,} points (same points: {same})"
        rows.append(("farthest_point_sample", case, *_paired(lambda pts=pts, m=m: farthest_point_sample(pts, m),
                                                             lambda pts=pts, m=m: torch_fps(pts, m), args.repeat)))  # fmt: skip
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
        t = _paired(lambda body=body: _with(TODAY, body), lambda body=body: _with(BEFORE, body), args.repeat)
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
        for name in ("before", "today", "before", "today"):  # twice each, in turns: the second of each counts
            ops = BEFORE if name == "before" else TODAY
            t0 = time.perf_counter()
            out[name] = _with(ops, lambda: hdm_points(seq, cfg, frames=frames, progress=False))
            secs[name] = time.perf_counter() - t0
        from dataclasses import replace

        from intertrack.ops.knn import chamfer_distance

        other_seed = _with(BEFORE, lambda: hdm_points(seq, replace(cfg, seed=cfg.seed + 1), frames=frames, progress=False))

        def cd(a, b) -> str:
            return "/".join(f"{float(chamfer_distance(torch.from_numpy(getattr(a, k)), torch.from_numpy(getattr(b, k))).mean()) * 1000:.1f}"
                            for k in ("human_points", "object_points"))  # fmt: skip

        case = (f"{args.sequence.name}, 2 frames: {cfg.steps} + {cfg.stage2_steps} DDIM steps, Chamfer human/object "
                f"new vs old ops {cd(out['today'], out['before'])} mm; old ops at two seeds "
                f"{cd(other_seed, out['before'])} mm")  # fmt: skip
        rows.append(("HDM per-frame recon", case, secs["today"] * 1000, secs["before"] * 1000))
    record(rows)


if __name__ == "__main__":
    main()
