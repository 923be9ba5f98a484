"""Training of the depth-map model (``intertrack train depthmaps``) with the shared loop
(:mod:`intertrack.models.training`: resumable, EMA, held-out curve, data-parallel with ``torchrun``).

Loss per frame: L1 of the front and back relative depths of each part over the pixels the part covers
(its GT amodal silhouette, so hidden parts are learned too), in units of :data:`DEPTH_SCALE`; binary
cross-entropy of the amodal silhouettes (weight ``amodal_weight``); L1 of the scale head's
``log(d * radius)``. Augmentation per frame, each from the frame's own seed: the masks' realism
augmentation (HDM's), colour gain and offset, and a left-right mirror.

Validation (held-out frames, EMA weights): the mean absolute depth error over each part's visible
pixels (percent of the reference depth), the amodal silhouettes' IoU, the scale head's error
(percent), and F@1cm of the points against the GT depth layers' points at the GT depth.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from intertrack.data.sequence import datasets
from intertrack.models.depthmaps import DEPTH_SCALE, DepthMapNet, DepthMapNetConfig
from intertrack.models.training import LoopConfig, main_process_first, run_training
from intertrack.recon.depthmaps import backproject, maps_to_points
from intertrack.recon.depthmaps_data import DepthMapCache, build_cache

__all__ = ["DepthMapTask", "DepthMapTrainConfig", "train_depthmaps"]


@dataclass(frozen=True)
class DepthMapTrainConfig:
    """``intertrack train depthmaps`` settings."""

    data: tuple[Path, ...]
    """ProciGen-Video folder(s) with a train split (``intertrack synth --split train``)."""
    out: Path
    """run folder (caches, checkpoint, log.jsonl, depthmaps.safetensors)."""
    val_data: Path | None = None
    """folder with a val split (default: the first of ``data``)."""
    width: int = 32
    levels: int = 4
    image_size: int = 112
    frame_stride: int = 1
    """cache every n-th frame of each training sequence."""
    mask_aug: float = 0.5
    """strength of the masks' realism augmentation (0: off)."""
    colour_aug: bool = True
    flip: bool = True
    amodal_weight: float = 0.5
    val_frames: int = 48


class DepthMapTask:
    """The depth-map model as a :class:`intertrack.models.training.TrainTask`."""

    name = "depthmaps"

    def __init__(self, cfg: DepthMapTrainConfig, *, progress: bool = True):
        self.cfg = cfg
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        data = datasets(cfg.data)
        self.train = DepthMapCache(build_cache(data, "train", out / f"cache{cfg.image_size}" / "train", image_size=cfg.image_size,
                                               frame_stride=cfg.frame_stride, progress=progress))  # fmt: skip
        self.val = DepthMapCache(build_cache(cfg.val_data or data[0], "val", out / f"cache{cfg.image_size}" / "val",
                                             image_size=cfg.image_size, frame_stride=4, progress=progress))  # fmt: skip
        self.val_idx = np.linspace(0, len(self.val) - 1, min(cfg.val_frames, len(self.val))).round().astype(int)
        self.net_cfg = DepthMapNetConfig(image_size=cfg.image_size, width=cfg.width, levels=cfg.levels)

    def build_model(self) -> DepthMapNet:
        return DepthMapNet(self.net_cfg)

    def train_size(self) -> int:
        return len(self.train)

    def make_batch(self, indices: np.ndarray, seeds: np.ndarray):
        from intertrack.data.augment import augment_masks

        rngs = [np.random.default_rng(int(s)) for s in seeds]
        flip = np.array([self.cfg.flip and r.random() < 0.5 for r in rngs])
        augment = None
        if self.cfg.mask_aug > 0:
            strength = self.cfg.mask_aug

            def augment(masks: np.ndarray) -> np.ndarray:
                return np.stack([np.stack(augment_masks(m[0], m[1], r, strength=strength)) for m, r in zip(masks, rngs, strict=True)])

        view, rel, d = self.train.batch(indices, augment, flip)
        if self.cfg.colour_aug:
            gain = torch.as_tensor(np.stack([r.uniform(0.75, 1.25, 3) for r in rngs]))
            bias = torch.as_tensor(np.array([r.uniform(-0.1, 0.1) for r in rngs]))
            view = view.jitter_colour(gain, bias)
        return view, torch.as_tensor(rel), torch.as_tensor(d)

    def loss(self, model, batch, device: str):
        view, rel, d = batch
        view = view.to(device)
        rel, d = rel.to(device), d.to(device)
        out = model(view)
        return depthmap_loss(out, view, rel, d, self.cfg.amodal_weight)

    @torch.no_grad()
    def validate(self, model, device: str) -> dict[str, float]:
        from intertrack.eval.metrics import fscore

        rows = {"depth_err_pct_human": [], "depth_err_pct_object": [], "amodal_iou_human": [], "amodal_iou_object": [],
                "scale_err_pct": [], "f1cm_human": [], "f1cm_object": []}  # fmt: skip
        g = torch.Generator().manual_seed(0)
        model = model.to(device).eval()
        for a in range(0, len(self.val_idx), 8):
            idx = self.val_idx[a : a + 8]
            view, rel, d = self.val.batch(idx)
            out = model(view.to(device))
            out = type(out)(*(getattr(out, k).cpu() for k in ("front", "back", "amodal", "log_scale")))
            rel = torch.as_tensor(rel)
            dt = torch.as_tensor(d)
            pred_d = out.log_scale.exp() / view.radius
            rows["scale_err_pct"] += (100 * (pred_d / dt - 1).abs()).tolist()
            ph, po = maps_to_points(out, view, dt, 4096, generator=g)
            for p, pts in enumerate((ph, po)):
                name = ("human", "object")[p]
                for i in range(len(idx)):
                    cover = torch.isfinite(rel[i, 2 * p])
                    vis = (view.masks[i, p] > 0.5) & cover
                    if vis.any():
                        err = torch.cat([(out.front[i, p] - rel[i, 2 * p])[vis], (out.back[i, p] - rel[i, 2 * p + 1])[vis]])
                        rows[f"depth_err_pct_{name}"].append(100 * err.abs().mean().item())
                    pred = torch.sigmoid(out.amodal[i, p]) > 0.5
                    union = (pred | cover).sum().item()
                    if union:
                        rows[f"amodal_iou_{name}"].append((pred & cover).sum().item() / union)
                    if cover.any():
                        gt = _layer_points(rel[i, 2 * p : 2 * p + 2], cover, view.K[i], float(dt[i]))
                        rows[f"f1cm_{name}"].append(float(fscore(pts[i][None], gt[None], 0.01)[0]))
        res = {k: round(float(np.mean(v)), 4) for k, v in rows.items() if v}
        res["f1cm_combined"] = round((res.get("f1cm_human", 0) + res.get("f1cm_object", 0)) / 2, 4)
        return res

    def metadata(self) -> dict:
        return {"model": "depthmaps", "net": self.net_cfg.to_dict(), "train_frames": len(self.train),
                "sequences": self.train.names, "data": {k: str(v) for k, v in asdict(self.cfg).items()}}  # fmt: skip


def _layer_points(rel2: torch.Tensor, cover: torch.Tensor, K: torch.Tensor, d: float) -> torch.Tensor:
    """GT points of a part: both depth layers back-projected at the pixel centres it covers."""
    ys, xs = torch.nonzero(cover, as_tuple=True)
    pts = [backproject(xs.float(), ys.float(), d * (1 + rel2[k, ys, xs]), K) for k in range(2)]
    return torch.cat(pts)


def depthmap_loss(out, view, rel: torch.Tensor, d: torch.Tensor, amodal_weight: float) -> tuple[torch.Tensor, dict]:
    """The training loss (see the module docstring) and its parts."""
    parts = {}
    total = 0.0
    for p, name in enumerate(("human", "object")):
        cover = torch.isfinite(rel[:, 2 * p])
        target = torch.nan_to_num(rel[:, 2 * p : 2 * p + 2])
        err = (torch.stack([out.front[:, p], out.back[:, p]], 1) - target).abs() / DEPTH_SCALE
        l_depth = (err * cover[:, None]).sum() / (2 * cover.sum()).clamp(min=1)
        l_amodal = F.binary_cross_entropy_with_logits(out.amodal[:, p], cover.float())
        parts[f"depth_{name}"], parts[f"amodal_{name}"] = l_depth.item(), l_amodal.item()
        total = total + l_depth + amodal_weight * l_amodal
    target_scale = torch.log(d * view.radius)
    l_scale = (out.log_scale - target_scale).abs().mean()
    parts["scale"] = l_scale.item()
    return total + l_scale, parts


def train_depthmaps(cfg: DepthMapTrainConfig, loop: LoopConfig | None = None, *, progress: bool = True) -> Path:
    """Train the depth-map model with the shared loop's settings ``loop``; returns the path of its EMA weights."""
    loop = loop or LoopConfig()
    with main_process_first(loop.device) as ctx:  # rank 0 builds the caches, the others then read them
        task = DepthMapTask(cfg, progress=progress and ctx.main)
    return run_training(task, loop, cfg.out, progress=progress)
