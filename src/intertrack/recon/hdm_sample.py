"""HDM sampling: stage 1 (joint cloud + labels) and stage 2 (two parts, started from stage 1 at an
intermediate step), on batches of frames. Coordinates follow :mod:`intertrack.recon.hdm_data`.

``samples = K > 1`` draws K independent samples per frame in one batch (frame-major: rows
``b K .. b K + K - 1`` belong to frame ``b``), with each image encoded once; :func:`pool_samples`
merges a frame's samples into one cloud."""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from intertrack.models.diffusion import NoiseSchedule, ddim_timesteps
from intertrack.models.hdm import HDMStage1, HDMStage2, View

__all__ = ["part_frame", "pool_samples", "refine_stage2", "repeat_view", "resample", "sample_stage1", "split_parts"]

SCHEDULE = NoiseSchedule()


def repeat_view(view: View, k: int) -> View:
    """Each frame of ``view`` repeated ``k`` times in a row (frame-major)."""
    return view if k == 1 else view.index(torch.arange(view.K.shape[0], device=view.K.device).repeat_interleave(k))


@torch.no_grad()
def sample_stage1(model: HDMStage1, view: View, num_points: int, steps: int, *, eta: float = 1.0, samples: int = 1,
                  generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """DDIM from pure noise, ``samples`` clouds per frame. Returns network coordinates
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
        x = SCHEDULE.ddim_step(x, eps, tt, t_prev, eta=eta, noise=torch.randn(x.shape, generator=generator).to(dev))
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
                  start: int = 499, steps: int = 25, eta: float = 1.0, samples: int = 1,
                  generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Stage 2 from stage-1 parts (unit-depth camera frame, (B x samples, N, 3) each, frame-major;
    ``views`` and ``shared`` have B frames): each part is put in its own frame, noised to step
    ``start`` and denoised with ``steps`` DDIM steps. Returns both parts in the same camera frame."""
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
        xs = [SCHEDULE.ddim_step(x, e, tt, t_prev, eta=eta, noise=torch.randn(x.shape, generator=generator).to(dev))
              for x, e in zip(xs, eps, strict=True)]  # fmt: skip
    return pviews[0].to_camera(xs[0]), pviews[1].to_camera(xs[1])
