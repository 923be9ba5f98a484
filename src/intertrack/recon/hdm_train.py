"""``intertrack train hdm``: train HDM's stage 1 or stage 2 on a ProciGen-Video dataset, with the
shared loop (:mod:`intertrack.models.training`; the run folder of stage k is ``OUT/stage<k>``).

Resumable (``OUT/stage{1,2}/checkpoint.pt`` holds the model, EMA, optimiser and step), seeded,
data-parallel with ``torchrun``, with a progress bar and a JSON-lines log (``log.jsonl``) of the
training losses and the held-out scores. The loop's settings for HDM (:data:`HDM_LOOP`): AdamW
(lr 6e-4, betas 0.95 / 0.999, weight decay 1e-6), 200 warm-up steps (again after ``--init-from``,
which continues the file's step count), cosine to 10%, gradient norm clipped at 50, EMA 0.999. Each
frame's crops, points, mask and colour augmentation, diffusion step and noise come from its own
seed (the denoiser's random point subsets from the first seed of the process's share). Held-out
scores: stage 1 samples the validation frames with the EMA weights and reports F@1cm
(normalized protocol, GT depth) and the scale head's error; stage 2 denoises GT parts noised to step
499 (its job at test time, but from GT parts instead of stage-1 output). The EMA weights are written as
fp16 safetensors (``hdm_stage{1,2}.safetensors``) at every validation and at the end.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.sequence import datasets
from intertrack.errors import UserError
from intertrack.eval.protocols import Part, evaluate_sequence
from intertrack.models.hdm import HDMNetConfig, HDMStage1, HDMStage2, View
from intertrack.models.training import LoopConfig, main_process_first, run_training
from intertrack.recon.hdm_data import HDMCache, build_cache
from intertrack.recon.hdm_sample import (
    SCHEDULE,
    part_frame,
    refine_stage2,
    sample_stage1,
    split_parts,
)

__all__ = ["HDM_LOOP", "HDMTask", "HDMTrainConfig", "train_hdm"]

log = logging.getLogger(__name__)

HDM_LOOP = LoopConfig(steps=6000, batch=8, lr=6e-4, weight_decay=1e-6, betas=(0.95, 0.999), warmup=200, min_lr=0.1,
                      ema=0.999, clip=50.0, val_every=500, save_every=200, init_continue=True)  # fmt: skip
"""HDM's loop settings (the packaged weights' recipe; lr: HDM's 3e-4 at batch 64 for 500k steps, higher
here for a short run): ``intertrack train hdm``'s defaults."""


@dataclass
class HDMTrainConfig:
    """HDM's own training settings (the loop's are :class:`LoopConfig`; defaults: the committed
    weights' recipe, except ``mask_aug``, added after them: they were trained with 0)."""

    data: tuple[Path, ...]
    """dataset(s) written by `intertrack synth` (their train splits are trained on together)."""
    val_data: Path | None = None
    """dataset whose val split gives the held-out curve (default: --data)."""
    out: Path = Path("runs/hdm")
    """folder for caches, checkpoints, logs and weights (resumes from OUT/stage<k>/checkpoint.pt)."""
    stage: Literal[1, 2] = 1
    """which stage to train (HDM trains them separately)."""
    frame_stride: int = 1
    """every k-th frame of each training sequence goes into the cache (neighbouring frames are
    near-duplicates; 2 halves the cache of a many-view dataset)."""
    points: int = 2048
    """training points per frame: stage 1 the joint cloud (half human, half object); stage 2 per part, half of it."""
    image_size: int = 112
    width: int = 32
    feat_dim: int = 32
    image_encoder: Literal["unet", "dinov2"] = "unet"
    """``unet`` (trained from scratch) or ``dinov2`` (frozen, from --dinov2-path, with a trained head;
    needs ``pip install 'intertrack[dinov2]'``; the weights then need that folder to load)."""
    dinov2_path: Path | None = None
    """Hugging Face DINOv2 folder (config.json + model.safetensors) for --image-encoder dinov2; never downloaded."""
    seg_weight: float = 3.0
    """stage 1: weight of the segmentation MSE (HDM: 3)."""
    scale_weight: float = 1.0
    """stage 1: weight of the log-scale MSE."""
    part_jitter: float = 0.05
    """stage 2: jitter of each part's centre (x its radius) and log radius, as stage-1 estimates are not exact."""
    mask_aug: float = 0.5
    """strength of the mask-realism augmentation (:func:`intertrack.data.augment.augment_masks`: edges
    in or out, boundary jitter, holes, occluder cut-outs, JPEG round trip) applied to the crops' masks,
    their distance transforms and the masked image; 0 = GT masks as rendered."""
    val_frames: int = 32
    val_steps: int = 20
    """DDIM steps when validating."""


def _jitter_colour(view: View, rng: np.random.Generator) -> View:
    b = view.image.shape[0]
    return view.jitter_colour(torch.as_tensor(rng.uniform(0.75, 1.25, (b, 3))), torch.as_tensor(rng.uniform(-0.1, 0.1, b)))


def mask_augmenter(rng: np.random.Generator, strength: float) -> Callable[[np.ndarray], np.ndarray] | None:
    """The mask-realism augmentation of training (:func:`~intertrack.data.augment.augment_masks` on each
    crop's masks, at the crop's resolution) as the ``augment`` of :meth:`HDMCache.view`; None at
    ``strength`` 0."""
    if strength <= 0:
        return None
    from intertrack.data.augment import augment_masks

    def augment(masks: np.ndarray) -> np.ndarray:  # (B, 2, S, S) bool
        return np.stack([np.stack(augment_masks(m[0], m[1], rng, strength=strength)) for m in masks])

    return augment


def stage1_batch(cache: HDMCache, idx: np.ndarray, n: int, rng: np.random.Generator, mask_aug: float = 0.0):
    """(view, x0 (B, n, 3) network coords, labels (B, n), log-scale target (B,), depth (B,)); the masks
    augmented at strength ``mask_aug`` (:func:`mask_augmenter`)."""
    view = cache.view(idx, "union", mask_augmenter(rng, mask_aug))
    h, o = cache.points(idx, n // 2, rng)
    p = torch.cat([h, o], 1)
    d = p[..., 2].mean(1)
    x0 = view.from_camera(p / d[:, None, None])
    labels = torch.cat([torch.ones(h.shape[:2]), torch.zeros(o.shape[:2])], 1)
    return view, x0, labels, torch.log(d * view.radius), d


def stage1_loss(model: HDMStage1, view, x0, labels, log_scale, cfg: HDMTrainConfig, g: torch.Generator,
                noise: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict]:  # fmt: skip
    """The stage-1 loss; ``noise``: (diffusion steps (B,), eps and segmentation noise (B, n, 3)), drawn
    from ``g`` when None (``g`` also draws the denoiser's point subsets)."""
    b, dev = x0.shape[0], x0.device
    if noise is None:
        noise = (torch.randint(0, SCHEDULE.num_steps, (b,), generator=g), torch.randn(x0.shape, generator=g),
                 torch.randn(x0.shape, generator=g))  # fmt: skip
    t, eps, seg_noise = (x.to(dev) for x in noise)
    pred, seg_logits, pred_scale = model(view, SCHEDULE.q_sample(x0, t, eps), t, x0 + 0.1 * seg_noise, generator=g)
    l_eps = (pred - eps).square().mean()
    l_seg = (torch.sigmoid(seg_logits) - labels).square().mean()
    l_scale = (pred_scale - log_scale).square().mean()
    loss = l_eps + cfg.seg_weight * l_seg + cfg.scale_weight * l_scale
    return loss, {"eps": l_eps.item(), "seg": l_seg.item(), "scale": l_scale.item()}


def stage2_batch(cache: HDMCache, idx: np.ndarray, n: int, rng: np.random.Generator, jitter: float,
                 mask_aug: float = 0.0):  # fmt: skip
    """(part views (human, object) in their own frames, shared union view, x0 per part); the part
    views' masks augmented at strength ``mask_aug`` (:func:`mask_augmenter`)."""
    shared = cache.view(idx, "union")
    h, o = cache.points(idx, n, rng)
    d = torch.cat([h, o], 1)[..., 2].mean(1)[:, None, None]
    views, xs = [], []
    for which, p in (("human", h / d), ("object", o / d)):
        v = cache.view(idx, which, mask_augmenter(rng, mask_aug))
        c, r = part_frame(p)
        c = c + jitter * r[:, None] * torch.as_tensor(rng.standard_normal((len(idx), 3)), dtype=torch.float32)
        r = r * torch.exp(jitter * torch.as_tensor(rng.standard_normal(len(idx)), dtype=torch.float32))
        v = replace(v, centre=c, radius=r)
        views.append(v)
        xs.append(v.from_camera(p))
    return tuple(views), shared, tuple(xs)


def stage2_loss(model: HDMStage2, views, shared, xs, g: torch.Generator,
                noise: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict]:  # fmt: skip
    """The stage-2 loss; ``noise``: (diffusion steps (B,), eps of the human and of the object), drawn
    from ``g`` when None (``g`` also draws the denoiser's point subsets)."""
    b, dev = xs[0].shape[0], xs[0].device
    if noise is None:
        noise = (torch.randint(0, SCHEDULE.num_steps, (b,), generator=g), *(torch.randn(x.shape, generator=g) for x in xs))
    t, *eps = (x.to(dev) for x in noise)
    xt = tuple(SCHEDULE.q_sample(x, t, e) for x, e in zip(xs, eps, strict=True))
    ph, po = model(xt, t, views, shared, generator=g)
    lh, lo = (ph - eps[0]).square().mean(), (po - eps[1]).square().mean()
    return lh + lo, {"eps_human": lh.item(), "eps_object": lo.item()}


def _fscores(ph: torch.Tensor, po: torch.Tensor, gh: torch.Tensor, go: torch.Tensor) -> dict:
    s = evaluate_sequence(Part(ph), Part(po), Part(gh), Part(go), protocol="normalized", thresholds=(0.01,),
                          num_samples=gh.shape[1]).mean  # fmt: skip
    return {part: round(s[part]["fscore@0.01"], 4) for part in ("human", "object", "combined")}


@torch.no_grad()
def validate_stage1(model: HDMStage1, cache: HDMCache, idx: np.ndarray, cfg: HDMTrainConfig, *, batch: int = 8,
                    device: str = "cpu") -> dict:  # fmt: skip
    g = torch.Generator().manual_seed(1234)
    rows, err = [], []
    for a in range(0, len(idx), batch):
        bi = idx[a : a + batch]
        view, _, _, log_scale, d = stage1_batch(cache, bi, cfg.points, np.random.default_rng(0))
        x, logits, pred_scale = sample_stage1(model, view.to(device), cfg.points, cfg.val_steps, generator=g)
        x, logits, pred_scale = x.cpu(), logits.cpu(), pred_scale.cpu()
        ph, po = split_parts(view.to_camera(x) * d[:, None, None], logits, cfg.points // 2, g)
        gh, go = cache.points(bi, None, None)
        rows.append((ph, po, gh, go))
        err.append((pred_scale - log_scale).abs())
    cat = [torch.cat([r[k] for r in rows]) for k in range(4)]
    out = _fscores(*cat)
    out["scale_error_pct"] = round(float((torch.cat(err).exp() - 1).abs().mean() * 100), 2)
    return out


@torch.no_grad()
def validate_stage2(model: HDMStage2, cache: HDMCache, idx: np.ndarray, cfg: HDMTrainConfig, *, batch: int = 8,
                    device: str = "cpu") -> dict:  # fmt: skip
    g = torch.Generator().manual_seed(1234)
    rows = []
    n = cfg.points // 2
    for a in range(0, len(idx), batch):
        bi = idx[a : a + batch]
        views, shared, xs = stage2_batch(cache, bi, n, np.random.default_rng(0), 0.0)
        parts = tuple(v.to_camera(x).to(device) for v, x in zip(views, xs, strict=True))
        ph, po = refine_stage2(model, tuple(v.to(device) for v in views), shared.to(device), parts,
                               steps=max(2, cfg.val_steps // 2), generator=g)  # fmt: skip
        ph, po = ph.cpu(), po.cpu()
        gh, go = cache.points(bi, None, None)
        d = torch.cat([gh, go], 1)[..., 2].mean(1)[:, None, None]
        rows.append((ph * d, po * d, gh, go))
    return _fscores(*[torch.cat([r[k] for r in rows]) for k in range(4)])


def net_config(cfg: HDMTrainConfig) -> HDMNetConfig:
    """The network layout (``train_points``: the cloud size of one z-buffer, both parts in stage 2)."""
    return HDMNetConfig(image_size=cfg.image_size, width=cfg.width, feat_dim=cfg.feat_dim, train_points=cfg.points,
                        image_encoder=cfg.image_encoder,
                        dinov2_path=str(Path(cfg.dinov2_path).resolve()) if cfg.dinov2_path else None)  # fmt: skip


def _cat_views(views: list[View]) -> View:
    return View(*(torch.cat([getattr(v, k) for v in views]) for k in ("image", "masks", "dist", "K", "centre", "radius")))


class HDMTask:
    """One HDM stage as a :class:`intertrack.models.training.TrainTask` (one sample: a frame)."""

    def __init__(self, cfg: HDMTrainConfig, batch: int = 8, *, progress: bool = True):
        self.cfg = cfg
        self.name = f"hdm_stage{cfg.stage}"
        self.val_batch = batch
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        data = datasets(cfg.data)
        self.train = HDMCache(build_cache(data, "train", out / f"train{cfg.image_size}.npz", image_size=cfg.image_size,
                                          frame_stride=cfg.frame_stride, progress=progress))  # fmt: skip
        self.val = HDMCache(build_cache(cfg.val_data or data[0], "val", out / f"val{cfg.image_size}.npz",
                                        image_size=cfg.image_size, frame_stride=4, progress=progress))  # fmt: skip
        self.val_idx = np.linspace(0, len(self.val) - 1, min(cfg.val_frames, len(self.val))).round().astype(int)
        self.net_cfg = net_config(cfg)

    def build_model(self):
        return (HDMStage1 if self.cfg.stage == 1 else HDMStage2)(self.net_cfg)

    def train_size(self) -> int:
        return len(self.train)

    def make_batch(self, indices: np.ndarray, seeds: np.ndarray):
        """Each frame's crops, points, augmentation and noise from its own seed, then stacked."""
        cfg, rows = self.cfg, []
        for i, seed in zip(indices, seeds, strict=True):
            rng, g = np.random.default_rng(int(seed)), torch.Generator().manual_seed(int(seed))
            t = torch.randint(0, SCHEDULE.num_steps, (1,), generator=g)
            if cfg.stage == 1:
                view, x0, labels, log_scale, _ = stage1_batch(self.train, np.array([i]), cfg.points, rng, cfg.mask_aug)
                rows.append((_jitter_colour(view, rng), x0, labels, log_scale, t, torch.randn(x0.shape, generator=g),
                             torch.randn(x0.shape, generator=g)))  # fmt: skip
            else:
                views, shared, xs = stage2_batch(self.train, np.array([i]), cfg.points // 2, rng, cfg.part_jitter, cfg.mask_aug)
                views = tuple(_jitter_colour(v, rng) for v in views)
                rows.append((*views, shared, *xs, t, *(torch.randn(x.shape, generator=g) for x in xs)))
        cols = list(zip(*rows, strict=True))
        return [_cat_views(list(c)) if isinstance(c[0], View) else torch.cat(c) for c in cols], int(seeds[0])

    def loss(self, model, batch, device: str):
        cols, seed = batch
        g = torch.Generator().manual_seed(seed)  # the denoiser's point subsets
        cols = [c.to(device) for c in cols]
        if self.cfg.stage == 1:
            view, x0, labels, log_scale, *noise = cols
            return stage1_loss(model, view, x0, labels, log_scale, self.cfg, g, tuple(noise))
        vh, vo, shared, xh, xo, *noise = cols
        return stage2_loss(model, (vh, vo), shared, (xh, xo), g, tuple(noise))

    def validate(self, model, device: str) -> dict:
        fn = validate_stage1 if self.cfg.stage == 1 else validate_stage2
        return fn(model, self.val, self.val_idx, self.cfg, batch=self.val_batch, device=device)

    def check_init(self, meta: dict) -> None:
        if meta.get("stage") != self.cfg.stage:
            raise UserError(f"--init-from: stage-{meta.get('stage')} weights, not stage {self.cfg.stage}")

    def metadata(self) -> dict:
        return {"model": "hdm", "net": self.net_cfg.to_dict(), "stage": self.cfg.stage,
                "train": {k: ",".join(map(str, v)) if isinstance(v, tuple) else str(v) for k, v in asdict(self.cfg).items()},
                "train_frames": len(self.train), "sequences": self.train.names}  # fmt: skip


def train_hdm(cfg: HDMTrainConfig, loop: LoopConfig = HDM_LOOP, *, progress: bool = True) -> Path:
    """Train one stage (run folder ``cfg.out/stage<k>``); returns the path of its EMA weights."""
    if loop.threads:
        torch.set_num_threads(loop.threads)
    with main_process_first(loop.device) as ctx:  # rank 0 builds the caches, the others then read them
        task = HDMTask(cfg, loop.batch, progress=progress and ctx.main)
    return run_training(task, loop, Path(cfg.out) / f"stage{cfg.stage}", progress=progress)
