"""Chamfer distance (KD-tree + gather) against dense torch.cdist, and Anny's forward pass.

Run: ``python benchmarks/bench_ops.py`` (appends rows to BENCHMARKS.md).
"""

from __future__ import annotations

import torch

from intertrack.body import load_body_model
from intertrack.ops import chamfer_distance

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


def main() -> None:
    rows = []
    for n in (5_000, 20_000):
        ours = timeit(fwd_bwd(chamfer_distance, n))
        base = timeit(fwd_bwd(cdist_chamfer, n), repeat=3)
        rows.append(("chamfer fwd+bwd vs torch.cdist", f"{n} x {n} points", ours, base))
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
    record(rows)


if __name__ == "__main__":
    main()
