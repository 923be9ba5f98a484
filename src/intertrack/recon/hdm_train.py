"""``intertrack train hdm``: train HDM's stage 1 or stage 2 on a ProciGen-Video dataset.

Resumable (``OUT/stage{1,2}/checkpoint.pt`` holds the model, EMA, optimiser, step and RNG state),
seeded, with a progress bar and a JSON-lines log (``log.jsonl``) of the training losses and the
held-out scores: stage 1 samples the validation frames with the EMA weights and reports F@1cm
(normalized protocol, GT depth) and the scale head's error; stage 2 denoises GT parts noised to step
499 (its job at test time, but from GT parts instead of stage-1 output). The EMA weights are written as
fp16 safetensors (``hdm_stage{1,2}.safetensors``) at every validation and at the end.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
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
from intertrack.models.weights import load_state, resume_checkpoint, save_state
from intertrack.recon.hdm_data import HDMCache, build_cache
from intertrack.recon.hdm_sample import (
    SCHEDULE,
    part_frame,
    refine_stage2,
    sample_stage1,
    split_parts,
)

__all__ = ["HDMTrainConfig", "train_hdm"]

log = logging.getLogger(__name__)


@dataclass
class HDMTrainConfig:
    """Training settings (defaults: the committed weights' recipe, except ``mask_aug``, added after
    them: they were trained with 0)."""

    data: tuple[Path, ...]
    """dataset(s) written by `intertrack synth` (their train splits are trained on together)."""
    val_data: Path | None = None
    """dataset whose val split gives the held-out curve (default: --data)."""
    out: Path = Path("runs/hdm")
    """folder for caches, checkpoints, logs and weights (resumes from OUT/stage<k>/checkpoint.pt)."""
    stage: Literal[1, 2] = 1
    """which stage to train (HDM trains them separately)."""
    steps: int = 6000
    """optimisation steps in total (a resumed run continues to this)."""
    minutes: float | None = None
    """stop after this many minutes of training (checkpoint and weights are written); None = run to --steps."""
    batch: int = 8
    """frames per step."""
    frame_stride: int = 1
    """every k-th frame of each training sequence goes into the cache (neighbouring frames are
    near-duplicates; 2 halves the cache of a many-view dataset)."""
    points: int = 2048
    """training points per frame: stage 1 the joint cloud (half human, half object); stage 2 per part, half of it."""
    lr: float = 6e-4
    """peak AdamW learning rate (HDM: 3e-4 at batch 64 for 500k steps; higher here for a short run);
    200 warm-up steps, cosine to 10% at --steps."""
    weight_decay: float = 1e-6
    ema: float = 0.999
    """EMA decay of the saved weights (updated every step)."""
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
    val_every: int = 500
    val_frames: int = 32
    val_steps: int = 20
    """DDIM steps when validating."""
    save_every: int = 200
    init_from: Path | None = None
    """start from these weights (e.g. the packaged hdm_stage<k>.safetensors) when OUT has no checkpoint:
    model and EMA from the file, the step count from its header, a fresh optimiser (with warm-up) -
    how a later session continues the committed weights without their optimiser state."""
    seed: int = 0
    device: str = "cpu"
    """torch device (cuda when available runs the same script on a GPU)."""
    threads: int | None = None
    """torch CPU threads (None: torch's default)."""


def _lr(cfg: HDMTrainConfig, step: int, warm_from: int = 0) -> float:
    """200 warm-up steps (again after --init-from), then cosine to 10% at --steps."""
    if step - warm_from < 200:
        scale = (step - warm_from + 1) / 200
        return scale * _lr(cfg, max(step, 200), 0) if step >= 200 else cfg.lr * scale
    f = min(1.0, (step - 200) / max(1, cfg.steps - 200))
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * f)))


def _to(view: View, device: str) -> View:
    return View(*(getattr(view, k).to(device) for k in ("image", "masks", "dist", "K", "centre", "radius")))


def _jitter_colour(view: View, rng: np.random.Generator) -> View:
    b = view.image.shape[0]
    gain = torch.as_tensor(rng.uniform(0.75, 1.25, (b, 3, 1, 1)), dtype=torch.float32)
    bias = torch.as_tensor(rng.uniform(-0.1, 0.1, (b, 1, 1, 1)), dtype=torch.float32)
    fg = (view.masks.amax(1, keepdim=True) > 0).float()
    img = (((view.image + 1) * gain - 1 + bias).clamp(-1, 1)) * fg
    return replace(view, image=img)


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


def stage1_loss(model: HDMStage1, view, x0, labels, log_scale, cfg: HDMTrainConfig, g: torch.Generator) -> tuple[torch.Tensor, dict]:
    b = x0.shape[0]
    fmap, glob = model.encode(view)
    t = torch.randint(0, SCHEDULE.num_steps, (b,), generator=g).to(x0.device)
    eps = torch.randn(x0.shape, generator=g).to(x0.device)
    pred = model.eps(SCHEDULE.q_sample(x0, t, eps), t, view, fmap, generator=g)
    l_eps = (pred - eps).square().mean()
    x_seg = x0 + 0.1 * torch.randn(x0.shape, generator=g).to(x0.device)
    l_seg = (torch.sigmoid(model.segment(x_seg, view, fmap)) - labels).square().mean()
    l_scale = (model.scale_head(glob)[:, 0] - log_scale).square().mean()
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


def stage2_loss(model: HDMStage2, views, shared, xs, g: torch.Generator) -> tuple[torch.Tensor, dict]:
    b, dev = xs[0].shape[0], xs[0].device
    fmaps = model.encode(views)
    t = torch.randint(0, SCHEDULE.num_steps, (b,), generator=g).to(dev)
    eps = [torch.randn(x.shape, generator=g).to(dev) for x in xs]
    xt = tuple(SCHEDULE.q_sample(x, t, e) for x, e in zip(xs, eps, strict=True))
    ph, po = model.eps(xt, t, views, fmaps, shared, generator=g)
    lh, lo = (ph - eps[0]).square().mean(), (po - eps[1]).square().mean()
    return lh + lo, {"eps_human": lh.item(), "eps_object": lo.item()}


def _fscores(ph: torch.Tensor, po: torch.Tensor, gh: torch.Tensor, go: torch.Tensor) -> dict:
    s = evaluate_sequence(Part(ph), Part(po), Part(gh), Part(go), protocol="normalized", thresholds=(0.01,),
                          num_samples=gh.shape[1]).mean  # fmt: skip
    return {part: round(s[part]["fscore@0.01"], 4) for part in ("human", "object", "combined")}


@torch.no_grad()
def validate_stage1(model: HDMStage1, cache: HDMCache, idx: np.ndarray, cfg: HDMTrainConfig) -> dict:
    g = torch.Generator().manual_seed(1234)
    rows, err = [], []
    for a in range(0, len(idx), cfg.batch):
        bi = idx[a : a + cfg.batch]
        view, _, _, log_scale, d = stage1_batch(cache, bi, cfg.points, np.random.default_rng(0))
        x, logits, pred_scale = sample_stage1(model, _to(view, cfg.device), cfg.points, cfg.val_steps, generator=g)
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
def validate_stage2(model: HDMStage2, cache: HDMCache, idx: np.ndarray, cfg: HDMTrainConfig) -> dict:
    g = torch.Generator().manual_seed(1234)
    rows = []
    n = cfg.points // 2
    for a in range(0, len(idx), cfg.batch):
        bi = idx[a : a + cfg.batch]
        views, shared, xs = stage2_batch(cache, bi, n, np.random.default_rng(0), 0.0)
        parts = tuple(v.to_camera(x).to(cfg.device) for v, x in zip(views, xs, strict=True))
        ph, po = refine_stage2(model, tuple(_to(v, cfg.device) for v in views), _to(shared, cfg.device), parts,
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


def train_hdm(cfg: HDMTrainConfig, *, progress: bool = True) -> Path:
    """Train one stage; returns the path of its EMA weights."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {cfg.device}: no CUDA device here; use --device cpu")
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    sdir = out / f"stage{cfg.stage}"
    sdir.mkdir(parents=True, exist_ok=True)
    data = datasets(cfg.data)
    train = HDMCache(build_cache(data, "train", out / f"train{cfg.image_size}.npz", image_size=cfg.image_size,
                                 frame_stride=cfg.frame_stride, progress=progress))  # fmt: skip
    val = HDMCache(build_cache(cfg.val_data or data[0], "val", out / f"val{cfg.image_size}.npz", image_size=cfg.image_size,
                               frame_stride=4, progress=progress))  # fmt: skip
    val_idx = np.linspace(0, len(val) - 1, min(cfg.val_frames, len(val))).round().astype(int)
    ncfg = net_config(cfg)
    model = (HDMStage1 if cfg.stage == 1 else HDMStage2)(ncfg).to(cfg.device)
    ema = copy.deepcopy(model).eval()
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or "norm" in name else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=(0.95, 0.999))  # fmt: skip
    ckpt = sdir / "checkpoint.pt"
    step = resume_checkpoint(ckpt, model, opt)
    warm_from = 0
    if not step and cfg.init_from is not None:
        state, meta = load_state(cfg.init_from)
        if meta.get("stage") != cfg.stage:
            raise UserError(f"--init-from {cfg.init_from}: stage-{meta.get('stage')} weights, not stage {cfg.stage}")
        model.load_state_dict(state)
        step = warm_from = int(meta.get("step", 0))
        log.info("starting from %s at step %d (fresh optimiser)", cfg.init_from, step)
    rng = np.random.default_rng([cfg.seed, step])
    g = torch.Generator().manual_seed(cfg.seed * 100003 + step)
    if ckpt.exists():
        saved = torch.load(ckpt, map_location="cpu", weights_only=False)
        ema.load_state_dict(saved["ema"])
        warm_from = int(saved.get("warm_from", 0))
    elif warm_from:
        ema.load_state_dict(model.state_dict())
    weights = sdir / f"hdm_stage{cfg.stage}.safetensors"
    last_val: dict = {}

    def save_weights() -> None:
        meta = {"net": ncfg.to_dict(), "stage": cfg.stage, "step": step, "train": {k: ",".join(map(str, v)) if isinstance(v, tuple) else str(v)
                                                                          for k, v in asdict(cfg).items()},
                "train_frames": len(train), "sequences": train.names, "val": last_val}  # fmt: skip
        save_state(weights, ema, meta)

    def save_checkpoint() -> None:
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "warm_from": warm_from}, tmp)  # fmt: skip
        tmp.replace(ckpt)

    def validate() -> None:
        nonlocal last_val
        fn = validate_stage1 if cfg.stage == 1 else validate_stage2
        last_val = {"step": step, **fn(ema, val, val_idx, cfg)}
        with open(sdir / "log.jsonl", "a") as f:
            f.write(json.dumps({"val": last_val}) + "\n")
        save_weights()

    t_start = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc=f"hdm stage {cfg.stage}", disable=not progress, unit="step")
    with open(sdir / "log.jsonl", "a") as logf:
        while step < cfg.steps:
            if cfg.minutes is not None and time.time() - t_start > 60 * cfg.minutes:
                break
            idx = rng.choice(len(train), cfg.batch, replace=False)
            model.train()
            dev = cfg.device
            if cfg.stage == 1:
                view, x0, labels, log_scale, _ = stage1_batch(train, idx, cfg.points, rng, cfg.mask_aug)
                loss, parts = stage1_loss(model, _to(_jitter_colour(view, rng), dev), x0.to(dev), labels.to(dev),
                                          log_scale.to(dev), cfg, g)  # fmt: skip
            else:
                views, shared, xs = stage2_batch(train, idx, cfg.points // 2, rng, cfg.part_jitter, cfg.mask_aug)
                views = tuple(_to(_jitter_colour(v, rng), dev) for v in views)
                loss, parts = stage2_loss(model, views, _to(shared, dev), tuple(x.to(dev) for x in xs), g)
            for grp in opt.param_groups:
                grp["lr"] = _lr(cfg, step, warm_from)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 50.0)
            opt.step()
            with torch.no_grad():
                d = min(cfg.ema, (1 + step) / (10 + step))
                for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                    pe.lerp_(pm, 1 - d)
                for be, bm in zip(ema.buffers(), model.buffers(), strict=True):
                    be.copy_(bm)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}", **({"val": last_val.get("combined")} if last_val else {}))
            if step % 50 == 0:
                logf.write(json.dumps({"step": step, "loss": loss.item(), **parts, "lr": _lr(cfg, step, warm_from)}) + "\n")
                logf.flush()
            if step % cfg.save_every == 0:
                save_checkpoint()
            if step % cfg.val_every == 0:
                validate()
    bar.close()
    save_checkpoint()
    validate()
    log.info("stage %d: %d steps, val %s, weights %s", cfg.stage, step, last_val, weights)
    return weights
