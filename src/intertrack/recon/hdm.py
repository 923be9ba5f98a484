"""``hdm``: per-frame template-free reconstruction from the RGB frame and the two masks (HDM, Xie et
al., CVPR 2024), the tracker's default first stage.

Per frame: crops (:mod:`intertrack.recon.hdm_data`), stage 1 samples one cloud of human + object
points with DDIM and labels it, stage 2 refines the two parts from stage 1 (noised to step
``stage2_start``, then ``stage2_steps`` DDIM steps), and the unit-depth result is scaled to metres by the
learned depth (or the GT depth, ``depth="gt"``, as HDM's BEHAVE numbers are computed). Frames without
any mask pixel copy the nearest frame that has some (listed in ``info["empty_frames"]``).

Pooled samples (``samples``, ours, not in HDM; off by default): each frame draws ``samples``
independent stage-1 clouds of ``stage1_points`` (2,048 works best here, as in training), refines each with stage 2 to
``num_points / samples`` points per part and pools them. The same number of points drawn from
several samples covers more of the surface than one sample's (three full samples on 48 val frames,
GT depth: recall at 1 cm 0.39 -> 0.45 for the same precision); the diversity is stage 1's (three
stage-2 runs from one stage-1 cloud gain +0.003 combined). On those frames with the learned depth (two
seeds) two samples of 2,048 gave combined F@1cm +0.006 and object +0.014 for 1.55x the time;
three did no better, one stage-2 run from pooled stage-1 clouds worse. On the test split's 40
frames +0.010 combined per frame, but the whole tracker on all 64 frames of the ten sequences
gained only +0.003 (learned depth) and lost 0.008 with a known height (docs/per-frame-models.md), so the default
stays one sample of 4,096.

Silhouette snapping (``snap``, ours, not in HDM): a point of either part whose projection falls
outside both masks, but within ``snap_max`` of them (a fraction of the masks' box), moves in the
image plane, at its depth, to the nearest mask pixel. The networks' clouds spread past the
silhouette by a few pixels (on two test sequences 14-22% of their points, against 2-7% of GT
surface points, most within 3-5% of the box); points further out are left alone, since they may
be parts hidden behind something that is in neither mask.

Silhouette guidance (``guide``, ours, not in HDM; on by default): in every DDIM step of both stages
the network's clean-cloud estimate is corrected in the crop before the step is taken towards it:
points projecting just outside both masks snap onto them (as above, within ``snap_max``), then
every mask pixel with no projected point within a pixel pulls the point nearest to it, which moves,
at its depth, to the mean of the pixels pulling it (stage 1: the union of the masks; stage 2: each
part's own mask). The denoiser sees the corrected cloud at the next step and places the moved points
in depth. Without it the clouds leave ~10% of the silhouette uncovered (mask pixels more than
2 px from any projected point; GT surface samples: 0%), the drawn-in limbs. On 48 val frames
(learned depth, two seeds) it raises F@1cm combined 0.257 -> 0.272 (human +0.013, object +0.019);
stage-1 coverage gives most of it, coverage without the in-step snapping only 0.263, and two cover
passes per step no more than one. On the test split +0.017 / +0.016 combined per frame (learned /
GT depth) for ~0.2 s (+7%) per frame (docs/per-frame-models.md).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.files import FormatError, read_mask
from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.models.hdm import HDMNetConfig, HDMStage1, HDMStage2
from intertrack.models.weights import load_state, packaged_weights, weights_id
from intertrack.recon.hdm_data import VIEWS, read_frame_views, views_to_torch
from intertrack.recon.hdm_sample import (
    pool_samples,
    refine_stage2,
    repeat_view,
    sample_stage1,
    snap_to_silhouette,
    split_parts,
)
from intertrack.recon.points import PointsSeq, copy_nearest_valid, frame_indices

__all__ = ["HDMConfig", "gt_depths", "hdm_points", "hdm_weights_ids", "load_hdm", "snap_to_silhouette"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HDMConfig:
    """Settings of the ``hdm`` reconstruction source."""

    steps: int = 25
    """stage-1 DDIM steps (from pure noise)."""
    stage2: bool = True
    """refine the two parts with stage 2 (False: the stage-1-only ablation)."""
    stage2_steps: int = 15
    """stage-2 DDIM steps, from step ``stage2_start`` down (15: +0.01 F@1cm over 10 for +0.6 s a frame;
    docs/per-frame-models.md)."""
    stage2_start: int = 499
    """diffusion step stage 2 starts from (HDM: 499)."""
    samples: int = 1
    """independent samples per frame, pooled: each is a stage-1 cloud of ``stage1_points`` refined by
    stage 2 to ``num_points / samples`` points per part (see the module docstring; ``2`` with
    ``stage1_points=2048`` scores higher per frame, not in the tracker)."""
    stage1_points: int = 4096
    """points of each stage-1 cloud (human + object; the packaged model was trained with 2,048)."""
    num_points: int = 8192
    """points per part in the output (stage 2 samples this many per part)."""
    depth: Literal["learned", "gt"] = "learned"
    """metric depth of each frame: the learned scale head, or the GT (needs gt/; for evaluating shape alone)."""
    eta: float = 1.0
    """DDIM eta (1 = DDPM variance, HDM's setting)."""
    batch: int = 4
    """frames per batch."""
    weights_stage1: Path | None = None
    """stage-1 weights (default: the packaged hdm_stage1)."""
    weights_stage2: Path | None = None
    """stage-2 weights (default: the packaged hdm_stage2)."""
    seed: int = 0
    """random seed (same seed, same points)."""
    snap: bool = True
    """move points projecting just outside both masks onto them (see the module docstring)."""
    snap_max: float = 0.1
    """farthest a point is snapped, as a fraction of the larger side of the masks' bounding box (after
    sampling with ``snap``, and in every denoising step with ``guide``)."""
    guide: bool = True
    """silhouette guidance in every denoising step of both stages (see the module docstring)."""

    def __post_init__(self) -> None:
        for name in ("steps", "stage2_steps", "batch", "samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"hdm.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.stage2_start < 1000:
            raise ValueError(f"hdm.stage2_start must be in 1..999, got {self.stage2_start}")
        if not self.snap_max >= 0:
            raise ValueError(f"hdm.snap_max must be >= 0, got {self.snap_max}")
        if self.stage1_points < 64 or self.num_points < 16:
            raise ValueError("hdm.stage1_points must be >= 64 and hdm.num_points >= 16")


def _weights(path: Path | None, name: str) -> Path:
    return Path(path) if path else packaged_weights(name)


INFERENCE_VERSION = 4
"""Bumped when inference changes its output for the same weights and settings (2: the removed
background at 0, as in training; 3: silhouette snapping; 4: silhouette guidance), so that cached
recon stages are recomputed."""


def hdm_weights_ids(cfg: HDMConfig) -> list[str]:
    """File ids of the weights ``cfg`` uses, and the inference version (for cache fingerprints)."""
    ids = [f"inference-v{INFERENCE_VERSION}", weights_id(cfg.weights_stage1, "hdm_stage1", "HDM stage-1")]
    if cfg.stage2:
        ids.append(weights_id(cfg.weights_stage2, "hdm_stage2", "HDM stage-2"))
    return ids


def load_hdm(path: Path | None, stage: int) -> tuple[torch.nn.Module, dict]:
    """An HDM stage from a weights file written by ``intertrack train hdm`` (default: the packaged one)."""
    p = _weights(path, f"hdm_stage{stage}")
    state, meta = load_state(p)
    if meta.get("stage") != stage or "net" not in meta:
        raise FormatError(f"{p}: not HDM stage-{stage} weights (its header says stage {meta.get('stage')!r})")
    model = (HDMStage1 if stage == 1 else HDMStage2)(HDMNetConfig.from_dict(meta["net"]))
    model.load_state_dict(state)
    return model.eval(), meta


def _frame_inputs(seq: IntertrackSequence, frames: list[int], size: int) -> tuple[list, list[int]]:
    """Crops of the frames (None for frames without any mask pixel) and the positions of those."""
    out = [read_frame_views(seq, i, size) for i in frames]
    empty = [pos for pos, v in enumerate(out) if v is None]
    if len(empty) == len(frames):
        raise UserError(f"{seq.root}: no frame has human or object mask pixels; HDM needs the masks")
    return out, empty


def gt_depths(seq: IntertrackSequence) -> np.ndarray:
    """Per frame (T,) the GT depth HDM's ``depth="gt"`` places its unit-depth samples at: the mean z of the GT human and object vertices."""
    gh, go = seq.gt_human(), seq.gt_object()
    if gh is None or go is None:
        raise UserError(f"{seq.root}: hdm.depth='gt' needs gt/human.npz and gt/object.npz; use depth='learned'")
    allv = np.concatenate([gh.vertices, go.vertices_cam()], axis=1)
    return allv[..., 2].mean(1)


@torch.no_grad()
def hdm_points(seq: IntertrackSequence, cfg: HDMConfig | None = None, *, frames: list[int] | None = None,
               progress: bool = True) -> PointsSeq:  # fmt: skip
    """HDM's per-frame human and object points of ``seq`` (camera space, metres), of every frame or of
    the listed ``frames`` (in that order)."""
    from tqdm import tqdm

    cfg = cfg or HDMConfig()
    frames = frame_indices(frames, len(seq))
    s1, meta1 = load_hdm(cfg.weights_stage1, 1)
    s2 = load_hdm(cfg.weights_stage2, 2)[0] if cfg.stage2 else None
    size = s1.cfg.image_size
    views, empty = _frame_inputs(seq, frames, size)
    valid = [i for i, v in enumerate(views) if v is not None]
    gt_depth = gt_depths(seq)[frames] if cfg.depth == "gt" else None
    g = torch.Generator().manual_seed(cfg.seed)
    n = cfg.num_points
    hum = np.zeros((len(frames), n, 3), np.float32)
    obj = np.zeros((len(frames), n, 3), np.float32)
    depths = np.zeros(len(frames), np.float32)
    for a in tqdm(range(0, len(valid), cfg.batch), desc="hdm", disable=not progress, unit="batch"):
        idx = valid[a : a + cfg.batch]
        fv = [views[i] for i in idx]
        kind = {w: views_to_torch(*(np.stack([getattr(v, k)[j] for v in fv]) for k in ("image", "masks", "dist", "K")))
                for j, w in enumerate(VIEWS)}  # fmt: skip
        union = kind["union"]
        k, guide = cfg.samples, cfg.snap_max if cfg.guide else 0.0
        x, logits, log_scale = sample_stage1(s1, union, cfg.stage1_points, cfg.steps, eta=cfg.eta, samples=k,
                                            guide=guide, cover=cfg.guide, generator=g)
        ph, po = split_parts(repeat_view(union, k).to_camera(x), logits, -(-n // k), g)
        if s2 is not None:
            ph, po = refine_stage2(s2, (kind["human"], kind["object"]), union, (ph, po), start=cfg.stage2_start,
                                   steps=cfg.stage2_steps, eta=cfg.eta, samples=k, guide=guide,
                                   cover=cfg.guide, generator=g)  # fmt: skip
        if k > 1:
            ph, po = pool_samples(ph, k, n, g), pool_samples(po, k, n, g)
        d = torch.as_tensor(gt_depth[idx], dtype=torch.float32) if gt_depth is not None else log_scale.exp() / union.radius
        hum[idx] = (ph * d[:, None, None]).numpy()
        obj[idx] = (po * d[:, None, None]).numpy()
        depths[idx] = d.numpy()
    snapped = []
    if cfg.snap:
        K = np.asarray(seq.meta.K, dtype=np.float64)
        for i in valid:
            d = seq.frame_dir(frames[i])
            union = read_mask(d / "human_mask.png") | read_mask(d / "object_mask.png")
            (hum[i], a), (obj[i], b) = (snap_to_silhouette(p, K, union, cfg.snap_max) for p in (hum[i], obj[i]))
            snapped.append((a + b) / 2)
    copy_nearest_valid(valid, empty, hum, obj, depths)
    info = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
            "weights_step": meta1.get("step"), "empty_frames": [frames[i] for i in empty], "depth_m": depths.round(4).tolist(),
            "snapped_fraction": float(np.mean(snapped)) if snapped else 0.0}  # fmt: skip
    return PointsSeq(hum, obj, "hdm" if cfg.stage2 else "hdm-stage1", info)
