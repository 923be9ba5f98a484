"""Point splatting: differentiable soft silhouettes, their losses, and a hard point z-buffer.

Conventions: camera-space points (OpenCV: x right, y down, z forward, metres) project with the
pinhole intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (pixels) to ``u = fx x/z + s y/z
+ cx``, ``v = fy y/z + cy``. Pixel ``(row i, column j)`` has its centre at ``(u, v) = (j, i)``, as in
:mod:`intertrack.ops.crop`, so ``crop_intrinsics`` cameras can be used directly. Points with
``z <= 1e-6`` (at or behind the camera) contribute nothing.

Soft silhouette (the pure-torch stand-in for PyTorch3D ``PointsRasterizer`` + ``AlphaCompositor``
with white features): a point covers the pixels whose centre lies strictly within ``radius_px``
of its projection with ``alpha = 1 - d^2 / r^2`` and the image is
``S = 1 - prod_k (1 - alpha_k (1 - eps))`` (eps = 1e-6 keeps the log finite), computed as
``1 - exp(sum_k log(1 - alpha_k (1 - eps)))`` with one ``index_add`` over the footprint pixels of
every point: O(N x footprint) time and memory, never O(N x H x W). It equals PyTorch3D's
composite wherever at most ``points_per_pixel`` points overlap and saturates to ~1 elsewhere.
:func:`soft_silhouette_naive` is the dense reference used by the tests.

:func:`zbuffer_owners` is the hard z-buffer (one point per pixel) used for the visibility ratio.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from scipy import ndimage
from torch import Tensor

__all__ = [
    "edge_distance_map",
    "edge_loss",
    "outside_distance_loss",
    "outside_distance_map",
    "owned_points",
    "silhouette_loss",
    "soft_silhouette",
    "soft_silhouette_naive",
    "splat_target",
    "zbuffer_owners",
]

_Z_EPS = 1e-6  # points with z <= this are behind the camera
_ALPHA_EPS = 1e-6  # alpha is scaled by (1 - eps) so that log(1 - alpha) stays finite
_EDGE_KERNEL = 7  # dilation kernel of the edge term (as the reference code)


# ----------------------------------------------------------------------------- input checks


def _check_size(size: object) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in size)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"size must be (H, W) of two positive ints, got {size!r}") from None
    if h <= 0 or w <= 0 or (h, w) != tuple(size):  # type: ignore[arg-type]
        raise ValueError(f"size must be (H, W) of two positive ints, got {size!r}")
    return h, w


def _check_radius(radius_px: float) -> float:
    r = float(radius_px)
    if not math.isfinite(r) or r <= 0:
        raise ValueError(f"radius_px must be a positive number of pixels, got {radius_px!r}")
    return r


def _prepare(
    points_cam: Tensor, K: Tensor, valid: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, tuple[int, ...]]:
    """Flatten leading dims: points (B, N, 3), K (B, 3, 3), valid (B, N) bool, and the batch shape."""
    if not isinstance(points_cam, Tensor) or points_cam.ndim < 2 or points_cam.shape[-1] != 3:
        shape = tuple(points_cam.shape) if isinstance(points_cam, Tensor) else type(points_cam).__name__
        raise ValueError(f"points_cam must be a (..., N, 3) tensor, got {shape}")
    if not points_cam.is_floating_point():
        raise ValueError(f"points_cam must be floating point, got {points_cam.dtype}")
    batch = tuple(points_cam.shape[:-2])
    n = points_cam.shape[-2]
    K = torch.as_tensor(K, dtype=points_cam.dtype, device=points_cam.device)
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be (3, 3) or (..., 3, 3) matching points_cam's batch {batch}, got {tuple(K.shape)}")
    try:
        K = K.expand(*batch, 3, 3)
    except RuntimeError:
        raise ValueError(f"K batch {tuple(K.shape[:-2])} does not match points_cam batch {batch}") from None
    if valid is None:
        valid = torch.ones((*batch, n), dtype=torch.bool, device=points_cam.device)
    else:
        valid = torch.as_tensor(valid, device=points_cam.device)
        if valid.dtype != torch.bool or tuple(valid.shape) != (*batch, n):
            raise ValueError(f"valid must be a bool tensor of shape {(*batch, n)}, got {valid.dtype} {tuple(valid.shape)}")
    if not bool(torch.isfinite(points_cam.detach()).all()):
        raise ValueError("points_cam contains NaN or inf")
    b = math.prod(batch)
    return points_cam.reshape(b, n, 3), K.reshape(b, 3, 3), valid.reshape(b, n), batch


def _project(points: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """points (B, N, 3), K (B, 3, 3) -> u, v (B, N) pixels and ``front`` (B, N) bool (z > eps).
    Points not in front get a finite dummy projection (and zero gradient)."""
    z = points[..., 2]
    front = z > _Z_EPS
    zs = torch.where(front, z, torch.ones_like(z))
    xn, yn = points[..., 0] / zs, points[..., 1] / zs
    k = K[:, None]  # (B, 1, 3, 3)
    u = k[..., 0, 0] * xn + k[..., 0, 1] * yn + k[..., 0, 2]
    v = k[..., 1, 0] * xn + k[..., 1, 1] * yn + k[..., 1, 2]
    return u, v, front


def _axis_offsets(radius: float, device: torch.device) -> Tensor:
    """Integer offsets (F,) from ``floor(u)`` to the pixel columns that can lie strictly within
    ``radius`` of ``u``: ``[-floor(r), ceil(r)]`` minus those whose closest reach is already r."""
    o = torch.arange(-math.floor(radius), math.ceil(radius) + 1, device=device)
    reach = torch.clamp(torch.maximum(-o, o - 1), min=0)  # min over u in [floor u, floor u + 1)
    return o[reach < radius]


class _Footprint:
    """The square footprint of every projected point (u, v) (B, N), kept separable and laid out
    offsets first, so that every op runs over long contiguous rows (torch is slow on a trailing
    dim of 2-7): ``F`` candidate columns ``px`` and rows ``py`` (F, B, N) at offsets ``dx = px - u``,
    ``dy = py - v``. The alpha of pixel (py_i, px_j), already scaled by ``1 - eps``, is
    ``relu(ax[j] - cy[i])`` with ``ax = (1 - eps)(1 - dx^2 / r^2)`` and ``cy = (1 - eps) dy^2 / r^2``;
    columns outside the image and rows outside it (or of points not ``ok``: behind the camera, not
    valid) get ``ax = -2`` / ``cy = 2``, so their alpha is 0. ``flat`` (F, F, B, N) indexes the
    (B*H*W) image, clamped into it (entries with alpha 0 add nothing)."""

    def __init__(self, u: Tensor, v: Tensor, ok: Tensor, h: int, w: int, radius: float):
        off = _axis_offsets(radius, u.device)[:, None, None]  # (F, 1, 1)
        far = math.ceil(radius) + 2
        # base pixels are clamped so that far-away points keep small ints; their distance stays huge
        px = torch.floor(u.detach()).clamp(-far, w + far).long() + off  # (F, B, N)
        py = torch.floor(v.detach()).clamp(-far, h + far).long() + off
        self.dx, self.dy = px.to(u.dtype) - u, py.to(v.dtype) - v
        self.scale = (1.0 - _ALPHA_EPS) / (radius * radius)
        self.ax = torch.where((px >= 0) & (px < w), (1.0 - _ALPHA_EPS) - self.scale * self.dx * self.dx, -2.0)
        self.cy = torch.where((py >= 0) & (py < h) & ok, self.scale * self.dy * self.dy, 2.0)
        b = torch.arange(u.shape[0], device=u.device)[:, None]
        self.flat = ((b * h + py.clamp(0, h - 1)) * w)[:, None] + px.clamp(0, w - 1)[None, :]

    def neg_alpha(self) -> Tensor:
        """``-alpha (1 - eps)`` (F_rows, F_cols, B, N), <= 0."""
        return torch.clamp_max(self.cy[:, None] - self.ax[None, :], 0.0)


# ----------------------------------------------------------------------------- soft silhouette


def soft_silhouette(
    points_cam: Float[Tensor, "*batch N 3"],
    K: Float[Tensor, "*batch 3 3"] | Float[Tensor, "3 3"],
    size: tuple[int, int],
    *,
    radius_px: float = 1.7,
    valid: Bool[Tensor, "*batch N"] | None = None,
) -> Float[Tensor, "*batch H W"]:
    """Soft silhouette in [0, 1) of points splatted through ``K`` into an ``size = (H, W)`` image.

    Each point (with ``valid`` True, default all) covers the pixels within ``radius_px`` of its
    projection with ``alpha = 1 - d^2 / r^2``; ``S = 1 - prod(1 - alpha (1 - 1e-6))``. Differentiable
    in ``points_cam`` (and ``K``); gradients are local (zero beyond the radius). The default radius
    1.7 px matches the reference renderer (0.015 NDC at 224 px).
    """
    h, w = _check_size(size)
    r = _check_radius(radius_px)
    pts, Kb, vb, batch = _prepare(points_cam, K, valid)
    u, v, front = _project(pts, Kb)
    acc = _LogTransmittance.apply(u, v, front & vb, h, w, r)
    return (-torch.expm1(acc)).reshape(*batch, h, w)


class _LogTransmittance(torch.autograd.Function):
    """``sum_k log(1 - alpha_k (1 - eps))`` per pixel (B*H*W,) of the points projected to (u, v)
    (B, N) that are ``ok``, with a hand-written backward: the footprint's separable form gives
    d/du = -2 (1 - eps) / r^2 sum_j dx_j sum_i g_ij (and the same in v), so the backward is one
    gather and reductions over the leading offsets instead of autograd's chain of broadcasts and
    masks (1.4-1.7x forward + backward on the human stage's 16 x 16,384-point silhouettes)."""

    @staticmethod
    def forward(ctx, u: Tensor, v: Tensor, ok: Tensor, h: int, w: int, r: float) -> Tensor:
        fp = _Footprint(u, v, ok, h, w, r)
        na = fp.neg_alpha()
        acc = u.new_zeros(u.shape[0] * h * w).index_add_(0, fp.flat.reshape(-1), torch.log1p(na).reshape(-1))
        ctx.save_for_backward(fp.dx, fp.dy, na, fp.flat)
        ctx.scale = fp.scale
        return acc

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_acc: Tensor):
        dx, dy, na, flat = ctx.saved_tensors
        g = g_acc[flat]  # (F, F, B, N): d loss / d log(1 + na)
        g = torch.where(na < 0, g / (1.0 + na), 0.0)  # d loss / d na; 0 outside the footprint
        k = -2.0 * ctx.scale
        g_u = k * (g.sum(0) * dx).sum(0)  # d na_ij / du = -2 scale dx_j
        g_v = k * (g.sum(1) * dy).sum(0)  # d na_ij / dv = -2 scale dy_i
        return g_u, g_v, None, None, None, None


def soft_silhouette_naive(
    points_cam: Float[Tensor, "*batch N 3"],
    K: Float[Tensor, "*batch 3 3"] | Float[Tensor, "3 3"],
    size: tuple[int, int],
    *,
    radius_px: float = 1.7,
    valid: Bool[Tensor, "*batch N"] | None = None,
) -> Float[Tensor, "*batch H W"]:
    """Dense reference of :func:`soft_silhouette`: distances from every point to every pixel
    (O(N H W) memory; tests only)."""
    h, w = _check_size(size)
    r = _check_radius(radius_px)
    pts, Kb, vb, batch = _prepare(points_cam, K, valid)
    u, v, front = _project(pts, Kb)
    xs = torch.arange(w, dtype=pts.dtype, device=pts.device)
    ys = torch.arange(h, dtype=pts.dtype, device=pts.device)
    d2 = (xs - u[..., None, None]) ** 2 + (ys[:, None] - v[..., None, None]) ** 2  # (B, N, H, W)
    ok = (front & vb)[..., None, None] & (d2 < r * r)
    alpha = torch.where(ok, 1.0 - d2 / (r * r), torch.zeros_like(d2))
    s = 1.0 - torch.exp(torch.log(1.0 - alpha * (1.0 - _ALPHA_EPS)).sum(1))
    return s.reshape(*batch, h, w)


# ----------------------------------------------------------------------------- 2D losses


def _as_mask(m: object, like: Tensor, name: str) -> Tensor:
    t = torch.as_tensor(m, device=like.device)
    if tuple(t.shape) != tuple(like.shape):
        raise ValueError(f"{name} must have the silhouette's shape {tuple(like.shape)}, got {tuple(t.shape)}")
    return t if t.dtype == torch.bool else t > 0.5


def _check_silhouette(silhouette: object) -> Tensor:
    if not isinstance(silhouette, Tensor) or silhouette.ndim != 3 or not silhouette.is_floating_point():
        shape = tuple(silhouette.shape) if isinstance(silhouette, Tensor) else type(silhouette).__name__
        raise ValueError(f"silhouette must be a float (B, H, W) tensor, got {shape}")
    return silhouette


def silhouette_loss(
    silhouette: Float[Tensor, "B H W"],
    object_mask: Bool[Tensor, "B H W"] | Float[Tensor, "B H W"],
    human_mask: Bool[Tensor, "B H W"] | Float[Tensor, "B H W"],
    *,
    occlusion_aware: bool = True,
    target: Float[Tensor, "B H W"] | None = None,
) -> Float[Tensor, " B"]:
    """Per-frame ``sum_pixels (keep * S - M_obj)^2`` (PHOSA / the reference object stage).

    ``keep`` is 0 on person-only pixels (human mask set, object mask not), where the object may be
    hidden behind the person, and 1 elsewhere; ``occlusion_aware=False`` keeps every pixel. Float
    masks are thresholded at 0.5. ``target`` (default: ``M_obj`` itself) replaces ``M_obj`` as what
    ``keep * S`` is compared with, e.g. :func:`splat_target` of it. Average over frames and weight
    in the caller.
    """
    s = _check_silhouette(silhouette)
    obj = _as_mask(object_mask, s, "object_mask")
    hum = _as_mask(human_mask, s, "human_mask")
    if target is None:
        goal = obj.to(s.dtype)
    else:
        goal = torch.as_tensor(target, dtype=s.dtype, device=s.device)
        if tuple(goal.shape) != tuple(s.shape):
            raise ValueError(f"target must have the silhouette's shape {tuple(s.shape)}, got {tuple(goal.shape)}")
    if occlusion_aware:
        s = s * (~(hum & ~obj)).to(s.dtype)
    return ((s - goal) ** 2).sum((-2, -1))


def splat_target(mask: Bool[np.ndarray, "B H W"], reach_px: float) -> Float[np.ndarray, "B H W"]:
    """The masks (B, H, W) as a splatted silhouette of the surface they outline shows them: 1 inside,
    and outside ``clip(reach_px + 1 - d, 0, 1)`` with ``d`` the distance (pixels) of the pixel's centre
    to the nearest mask pixel's centre (0 everywhere outside for ``reach_px = 0``, the mask itself).

    :func:`soft_silhouette` of a surface reaches past its outline (a pixel whose centre lies within
    the splat radius of a surface point is covered), so against the bare mask a silhouette term's
    optimum is a surface smaller than the one seen. ``reach_px`` is that overreach: the splat of
    the GT body (16,384 surface points at 0.7 px, the human stage's) covers 0.53 px past the GT
    person mask's outline (median over frames of ten test sequences), and against the bare masks
    the silhouette loss is lowest for the GT body scaled by 0.98 (0.96 on one sequence); against
    ``splat_target(masks, 0.5)`` at 1.00 on all ten."""
    m = np.asarray(mask)
    if m.ndim != 3:
        raise ValueError(f"mask must be (B, H, W), got shape {m.shape}")
    if not reach_px >= 0:
        raise ValueError(f"reach_px must be >= 0, got {reach_px}")
    m = m > 0.5 if m.dtype != bool else m
    out = m.astype(np.float32)
    if reach_px == 0:
        return out
    for i in range(len(m)):
        if m[i].any():  # d is 0 inside, so the clip keeps the mask at 1
            out[i] = np.clip(reach_px + 1.0 - outside_distance_map(m[i]), 0.0, 1.0)
    return out


def _dilate(x: Tensor) -> Tensor:
    """Max-pool with the edge kernel, stride 1, same size: (B, H, W) -> (B, H, W)."""
    return F.max_pool2d(x[:, None], _EDGE_KERNEL, stride=1, padding=_EDGE_KERNEL // 2)[:, 0]


def edge_distance_map(mask: Bool[np.ndarray, "H W"]) -> Float[np.ndarray, "H W"]:
    """``sqrt`` of the Euclidean distance (pixels) to the outer band ``maxpool7(M) - M`` of a
    reference object mask; compute once per frame and pass to :func:`edge_loss`.

    An empty band (empty mask, or a mask that fills the image) gives all zeros: there is no
    boundary to pull the rendered edge towards, so the edge term is off for that frame.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    m = m > 0.5 if m.dtype != bool else m
    band = ndimage.maximum_filter(m, size=_EDGE_KERNEL, mode="constant", cval=False) & ~m
    if not band.any():
        return np.zeros(m.shape, dtype=np.float32)
    return np.sqrt(ndimage.distance_transform_edt(~band)).astype(np.float32)


def edge_loss(
    silhouette: Float[Tensor, "B H W"], dist_map: Float[Tensor, "B H W"] | Float[Tensor, "H W"]
) -> Float[Tensor, " B"]:
    """Per-frame ``sum_pixels (maxpool7(S) - S) * D`` with ``D`` from :func:`edge_distance_map`
    (the reference's edge term: the rendered outer band is pulled onto the reference band; not
    occlusion-masked). ``dist_map`` may be a numpy array; (H, W) broadcasts over frames."""
    s = _check_silhouette(silhouette)
    d = torch.as_tensor(dist_map, dtype=s.dtype, device=s.device)
    if d.shape not in (s.shape, s.shape[1:]):
        raise ValueError(f"dist_map must be {tuple(s.shape)} or {tuple(s.shape[1:])}, got {tuple(d.shape)}")
    return ((_dilate(s) - s) * d).sum((-2, -1))


def outside_distance_map(mask: Bool[np.ndarray, "H W"]) -> Float[np.ndarray, "H W"]:
    """Euclidean distance (pixels) of every pixel to the nearest pixel of ``mask`` (0 inside); an empty
    mask gives all zeros (no evidence, no pull). Compute once per frame for :func:`outside_distance_loss`."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    m = m > 0.5 if m.dtype != bool else m
    if not m.any():
        return np.zeros(m.shape, dtype=np.float32)
    return ndimage.distance_transform_edt(~m).astype(np.float32)


def outside_distance_loss(
    points_cam: Float[Tensor, "B N 3"], K: Float[Tensor, "B 3 3"], dist_map: Float[Tensor, "B H W"]
) -> Float[Tensor, " B"]:
    """Per-frame mean over points of the squared distance (pixels) from each point's projection to the
    region ``dist_map`` is zero on (:func:`outside_distance_map`): points that project outside the
    region are pulled back in, from any distance (unlike a splatted silhouette, whose gradient
    reaches only a few pixels). Bilinear in the image, and beyond the image the distance to its
    border is added; points behind the camera cost nothing."""
    if points_cam.ndim != 3 or dist_map.ndim != 3 or K.shape[-2:] != (3, 3):
        raise ValueError("points_cam (B, N, 3), K (B, 3, 3) and dist_map (B, H, W) expected")
    h, w = dist_map.shape[-2:]
    z = points_cam[..., 2]
    front = z > 1e-6
    uvw = points_cam @ K.transpose(-1, -2)
    zs = torch.where(front, uvw[..., 2], torch.ones_like(z))
    u, v = uvw[..., 0] / zs, uvw[..., 1] / zs
    uc, vc = u.clamp(0, w - 1), v.clamp(0, h - 1)
    grid = torch.stack([2 * uc / max(w - 1, 1) - 1, 2 * vc / max(h - 1, 1) - 1], -1)[:, :, None]  # (B, N, 1, 2)
    d = F.grid_sample(dist_map[:, None].to(points_cam.dtype), grid, mode="bilinear", align_corners=True)[:, 0, :, 0]
    d = d + (u - uc).abs() + (v - vc).abs()
    return (d.pow(2) * front).sum(-1) / front.sum(-1).clamp_min(1)


# ----------------------------------------------------------------------------- hard z-buffer


@torch.no_grad()
def zbuffer_owners(
    points_cam: Float[Tensor, "*batch N 3"],
    K: Float[Tensor, "*batch 3 3"] | Float[Tensor, "3 3"],
    size: tuple[int, int],
    *,
    radius_px: float = 1.0,
    valid: Bool[Tensor, "*batch N"] | None = None,
) -> Tensor:
    """Hard point z-buffer with one point per pixel: (*batch, H, W) long, the index of the point
    that owns each pixel, -1 where no point covers it.

    A point covers the pixels whose centre lies strictly within ``radius_px`` of its projection
    (the footprint of :func:`soft_silhouette`); among the points covering a pixel the smallest
    depth ``z`` wins, and exact depth ties go to the smallest index. Points behind the camera or
    with ``valid`` False cover nothing. (PyTorch3D ``PointsRasterizer`` with
    ``points_per_pixel=1``.)
    """
    h, w = _check_size(size)
    r = _check_radius(radius_px)
    pts, Kb, vb, batch = _prepare(points_cam, K, valid)
    b, n = pts.shape[:2]
    u, v, front = _project(pts, Kb)
    fp = _Footprint(u, v, front & vb, h, w, r)
    ok = fp.neg_alpha() < 0
    flat = fp.flat[ok]
    z = pts[..., 2].expand_as(ok)[ok]
    ids = torch.arange(n, device=pts.device).expand_as(ok)[ok]
    zmin = torch.full((b * h * w,), math.inf, dtype=pts.dtype, device=pts.device)
    zmin = zmin.scatter_reduce(0, flat, z, "amin")
    win = z == zmin[flat]
    owner = torch.full((b * h * w,), n, dtype=torch.long, device=pts.device)
    owner = owner.scatter_reduce(0, flat[win], ids[win], "amin")
    owner[owner == n] = -1
    return owner.reshape(*batch, h, w)


def owned_points(owners: Tensor, num_points: int) -> Tensor:
    """Which of the points ``0 .. num_points - 1`` own at least one pixel of a z-buffer from
    :func:`zbuffer_owners`: owners (*batch, H, W) long -> (*batch, num_points) bool. Owner ids
    ``>= num_points`` (other points rendered in the same buffer) and -1 are ignored."""
    n = int(num_points)
    batch = tuple(owners.shape[:-2])
    o = owners.reshape(math.prod(batch), -1)
    seen = torch.zeros(o.shape[0], n + 1, dtype=torch.bool, device=o.device)
    seen.scatter_(1, torch.where((o < 0) | (o >= n), n, o), True)
    return seen[:, :n].reshape(*batch, n)
