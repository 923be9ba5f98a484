"""The object's mask evidence: the outside-the-masks distance term (against a naive per-point
reference, with gradients), the re-initialisation of frames whose projection misses the mask, and
the mask IoU of a projection."""

from __future__ import annotations

import numpy as np
import torch

from intertrack.object.optimize import (
    MaskCrops,
    ObjectOptConfig,
    object_mask_iou,
    optimize_object,
    reinit_missing_frames,
)
from intertrack.ops.splat import outside_distance_loss, outside_distance_map

S = 48
K = np.array([[60.0, 0.0, 23.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])


def _disc(cx: float, cy: float, r: float) -> np.ndarray:
    ys, xs = np.mgrid[0:S, 0:S]
    return (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r


def test_outside_distance_matches_a_naive_reference_and_pulls_points_in():
    mask = _disc(20, 26, 6)
    dmap = outside_distance_map(mask)
    assert dmap[mask].max() == 0 and dmap[0, 0] > 20
    g = torch.Generator().manual_seed(0)
    pts = torch.cat([torch.rand(40, 2, generator=g) * 0.8 - 0.4, 1.5 + torch.rand(40, 1, generator=g)], 1).double()
    pts.requires_grad_(True)
    loss = outside_distance_loss(pts[None], torch.as_tensor(K)[None], torch.as_tensor(dmap)[None])
    # naive: project each point, distance to the nearest mask pixel centre (inside the image)
    ys, xs = np.nonzero(mask)
    ref = []
    for p in pts.detach().numpy():
        u, v = (K @ p)[:2] / p[2]
        uc, vc = np.clip(u, 0, S - 1), np.clip(v, 0, S - 1)
        d = np.sqrt((xs - uc) ** 2 + (ys - vc) ** 2).min() + abs(u - uc) + abs(v - vc)
        ref.append(d * d)
    # bilinear interpolation of the exact map: within a pixel of the point-wise value
    assert abs(loss.item() - np.mean(ref)) / np.mean(ref) < 0.1
    loss.sum().backward()
    assert torch.isfinite(pts.grad).all() and pts.grad.abs().sum() > 0
    # a step along the negative gradient lowers the term
    with torch.no_grad():
        moved = pts - 1e-4 * pts.grad / pts.grad.norm()
    after = outside_distance_loss(moved[None], torch.as_tensor(K)[None], torch.as_tensor(dmap)[None])
    assert after.item() < loss.item()
    # points inside the mask cost nothing
    inside = torch.tensor([[[(20 - 23.5) / 60 * 2.0, (26 - 23.5) / 60 * 2.0, 2.0]]], dtype=torch.float64)
    assert outside_distance_loss(inside, torch.as_tensor(K)[None], torch.as_tensor(dmap)[None]).item() < 1e-9


def _crops(masks: np.ndarray) -> MaskCrops:
    t = len(masks)
    return MaskCrops(masks, np.zeros_like(masks), np.repeat(K[None], t, 0), np.zeros(masks.shape, np.float32),
                     np.stack([outside_distance_map(m) for m in masks]))  # fmt: skip


def _ball(centre, n=400, r=0.08, seed=0):
    g = np.random.default_rng(seed)
    d = g.normal(size=(n, 3))
    return np.asarray(centre) + r * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_a_frame_whose_projection_misses_its_mask_is_reinitialised():
    # the object (a sphere at 2 m) is at the image centre in the masks; frame 2's cloud is 0.3 m off
    masks = np.stack([_disc(23.5, 23.5, 3)] * 4)
    pts = np.stack([_ball((0, 0, 2.0), seed=i) for i in range(4)])
    pts[2] += [0.3, 0.0, 0.0]
    shifts, moved = reinit_missing_frames(pts, _crops(masks), np.ones(4, bool), 0.5)
    assert moved == [2]
    assert abs(shifts[2, 0] + 0.3) < 0.02 and np.abs(shifts[[0, 1, 3]]).max() == 0
    # through the optimisation: the re-initialised frame ends where its mask is
    human = np.stack([_ball((0.4, 0, 2.2), seed=10 + i) for i in range(4)])
    cfg = ObjectOptConfig(steps=5, num_points=256, target_points=256, output_points=256, render_size=S, silhouette_frames=4,
                          reinit_miss=0.5)  # fmt: skip
    R = np.repeat(np.eye(3)[None], 4, 0)
    track = optimize_object(pts.astype(np.float32), human.astype(np.float32), R, np.ones(4), _crops(masks), cfg)
    assert track.log["reinitialised"] == [2]
    assert abs(track.t[2, 0]) < 0.05
    off = optimize_object(pts.astype(np.float32), human.astype(np.float32), R, np.ones(4), _crops(masks),
                          ObjectOptConfig(**{**cfg.__dict__, "reinit_miss": 0.0}))  # fmt: skip
    assert off.log["reinitialised"] == [] and off.t[2, 0] > 0.2


def test_object_mask_iou():
    masks = np.stack([_disc(23.5, 23.5, 7), _disc(10, 10, 4), np.zeros((S, S), bool)])
    dense = _ball((0, 0, 2.0), n=4000, r=0.2)  # a disc of 6 px (+ the splat radius) at the centre
    pts = np.stack([dense, dense, dense + np.array([5.0, 0, 0])])
    iou = object_mask_iou(pts, _crops(masks))
    assert iou[0] > 0.7 and iou[1] < 0.1 and np.isnan(iou[2])
