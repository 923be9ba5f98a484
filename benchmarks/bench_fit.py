"""Body fitting to exact vertices (CorrAE's output format): accuracy and speed on 64 random Anny
bodies (tracking mesh, any orientation, random shape and translation), with the shape unknown
and with the shape given. Run: ``python benchmarks/bench_fit.py`` (writes its rows into docs/results.md)."""

from __future__ import annotations

import time

import torch

from intertrack.body import load_body_model
from intertrack.body.fitting import fit_to_vertices

from common import record


def main(n: int = 64) -> None:
    body = load_body_model("anny", topology="tracking")
    g = torch.Generator().manual_seed(0)
    p = body.random_params(n, generator=g, orientation="any")
    p.transl = torch.randn(n, 3, generator=g)
    with torch.no_grad():
        v = body(p).vertices
    rows = []
    for case, kw in [("shape unknown", {}), ("shape given", {"shape": p.shape})]:
        t0 = time.perf_counter()
        fit = fit_to_vertices(body, v, **kw)
        ms = (time.perf_counter() - t0) * 1000
        with torch.no_grad():
            err = (body(fit.params).vertices - v).norm(dim=-1) * 1000
        rows.append(("anny fit to exact vertices", f"{n} bodies, {case}: v2v mean {err.mean():.1f} mm, "
                     f"worst frame mean {err.mean(-1).max():.1f} mm, max {err.max():.1f} mm", ms, None))  # fmt: skip
    record(rows)


if __name__ == "__main__":
    main()
