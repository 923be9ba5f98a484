"""Depth layers of a triangle mesh seen by a pinhole camera: for every pixel centre, the depth where
its ray first enters the mesh (``front``), where it last leaves it (``back``), and whether it hits it
at all (``cover``, the mesh's amodal silhouette).

Exact at pixel centres (integer pixel coordinates, as :func:`intertrack.ops.crop.crop_intrinsics`
defines them): every triangle is tested against the pixel centres of its bounding box with edge
functions, and the hit depth is interpolated perspective-correctly (``1/z`` is linear in the image).
Vectorised in torch: triangles are grouped by the size of their bounding box (powers of two), so a
small triangle tests a few pixels and a large one its whole box. No gradients (training targets).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["depth_layers"]

_MAX_TESTS = 1 << 22  # pixel tests per chunk (memory ~ 100 MB)


@torch.no_grad()
def depth_layers(vertices, faces, K, size: tuple[int, int], *, near: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(front, back, cover)`` of the mesh ``vertices`` (V, 3) camera space (z forward) / ``faces``
    (F, 3) under intrinsics ``K`` (3, 3) in an image of ``size`` = (height, width): float32 (H, W)
    depths (``inf`` / ``-inf`` where no triangle covers the pixel) and the bool (H, W) cover. Triangles
    with a vertex nearer than ``near`` are skipped."""
    h, w = int(size[0]), int(size[1])
    if h < 1 or w < 1:
        raise ValueError(f"size must be positive, got {size}")
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or Kt.shape != (3, 3):
        raise ValueError(f"vertices (V, 3), faces (F, 3) and K (3, 3) expected, got {tuple(v.shape)}, {tuple(f.shape)}, {tuple(Kt.shape)}")
    front = torch.full((h * w,), float("inf"), dtype=torch.float64)
    back = torch.full((h * w,), float("-inf"), dtype=torch.float64)
    if len(f) and len(v):
        tri = v[f]  # (F, 3, 3)
        z = tri[..., 2]
        keep = (z > near).all(1)
        tri, z = tri[keep], z[keep]
        uvw = tri @ Kt.T
        uv = uvw[..., :2] / uvw[..., 2:]  # (F, 3, 2)
        lo = torch.ceil(uv.amin(1)).long()
        hi = torch.floor(uv.amax(1)).long()
        lo = torch.maximum(lo, torch.zeros(2, dtype=torch.long))
        hi = torch.minimum(hi, torch.tensor([w - 1, h - 1]))
        ext = hi - lo + 1
        ok = (ext > 0).all(1)
        # a triangle's signed area in the image; degenerate (edge-on) ones cover no pixel centre reliably
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        ok &= area.abs() > 1e-12
        uv, z, lo, ext, area = uv[ok], z[ok], lo[ok], ext[ok], area[ok]
        side = ext.amax(1)
        bucket = torch.ceil(torch.log2(side.double())).long()
        for b in torch.unique(bucket).tolist():
            k = 1 << b
            sel = torch.nonzero(bucket == b)[:, 0]
            dy, dx = torch.meshgrid(torch.arange(k), torch.arange(k), indexing="ij")
            dx, dy = dx.reshape(-1), dy.reshape(-1)
            per = max(1, _MAX_TESTS // (k * k))
            for a in range(0, len(sel), per):
                i = sel[a : a + per]
                px = lo[i, 0, None] + dx  # (n, k*k)
                py = lo[i, 1, None] + dy
                inside = (px - lo[i, 0, None] < ext[i, 0, None]) & (py - lo[i, 1, None] < ext[i, 1, None])
                p = torch.stack([px, py], -1).double()
                t = uv[i]
                # barycentric weights from edge functions (sub-triangle areas over the whole)
                w0 = _edge(t[:, 1, None], t[:, 2, None], p) / area[i, None]
                w1 = _edge(t[:, 2, None], t[:, 0, None], p) / area[i, None]
                w2 = 1.0 - w0 - w1
                eps = -1e-9
                inside &= (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
                inv = w0 / z[i, 0, None] + w1 / z[i, 1, None] + w2 / z[i, 2, None]
                depth = 1.0 / inv
                flat = (py * w + px)[inside]
                d = depth[inside]
                front.scatter_reduce_(0, flat, d, reduce="amin")
                back.scatter_reduce_(0, flat, d, reduce="amax")
    cover = torch.isfinite(front)
    return (front.reshape(h, w).float().numpy(), back.reshape(h, w).float().numpy(), cover.reshape(h, w).numpy())


def _edge(a: torch.Tensor, b: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Twice the signed area of the triangle (a, b, p); a, b (n, 1, 2), p (n, m, 2)."""
    return (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])
