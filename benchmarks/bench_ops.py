"""Chamfer distance (KD-tree + gather) against dense torch.cdist, Anny's forward pass, the
soft point silhouette against its dense reference, and fixed surface points of the body
(:class:`~intertrack.ops.BarycentricMap`, one sparse product) against the gathers of
:func:`~intertrack.ops.interpolate_barycentric`.

Run: ``python benchmarks/bench_ops.py [--only chamfer anny silhouette surface] [--threads N]`` (writes
its rows into docs/results.md).
"""

from __future__ import annotations

import argparse
import math

import torch

from intertrack.body import load_body_model
from intertrack.ops import (
    BarycentricMap,
    chamfer_distance,
    interpolate_barycentric,
    sample_surface,
    soft_silhouette,
    soft_silhouette_naive,
)

from common import record, timeit


def cdist_chamfer(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    d = torch.cdist(x, y)
    return d.min(-1).values.mean(-1) + d.min(-2).values.mean(-1)


def fwd_bwd(fn, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, n, 3, generator=g, requires_grad=True)
    y = torch.randn(1, n, 3, generator=g, requires_grad=True)

    def run():
        fn(x, y).sum().backward()

    return run


def bench_chamfer(rows: list) -> None:
    for n in (5_000, 20_000):
        ours = timeit(fwd_bwd(chamfer_distance, n))
        base = timeit(fwd_bwd(cdist_chamfer, n), repeat=3)
        rows.append(("chamfer fwd+bwd vs torch.cdist", f"{n} x {n} points", ours, base))


def bench_anny(rows: list) -> None:
    for topo in ("full", "tracking"):
        m = load_body_model("anny", topology=topo)
        p = m.random_params(64, generator=torch.Generator().manual_seed(0))

        def fwd(m=m, p=p):
            with torch.no_grad():
                m(p)

        rows.append(("anny forward", f"batch 64, {topo} ({m.num_vertices} v), no grad", timeit(fwd), None))
        q = m.random_params(64, generator=torch.Generator().manual_seed(0))
        q.body_pose.requires_grad_(True)
        q.shape.requires_grad_(True)

        def fb(m=m, q=q):
            m(q).vertices.square().sum().backward()

        rows.append(("anny forward+backward", f"batch 64, {topo} ({m.num_vertices} v), grad pose+shape", timeit(fb, repeat=3), None))


def silhouette_fwd_bwd(fn, frames: int, n: int, size: int, seed: int = 0, radius: float = 1.7):
    """A cloud of ``n`` points per frame filling about half of a ``size`` image, splatted at ``radius`` px."""
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(frames, n, 3, generator=g) * torch.tensor([0.25, 0.35, 0.1]) + torch.tensor([0.0, 0.0, 2.5])
    p.requires_grad_(True)
    K = torch.tensor([[1.4 * size, 0.0, size / 2], [0.0, 1.4 * size, size / 2], [0.0, 0.0, 1.0]])
    target = torch.rand(frames, size, size, generator=g) > 0.5

    def run():
        s = fn(p, K, (size, size), radius_px=radius)
        ((s - target.float()) ** 2).sum().backward()

    return run


def bench_silhouette(rows: list) -> None:
    frames, n = 64, 2048
    for size in (128, 256):
        ours = timeit(silhouette_fwd_bwd(soft_silhouette, frames, n, size)) / frames
        # the dense reference costs N x H x W per frame (1 frame at 128 px peaks at ~1 GB)
        base = timeit(silhouette_fwd_bwd(soft_silhouette_naive, 1, n, size), repeat=3) if size <= 128 else None
        note = "; baseline soft_silhouette_naive, 1 frame" if base else ""
        rows.append(("soft silhouette fwd+bwd (ms per frame)", f"{frames} frames x {n} points, {size}x{size}, r 1.7 px{note}", ours, base))
    # the hand-written backward vs autograd through the footprint's ops (the implementation before
    # 2026-12-15, kept below), at the object stage's and the human stage's sizes
    for frames, n, size, r in ((16, 2048, 112, 1.7), (16, 16384, 112, 0.7)):
        ours = timeit(silhouette_fwd_bwd(soft_silhouette, frames, n, size, radius=r))
        base = timeit(silhouette_fwd_bwd(_autograd_silhouette, frames, n, size, radius=r))
        rows.append(("soft silhouette fwd+bwd: fused backward vs autograd", f"{frames} frames x {n} points, {size}x{size}, r {r} px",
                     ours, base))  # fmt: skip


def _autograd_silhouette(points, K, size, radius_px):
    """soft_silhouette as it was before 2026-12-15: the footprint laid out (B, N, F, F), autograd
    through its ops."""
    from intertrack.ops import splat

    (h, w), r = size, radius_px
    pts, Kb, vb, batch = splat._prepare(points, K, None)
    u, v, front = splat._project(pts, Kb)
    off = splat._axis_offsets(r, pts.device)
    far = math.ceil(r) + 2
    px = torch.floor(u.detach()).clamp(-far, w + far).long()[..., None] + off
    py = torch.floor(v.detach()).clamp(-far, h + far).long()[..., None] + off
    scale = (1.0 - splat._ALPHA_EPS) / (r * r)
    ax = (1.0 - splat._ALPHA_EPS) - scale * (px.to(u.dtype) - u[..., None]) ** 2
    cy = scale * (py.to(v.dtype) - v[..., None]) ** 2
    ax = torch.where((px >= 0) & (px < w), ax, torch.full_like(ax, -2.0))
    cy = torch.where((py >= 0) & (py < h) & (front & vb)[..., None], cy, torch.full_like(cy, 2.0))
    b = torch.arange(pts.shape[0])[:, None, None]
    flat = ((b * h + py.clamp(0, h - 1)) * w)[..., :, None] + px.clamp(0, w - 1)[..., None, :]
    logs = torch.log1p(torch.clamp_max(cy[..., :, None] - ax[..., None, :], 0.0))
    acc = pts.new_zeros(pts.shape[0] * h * w).index_add(0, flat.reshape(-1), logs.reshape(-1))
    return (-torch.expm1(acc)).reshape(*batch, h, w)


def bench_surface(rows: list) -> None:
    """The human stage's silhouette points: 16,384 fixed surface points of the tracking mesh on 16 frames."""
    body = load_body_model("anny", topology="tracking")
    with torch.no_grad():
        rest = body(body.rest_params(1)).vertices
    smp = sample_surface(rest, body.faces, 16384, generator=torch.Generator().manual_seed(0))
    fi, bary = smp.face_idx[0], smp.bary[0]
    m = BarycentricMap(body.faces, fi, bary, rest.shape[1])
    v = rest.expand(16, -1, -1).clone().requires_grad_(True)

    def ours():
        m(v).square().sum().backward()

    def base():
        interpolate_barycentric(v, body.faces, fi, bary).square().sum().backward()

    rows.append(("surface points fwd+bwd: BarycentricMap vs interpolate_barycentric",
                 f"16 frames x 16,384 points of the {body.num_vertices}-vertex body", timeit(ours), timeit(base)))  # fmt: skip


CASES = {"chamfer": bench_chamfer, "anny": bench_anny, "silhouette": bench_silhouette, "surface": bench_surface}


def main() -> None:
    ap = argparse.ArgumentParser(description="Ops benchmarks; writes their rows into docs/results.md.")
    ap.add_argument("--only", nargs="+", choices=sorted(CASES), help="run only these cases (default: all)")
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice; recorded in the row)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows: list = []
    for name in args.only or CASES:
        CASES[name](rows)
    record(rows)


if __name__ == "__main__":
    main()
