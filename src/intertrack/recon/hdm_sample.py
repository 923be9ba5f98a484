"""HDM sampling: stage 1 (joint cloud + labels) and stage 2 (two parts, started from stage 1 at an
intermediate step), on batches of frames. Coordinates follow :mod:`intertrack.recon.hdm_data`.

``samples = K > 1`` draws K independent samples per frame in one batch (frame-major: rows
``b K .. b K + K - 1`` belong to frame ``b``), with each image encoded once; :func:`pool_samples`
merges a frame's samples into one cloud.

Silhouette guidance (``guide``, ``cover``): every DDIM step goes towards the network's clean-cloud
estimate corrected in the crop (:func:`guide_x0`: :func:`snap_to_silhouette`, then
:func:`cover_silhouette`), so that the next step's denoiser sees the corrected cloud."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import Tensor

from intertrack.models.diffusion import NoiseSchedule, ddim_timesteps
from intertrack.models.hdm import HDMStage1, HDMStage2, View

__all__ = ["cover_silhouette", "guide_x0", "part_frame", "pool_samples", "refine_stage2", "repeat_view", "resample", "sample_stage1",
           "snap_to_silhouette", "split_parts"]

SCHEDULE = NoiseSchedule()


def repeat_view(view: View, k: int) -> View:
    """Each frame of ``view`` repeated ``k`` times in a row (frame-major)."""
    return view if k == 1 else view.index(torch.arange(view.K.shape[0], device=view.K.device).repeat_interleave(k))


def guide_x0(x0: Tensor, view: View, max_frac: float, cover: int | None = None) -> Tensor:
    """Silhouette guidance of a denoising step: the network's clean-cloud estimate ``x0`` (network
    coordinates of ``view``, (B, N, 3)) with every point that projects outside both masks of its crop,
    but within ``max_frac`` of their box, moved at its depth to the nearest mask pixel
    (:func:`snap_to_silhouette` in the crop); with ``cover`` (a mask channel, 0 human, 1 object, -1
    their union) the points then also cover that mask (:func:`cover_silhouette`). The sampler then
    steps towards the corrected estimate."""
    cam = view.to_camera(x0).double().cpu().numpy()
    masks = view.masks.cpu().numpy() > 0.5
    K = view.K.double().cpu().numpy()
    out = []
    for p, k, m in zip(cam, K, masks, strict=True):
        union = m.any(0)
        if max_frac > 0:
            p = snap_to_silhouette(p, k, union, max_frac)[0]
        if cover is not None:
            p = cover_silhouette(p, k, union if cover < 0 else m[cover])
        out.append(p)
    return view.from_camera(torch.as_tensor(np.stack(out), dtype=x0.dtype, device=x0.device))


def cover_silhouette(points: np.ndarray, K: np.ndarray, mask: np.ndarray, radius_px: float = 1.0) -> np.ndarray:
    """``points`` (N, 3, camera space) moved, at their depths, so that their projections cover
    ``mask``: every mask pixel with no projected point within ``radius_px`` pulls the point nearest
    to it, and a pulled point moves to the mean of the pixels that pull it."""
    from scipy.spatial import cKDTree

    ys, xs = np.nonzero(mask)
    uv, front = _project(points, K)
    front = np.nonzero(front)[0]
    if len(ys) == 0 or len(front) == 0:
        return points
    uv = uv[front]
    pix = np.stack([xs, ys], 1).astype(np.float64)
    d, j = cKDTree(uv).query(pix)
    far = d > radius_px
    if not far.any():
        return points
    pull, count = np.zeros_like(uv), np.zeros(len(uv))
    np.add.at(pull, j[far], pix[far])
    np.add.at(count, j[far], 1)
    moved = count > 0
    out = np.array(points, dtype=np.float64, copy=True)
    idx = front[moved]
    out[idx, :2] = _unproject_xy(pull[moved] / count[moved, None], points[idx, 2], K)
    return out.astype(points.dtype)


def _step(x: Tensor, eps: Tensor, tt: Tensor, t_prev: Tensor, view: View, guide: float, eta: float,
          generator: torch.Generator | None, cover: int | None = None) -> Tensor:  # fmt: skip
    """One DDIM step; with ``guide > 0`` or ``cover`` towards the silhouette-guided clean estimate (:func:`guide_x0`)."""
    if guide > 0 or cover is not None:
        eps = SCHEDULE.eps_from_x0(x, tt, guide_x0(SCHEDULE.predict_x0(x, tt, eps), view, guide, cover))
    return SCHEDULE.ddim_step(x, eps, tt, t_prev, eta=eta, noise=torch.randn(x.shape, generator=generator).to(x.device))


@torch.no_grad()
def sample_stage1(model: HDMStage1, view: View, num_points: int, steps: int, *, eta: float = 1.0, samples: int = 1,
                  guide: float = 0.0, cover: bool = False,
                  generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """DDIM from pure noise, ``samples`` clouds per frame; ``guide > 0`` snaps and ``cover`` covers
    (the union of the masks) in every step (:func:`guide_x0`). Returns network coordinates
    (B x samples, N, 3), human logits (B x samples, N), both frame-major, and the predicted log
    metric half-size of the crop (B,)."""
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    fmap, glob = model.encode(view)
    log_scale = model.scale_head(glob)[:, 0]
    view, fmap = repeat_view(view, samples), fmap.repeat_interleave(samples, 0)
    b, dev = view.K.shape[0], view.K.device
    x = torch.randn(b, num_points, 3, generator=generator).to(dev)
    ts = ddim_timesteps(steps, start=SCHEDULE.num_steps - 1)
    for i, t in enumerate(ts):
        tt = torch.full((b,), int(t), dtype=torch.long, device=dev)
        eps = model.eps(x, tt, view, fmap, generator=generator)
        t_prev = torch.full((b,), int(ts[i + 1]) if i + 1 < len(ts) else -1, dtype=torch.long, device=dev)
        x = _step(x, eps, tt, t_prev, view, guide, eta, generator, -1 if cover else None)
    return x, model.segment(x, view, fmap), log_scale


def resample(points: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
    """(M, 3) -> (n, 3) by random choice (without replacement when M >= n)."""
    m = points.shape[0]
    if m == 0:
        raise ValueError("cannot resample an empty part")
    if m >= n:
        idx = torch.randperm(m, generator=generator)[:n]
    else:
        idx = torch.cat([torch.randperm(m, generator=generator), torch.randint(0, m, (n - m,), generator=generator)])
    return points[idx]


def split_parts(x: Tensor, logits: Tensor, n: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Split clouds (B, N, 3) by label (logit > 0 = human) and resample each part to ``n`` points. A
    frame where one label is (almost) absent takes the points most likely to be that part (at least 1%)."""
    hs, os_ = [], []
    k = max(1, x.shape[1] // 100)
    for xi, li in zip(x, logits, strict=True):
        h, o = xi[li > 0], xi[li <= 0]
        if h.shape[0] < k:
            h = xi[li.topk(k).indices]
        if o.shape[0] < k:
            o = xi[(-li).topk(k).indices]
        hs.append(resample(h, n, generator))
        os_.append(resample(o, n, generator))
    return torch.stack(hs), torch.stack(os_)


def pool_samples(parts: Tensor, samples: int, n: int, generator: torch.Generator | None = None) -> Tensor:
    """(B x samples, M, 3), frame-major -> (B, n, 3): each frame's samples pooled, then ``n`` of them
    drawn at random (all of them, in random order, when samples x M = n)."""
    if parts.shape[0] % samples:
        raise ValueError(f"{parts.shape[0]} clouds are not a whole number of frames of {samples} samples")
    pooled = parts.reshape(parts.shape[0] // samples, samples * parts.shape[1], 3)
    return torch.stack([resample(p, n, generator) for p in pooled])


def part_frame(points: Tensor) -> tuple[Tensor, Tensor]:
    """(centre (B, 3), radius (B,)) of a part's own normalised frame: its centroid and max radius."""
    c = points.mean(1)
    r = (points - c[:, None]).norm(dim=-1).amax(1).clamp_min(1e-6)
    return c, r


@torch.no_grad()
def refine_stage2(model: HDMStage2, views: tuple[View, View], shared: View, parts: tuple[Tensor, Tensor], *,
                  start: int = 499, steps: int = 25, eta: float = 1.0, samples: int = 1, guide: float = 0.0,
                  cover: bool = False, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Stage 2 from stage-1 parts (unit-depth camera frame, (B x samples, N, 3) each, frame-major;
    ``views`` and ``shared`` have B frames): each part is put in its own frame, noised to step
    ``start`` and denoised with ``steps`` DDIM steps; ``guide > 0`` snaps and ``cover`` covers (each
    part its own mask) in every step, in each part's crop (:func:`guide_x0`). Returns both parts in
    the same camera frame."""
    fmaps = [f.repeat_interleave(samples, 0) for f in model.encode(views)]
    views, shared = tuple(repeat_view(v, samples) for v in views), repeat_view(shared, samples)
    b, dev = shared.K.shape[0], shared.K.device
    pviews = []
    for v, p in zip(views, parts, strict=True):
        c, r = part_frame(p)
        pviews.append(replace(v, centre=c, radius=r))
    ts = ddim_timesteps(steps, start=start)
    t0 = torch.full((b,), int(ts[0]), dtype=torch.long, device=dev)
    xs = [SCHEDULE.q_sample(v.from_camera(p), t0, torch.randn(p.shape, generator=generator).to(dev))
          for v, p in zip(pviews, parts, strict=True)]  # fmt: skip
    for i, t in enumerate(ts):
        tt = torch.full((b,), int(t), dtype=torch.long, device=dev)
        eps = model.eps(tuple(xs), tt, tuple(pviews), fmaps, shared, generator=generator)
        t_prev = torch.full((b,), int(ts[i + 1]) if i + 1 < len(ts) else -1, dtype=torch.long, device=dev)
        xs = [_step(x, e, tt, t_prev, v, guide, eta, generator, c if cover else None)
              for c, (x, e, v) in enumerate(zip(xs, eps, pviews, strict=True))]  # fmt: skip
    return pviews[0].to_camera(xs[0]), pviews[1].to_camera(xs[1])


def snap_to_silhouette(points: np.ndarray, K: np.ndarray, mask: np.ndarray, max_frac: float) -> tuple[np.ndarray, float]:
    """``points`` (N, 3, camera space) whose projection with ``K`` falls outside ``mask`` (H, W, bool)
    but within ``max_frac`` x the larger side of its bounding box move, at their depth, to the
    nearest mask pixel; points outside the image or further away stay. Returns (points, fraction moved)."""
    from scipy.ndimage import distance_transform_edt

    ys, xs = np.nonzero(mask)
    if len(ys) == 0 or len(points) == 0:
        return points, 0.0
    limit = max_frac * max(np.ptp(xs) + 1, np.ptp(ys) + 1)
    dist, (iy, ix) = distance_transform_edt(~mask, return_indices=True)
    uv, front = _project(points, K)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    h, w = mask.shape
    move = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    move[move] = (dist[v[move], u[move]] > 0) & (dist[v[move], u[move]] <= limit)
    out = np.array(points, dtype=np.float64, copy=True)
    if move.any():
        nearest = np.stack([ix[v[move], u[move]], iy[v[move], u[move]]], 1)
        out[move, :2] = _unproject_xy(nearest, points[move, 2], K)
    return out.astype(points.dtype), float(move.mean())


def _project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of camera-space ``points`` (-1 for points not in front of the camera)
    and which are in front (z > 1e-6)."""
    front = points[:, 2] > 1e-6
    uv = np.full((len(points), 2), -1.0)
    uv[front] = (points[front] @ np.asarray(K, dtype=np.float64).T)[:, :2] / points[front, 2:3]
    return uv, front


def _unproject_xy(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera x, y (M, 2) of the pixels ``uv`` (M, 2) at depths ``z`` (M,)."""
    return np.stack([(uv[:, 0] - K[0][2]) * z / K[0][0], (uv[:, 1] - K[1][2]) * z / K[1][1]], 1)
