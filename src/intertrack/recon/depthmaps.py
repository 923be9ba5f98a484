"""``depthmaps``: per-frame reconstruction from front and back depth maps, two network passes a
frame (the crop and its mirror image, averaged).

From HDM's union crop of the frame (:mod:`intertrack.recon.hdm_data`: RGB with the background
removed, both masks, the crop's intrinsics) :class:`intertrack.models.depthmaps.DepthMapNet` predicts,
for the human and the object, the depth where each pixel's ray enters the part and where it leaves
it, and each part's amodal silhouette. A part's points are the back-projections of both depths at its
pixels: the pixels of its own mask (where the image says exactly where it is) and, where the other
part covers it, the pixels its predicted amodal silhouette claims (the object behind the hands, the
legs behind a box). Each point is drawn from a pixel at a uniformly random position inside it, so
the clouds have ``num_points`` points whatever the mask's size.

Metric depth as HDM's: the relative depths are scaled by the crop's reference depth ``d``, from the
network's scale head (``depth="learned"``, metric up to the learned size of people and objects) or
from the GT (``depth="gt"``, for evaluating shape alone).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.files import FormatError
from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.models.depthmaps import DepthMapNet, DepthMapNetConfig, DepthMapOutput
from intertrack.models.hdm import View
from intertrack.models.weights import load_state, packaged_weights, weights_id
from intertrack.recon.hdm_data import read_frame_views, views_to_torch
from intertrack.recon.points import PointsSeq, copy_nearest_valid, frame_indices

__all__ = ["DepthMapsConfig", "backproject", "depthmap_points", "depthmaps_weights_ids", "gt_depths", "load_depthmaps", "maps_to_points"]

WEIGHTS = "depthmaps"
INFERENCE_VERSION = 2


@dataclass(frozen=True)
class DepthMapsConfig:
    """Settings of the ``depthmaps`` reconstruction source."""

    num_points: int = 8192
    """points per part and frame."""
    depth: Literal["learned", "gt"] = "learned"
    """metric depth of each frame: the learned scale head, or the GT (needs gt/)."""
    amodal: bool = True
    """add each part's pixels hidden behind the other part where its predicted amodal silhouette is."""
    amodal_threshold: float = 0.5
    """probability above which a pixel is in a part's amodal silhouette."""
    batch: int = 8
    """frames per network pass."""
    weights: Path | None = None
    """weights file (default: the packaged depthmaps weights)."""
    seed: int = 0
    area_weighted: bool = True
    """draw each part's points in proportion to the surface area each pixel's front and back depths
    cover, as the GT surface samples are drawn, instead of the same number per pixel (which leaves
    the sides a ray grazes, where one pixel spans much of the surface, thin). Per-frame F@1cm
    combined, equal -> by area: six val sequences 0.417 -> 0.425 (GT depth), 0.292 -> 0.299
    (learned depth); the test split's 40 frames 0.392 -> 0.401, 0.238 -> 0.245."""
    area_clip: float = 4.0
    """a pixel's area weight is at most this many times that of a surface facing the camera at its
    depth (where a ray grazes the surface, or across a depth edge, the finite-difference area grows
    without bound). Chosen on the val sequences: 2, 4, 8 gave 0.423, 0.425, 0.424 combined (GT depth)."""
    mirror: bool = True
    """average each frame's maps and scale with those of its left-right mirrored crop (a second
    pass; the network was trained with mirrored crops). Per-frame F@1cm combined, without -> with:
    six val sequences (every 8th frame) 0.288 -> 0.294 learned depth, 0.422 -> 0.426 GT depth; the
    test split's 40 frames 0.216 -> 0.238 and 0.387 -> 0.392."""

    def __post_init__(self) -> None:
        if self.num_points < 16:
            raise ValueError(f"depthmaps.num_points must be >= 16, got {self.num_points}")
        if self.batch < 1:
            raise ValueError(f"depthmaps.batch must be >= 1, got {self.batch}")
        if self.area_clip < 1:
            raise ValueError(f"depthmaps.area_clip must be >= 1, got {self.area_clip}")
        if not 0 < self.amodal_threshold < 1:
            raise ValueError(f"depthmaps.amodal_threshold must be in (0, 1), got {self.amodal_threshold}")


def depthmaps_weights_ids(cfg: DepthMapsConfig) -> list[str]:
    """File id of the weights and the inference version (for cache fingerprints)."""
    return [f"inference-v{INFERENCE_VERSION}", weights_id(cfg.weights, WEIGHTS, "depth-map")]


def load_depthmaps(path: Path | None = None) -> tuple[DepthMapNet, dict]:
    """The network from a weights file written by ``intertrack train depthmaps`` (default: packaged)."""
    p = Path(path) if path else packaged_weights(WEIGHTS)
    state, meta = load_state(p)
    if meta.get("model") != "depthmaps" or "net" not in meta:
        raise FormatError(f"{p}: not depth-map weights (its header says model {meta.get('model')!r})")
    net = DepthMapNet(DepthMapNetConfig.from_dict(meta["net"]))
    net.load_state_dict(state)
    return net.eval(), meta


def backproject(u: torch.Tensor, v: torch.Tensor, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-space points (..., 3) of pixel coordinates ``u``, ``v`` at depths ``z`` under ``K`` (3, 3)."""
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x * z, y * z, z], -1)


def pixel_areas(z: torch.Tensor, sel: torch.Tensor, K: torch.Tensor, clip: float) -> torch.Tensor:
    """(S, S) surface area, relative to that of a plane facing the camera at the same depth, that each
    pixel of a depth map ``z`` (S, S) covers, from the depth's finite differences along the rows and
    columns inside the selection ``sel`` (S, S) bool (central where both neighbours are selected,
    one-sided where one is, none where neither is), clipped to [1, ``clip``]. The pixel's tangents
    are dP/du = z_u r + z r_u and dP/dv = z_v r + z r_v for its ray r = K^-1 (u, v, 1); the area is
    |dP/du x dP/dv|, and z^2 |r_u x r_v| for the plane facing the camera."""
    s = z.shape[-1]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    v, u = torch.meshgrid(torch.arange(s, dtype=z.dtype), torch.arange(s, dtype=z.dtype), indexing="ij")
    ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)

    def diff(dim: int) -> torch.Tensor:
        zp, zm = torch.roll(z, -1, dim), torch.roll(z, 1, dim)
        sp, sm = torch.roll(sel, -1, dim), torch.roll(sel, 1, dim)
        idx = torch.arange(s)
        edge_p = (idx == s - 1).view((-1, 1) if dim == 0 else (1, -1))  # no neighbour past the border
        edge_m = (idx == 0).view((-1, 1) if dim == 0 else (1, -1))
        sp, sm = sp & ~edge_p, sm & ~edge_m
        both = (zp - zm) / 2
        return torch.where(sp & sm, both, torch.where(sp, zp - z, torch.where(sm, z - zm, torch.zeros_like(z))))

    zu, zv = diff(1), diff(0)
    ru = torch.stack([1 / fx, torch.zeros(()), torch.zeros(())]).to(z.dtype)
    rv = torch.stack([torch.zeros(()), 1 / fy, torch.zeros(())]).to(z.dtype)
    tu = zu[..., None] * ray + z[..., None] * ru
    tv = zv[..., None] * ray + z[..., None] * rv
    area = torch.linalg.vector_norm(torch.linalg.cross(tu, tv), dim=-1)
    flat = z**2 / (fx * fy)
    return (area / flat.clamp_min(1e-12)).clamp(1.0, clip)


def _part_pixels(own: torch.Tensor, other: torch.Tensor, amodal_prob: torch.Tensor | None, threshold: float) -> torch.Tensor:
    """(S, S) bool: the pixels whose depths make a part's points (see the module docstring)."""
    sel = own > 0.5
    if amodal_prob is not None:
        sel = sel | ((amodal_prob > threshold) & (other > 0.5))
    if not sel.any() and amodal_prob is not None:  # the part is hidden: its amodal guess, or its likeliest pixels
        sel = amodal_prob > threshold
        if not sel.any():
            flat = torch.zeros(amodal_prob.numel(), dtype=torch.bool)
            flat[torch.topk(amodal_prob.reshape(-1), 16).indices] = True
            sel = flat.reshape(amodal_prob.shape)
    return sel


def maps_to_points(out: DepthMapOutput, view: View, depth: torch.Tensor, n: int, *, amodal: bool = True,
                   threshold: float = 0.5, area_clip: float | None = None,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """(human, object) points (B, n, 3), camera space, from the network's maps of ``view`` scaled by
    the reference depths ``depth`` (B,): ``n`` draws of a selected pixel and one of its two depths,
    each pixel and depth equally likely, or (``area_clip`` given) in proportion to the surface area it
    covers (:func:`pixel_areas`)."""
    b, _, s, _ = out.front.shape
    prob = torch.sigmoid(out.amodal) if amodal else None
    parts = []
    for p in range(2):
        pts = torch.zeros(b, n, 3)
        for i in range(b):
            sel = _part_pixels(view.masks[i, p], view.masks[i, 1 - p], None if prob is None else prob[i, p], threshold)
            if not sel.any():  # no pixel at all (no amodal guess asked for): the crop centre's ray
                sel = torch.zeros(s, s, dtype=torch.bool)
                sel[s // 2, s // 2] = True
            ys, xs = torch.nonzero(sel, as_tuple=True)
            zf, zb = depth[i] * (1 + out.front[i, p]), depth[i] * (1 + out.back[i, p])
            if area_clip is None:
                pick = torch.randint(len(ys), (n,), generator=generator)
                layer = torch.randint(2, (n,), generator=generator)
            else:
                # at unit depth (the areas are relative, so the reference depth does not change them)
                w = torch.cat([pixel_areas(1 + out.front[i, p], sel, view.K[i], area_clip)[ys, xs],
                               pixel_areas(1 + out.back[i, p], sel, view.K[i], area_clip)[ys, xs]])  # fmt: skip
                draw = torch.multinomial(w, n, replacement=True, generator=generator)
                pick, layer = draw % len(ys), draw // len(ys)
            jitter = torch.rand(n, 2, generator=generator) - 0.5
            z = torch.where(layer == 0, zf[ys[pick], xs[pick]], zb[ys[pick], xs[pick]])
            pts[i] = backproject(xs[pick].float() + jitter[:, 0], ys[pick].float() + jitter[:, 1], z, view.K[i])
        parts.append(pts)
    return parts[0], parts[1]


def mirror_arrays(image: np.ndarray, masks: np.ndarray, dist: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, ...]:
    """The crops of :func:`~intertrack.recon.hdm_data.views_to_torch`'s arrays mirrored left-right:
    the mirrored scene (x -> -x) seen by the camera with the mirrored principal point, as training
    mirrors them (:meth:`~intertrack.recon.depthmaps_data.DepthMapsCache.batch`)."""
    s = image.shape[2]  # image (B, S, S, 3); masks and dist (B, 2, S, S)
    Km = np.array(K, copy=True)
    Km[:, 0, 2] = s - 1 - Km[:, 0, 2]
    return (np.ascontiguousarray(image[:, :, ::-1]), np.ascontiguousarray(masks[..., ::-1]),
            np.ascontiguousarray(dist[..., ::-1]), Km)  # fmt: skip


@torch.no_grad()
def average_with_mirror(net: DepthMapNet, out: DepthMapOutput, image: np.ndarray, masks: np.ndarray, dist: np.ndarray,
                        K: np.ndarray) -> DepthMapOutput:  # fmt: skip
    """``out`` (the network's output on these crops) averaged with its output on the mirrored crops,
    mirrored back: front and back depths and amodal logits per pixel, the log scale per crop."""
    m = net(views_to_torch(*mirror_arrays(image, masks, dist, K)))
    return DepthMapOutput(*((a + b.flip(-1)) / 2 for a, b in ((out.front, m.front), (out.back, m.back), (out.amodal, m.amodal))),
                          (out.log_scale + m.log_scale) / 2)  # fmt: skip


def gt_depths(seq: IntertrackSequence, frames: list[int] | None = None) -> np.ndarray:
    """Per listed frame (all: None) the GT reference depth ``depth="gt"`` uses (:func:`~intertrack.recon.depthmaps_data.reference_depth` of the GT meshes)."""
    from intertrack.recon.depthmaps_data import reference_depth

    gh, go = seq.gt_human(), seq.gt_object()
    if gh is None or go is None:
        raise UserError(f"{seq.root}: depthmaps.depth='gt' needs gt/human.npz and gt/object.npz; use depth='learned'")
    ov = go.vertices_cam()
    frames = range(len(seq)) if frames is None else frames
    return np.array([reference_depth(gh.vertices[i], gh.faces, ov[i], go.faces) for i in frames], np.float32)


@torch.no_grad()
def depthmap_points(seq: IntertrackSequence, cfg: DepthMapsConfig | None = None, *, frames: list[int] | None = None,
                    progress: bool = True) -> PointsSeq:  # fmt: skip
    """The depth-map model's per-frame human and object points of ``seq`` (camera space, metres), of
    every frame or of the listed ``frames`` (in that order). Frames without any mask pixel copy the
    nearest frame that has some (``info["empty_frames"]``)."""
    from tqdm import tqdm

    cfg = cfg or DepthMapsConfig()
    frames = frame_indices(frames, len(seq))
    net, meta = load_depthmaps(cfg.weights)
    size = net.cfg.image_size
    views = [read_frame_views(seq, i, size) for i in frames]
    valid = [i for i, v in enumerate(views) if v is not None]
    if not valid:
        raise UserError(f"{seq.root}: no frame has human or object mask pixels; the depth-map model needs the masks")
    gt = gt_depths(seq, frames) if cfg.depth == "gt" else None
    g = torch.Generator().manual_seed(cfg.seed)
    n = cfg.num_points
    hum = np.zeros((len(frames), n, 3), np.float32)
    obj = np.zeros((len(frames), n, 3), np.float32)
    depths = np.zeros(len(frames), np.float32)
    for a in tqdm(range(0, len(valid), cfg.batch), desc="depthmaps", disable=not progress, unit="batch"):
        idx = valid[a : a + cfg.batch]
        fv = [views[i] for i in idx]
        arrays = [np.stack([getattr(v, k)[0] for v in fv]) for k in ("image", "masks", "dist", "K")]
        view = views_to_torch(*arrays)
        out = net(view)
        if cfg.mirror:
            out = average_with_mirror(net, out, *arrays)
        d = torch.as_tensor(gt[idx]) if gt is not None else out.log_scale.exp() / view.radius
        h, o = maps_to_points(out, view, d, n, amodal=cfg.amodal, threshold=cfg.amodal_threshold,
                              area_clip=cfg.area_clip if cfg.area_weighted else None, generator=g)  # fmt: skip
        hum[idx], obj[idx], depths[idx] = h.numpy(), o.numpy(), d.numpy()
    empty = [i for i, v in enumerate(views) if v is None]
    copy_nearest_valid(valid, empty, hum, obj, depths)
    info = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
            "weights_step": meta.get("step"), "empty_frames": [frames[i] for i in empty], "depth_m": depths.round(4).tolist()}  # fmt: skip
    return PointsSeq(hum, obj, "depthmaps", info)
