"""Training TOPNet (``intertrack train topnet``): reproducible, resumable, with progress.

Data: windows of ``window`` (16, the paper's) consecutive frames of the train split of a
ProciGen-Video dataset, cached once (:func:`~intertrack.object.topnet_data.build_cache`).
Augmentation: crop box scale / shift jitter, colour jitter, mask erode / dilate, time reversal
with p = 0.5 (the release; velocities flip sign), camera roll about each crop's viewing ray (crop,
target and human features rotated together), a random rotation of the body about its pelvis
(tracking error: the target stays), small noise on the human features and the visibility
(test-time inputs are estimates), category dropout (the ``unknown`` entry), and a random offset of
the frame positions so that windows longer than 16 at test time see positions they were trained on.

Loss (the release's ``rot+acc-l1``): ``L1(pred6d, gt6d) + acc_weight * L1(acc(pred6d), acc(gt6d))``,
``acc(x)_t = x[t-1] - 2 x[t] + x[t+1]``, ``acc_weight`` = 0.2 (TOPNet-5obj). AdamW (lr 3e-4, weight
decay 1e-6, betas 0.95 / 0.999, the release's defaults), gradient-norm clipping, a short linear
warm-up and cosine decay to 5%. Every step's batch, augmentation and dropout come from generators
seeded by (seed, step), so a resumed run sees exactly the batches an uninterrupted one would.
Validation (every ``val_every`` steps, on the val split of ``--val-data``) runs the inference path
(:func:`~intertrack.object.rotation.predict_rotations`, windows of ``val_window``, averaged) and
logs the geodesic rotation error (degrees) and the paper's pose error (Chamfer, cm, between the
GT object's vertices under the predicted and the GT rotation).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.files import atomic_path, write_json_atomic
from intertrack.data.sequence import datasets
from intertrack.errors import UserError
from intertrack.models.topnet import TOPNet, TOPNetConfig, category_index, human_feature_dim
from intertrack.models.weights import resume_checkpoint, save_state
from intertrack.object.rotation import predict_rotations
from intertrack.object.topnet_data import (
    CropJitter,
    TopNetCache,
    build_cache,
    render_crops,
    roll_rotations,
    rotate_human_features,
    velocity_mask,
)
from intertrack.ops.knn import chamfer_distance
from intertrack.ops.rotations import (
    axis_angle_to_matrix,
    chordal_mean,
    geodesic_distance,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)

__all__ = ["TopNetTrainConfig", "body_rotations", "category_body_offsets", "category_mean_rotations", "evaluate_body_heading",
           "evaluate_constant", "evaluate_rotations", "evaluate_topnet", "topnet_loss", "train_topnet"]

log = logging.getLogger(__name__)

CACHE_CONTEXT = 1.25


@dataclass
class TopNetTrainConfig:
    """Settings of ``intertrack train topnet``."""

    data: tuple[Path, ...] = (Path("data/procigen-video"),)
    """ProciGen-Video dataset(s) (``intertrack synth``); their train splits (``<data>/train/*/sequence.json``)
    are trained on together (e.g. the first generator's look and today's)."""
    val_data: Path | None = None
    """dataset whose val split gives the held-out curve (default: none)."""
    out: Path = Path("runs/train/topnet")
    """run folder: cache/ (crops), checkpoint.pt (resume), log.jsonl, topnet.safetensors (fp16), config.json."""
    steps: int = 4000
    """optimisation steps (the cosine schedule spans them)."""
    batch_size: int = 8
    """windows per step."""
    window: int = 16
    """frames per training window (paper: 16)."""
    lr: float = 3e-4
    """AdamW learning rate (release: 3e-4)."""
    weight_decay: float = 1e-6
    """AdamW weight decay (release: 1e-6)."""
    betas: tuple[float, float] = (0.95, 0.999)
    """AdamW betas (release)."""
    grad_clip: float = 1.0
    """gradient-norm clipping."""
    warmup: int = 100
    """linear warm-up steps."""
    acc_weight: float = 0.2
    """weight of the 6D acceleration L1 (release, TOPNet-5obj: 0.2)."""
    use_human: bool = True
    """condition on the human features (--no-use-human: the w/o-human ablation)."""
    temporal: bool = True
    """attention across frames (--no-temporal: per-frame estimator)."""
    image_size: int = 64
    """crop side fed to the image encoder."""
    image_encoder: Literal["cnn", "dinov2"] = "cnn"
    """``cnn`` (from scratch) or ``dinov2`` (frozen, needs --dinov2-path and transformers)."""
    dinov2_path: Path | None = None
    """Hugging Face DINOv2 folder for --image-encoder dinov2 (never downloaded)."""
    reverse_prob: float = 0.5
    """probability of playing a training window backwards (release: 0.5)."""
    human_noise: float = 0.01
    """Gaussian noise on the human features (joints in m; velocities x 5, 6D x 2)."""
    visibility_noise: float = 0.05
    """Gaussian noise on the visibility (clipped to [0, 1])."""
    category_dropout: float = 0.1
    """share of windows trained with the ``unknown`` category."""
    roll_deg: float = 15.0
    """camera-roll augmentation: each window seen by a camera rotated by U(-roll, roll) degrees about
    each frame's crop ray (crop rotated in-plane; target, joints and global orientation rotated)."""
    body_error_deg: float = 5.0
    """tracking-error augmentation: the body (joints and global orientation, about the pelvis) of
    each window rotated by N(0, body_error_deg) degrees about a random axis, the object target not."""
    body_relative: bool = False
    """predict the rotation relative to the body's global orientation (needs --use-human)."""
    max_position: int = 64
    """training frame positions are offset at random so that they span 0 .. max_position - 1."""
    augment: bool = True
    """crop, colour and mask augmentation."""
    seed: int = 0
    """random seed (initialisation, data order, augmentation)."""
    val_every: int = 200
    """steps between validations and checkpoints."""
    val_window: int = 64
    """test-time window of the validation (paper: 64)."""
    minutes: float | None = None
    """stop (with checkpoint and weights) after this many minutes of this invocation; rerun to continue."""
    stop_step: int | None = None
    """stop (with checkpoint and weights) at this step without changing the schedule."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""


def _plain(cfg: TopNetTrainConfig) -> dict:
    def plain(v):
        return str(v) if isinstance(v, Path) else [plain(x) for x in v] if isinstance(v, (tuple, list)) else v

    return {k: plain(v) for k, v in dataclasses.asdict(cfg).items()}


def _lr(cfg: TopNetTrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = min((step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1), 1.0)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * p)))


def model_config(cfg: TopNetTrainConfig, human_dim: int) -> TOPNetConfig:
    return TOPNetConfig(image_encoder=cfg.image_encoder, image_size=cfg.image_size, human_dim=human_dim,
                        dinov2_path=str(cfg.dinov2_path) if cfg.dinov2_path else None,
                        use_human=cfg.use_human, temporal=cfg.temporal, body_relative=cfg.body_relative)  # fmt: skip


def acceleration_6d(x: torch.Tensor) -> torch.Tensor:
    return x[:, :-2] - 2 * x[:, 1:-1] + x[:, 2:]


def topnet_loss(pred6d: torch.Tensor, gt6d: torch.Tensor, acc_weight: float) -> tuple[torch.Tensor, dict]:
    """The release's ``rot+acc-l1`` on (B, W, 6) outputs (means over elements)."""
    rot = (pred6d - gt6d).abs().mean()
    acc = (acceleration_6d(pred6d) - acceleration_6d(gt6d)).abs().mean() if pred6d.shape[1] >= 3 else pred6d.sum() * 0
    return rot + acc_weight * acc, {"l1_6d": float(rot.detach()), "acc_l1": float(acc.detach())}


def sample_batch(cache: TopNetCache, starts: np.ndarray, cfg: TopNetTrainConfig, cat_index: list[int],
                 g: torch.Generator, vel_mask: torch.Tensor, unknown: int) -> dict:  # fmt: skip
    """One training batch (deterministic given the generator ``g``); ``unknown``: the category index of category dropout."""
    b, w = cfg.batch_size, cfg.window
    pick = torch.from_numpy(starts)[torch.randint(0, len(starts), (b,), generator=g)]
    idx = pick[:, None] + torch.arange(w)  # (B, W) global frames
    reverse = torch.rand(b, generator=g) < cfg.reverse_prob
    idx = torch.where(reverse[:, None], idx.flip(1), idx)
    human = cache.human[idx].clone()
    human[reverse] = torch.where(vel_mask, -human[reverse], human[reverse])
    if cfg.human_noise:
        scale = torch.ones(human.shape[-1])
        scale[vel_mask] = 5.0
        scale[6 * 25 :] = 2.0
        human = human + cfg.human_noise * scale * torch.randn(human.shape, generator=g)
    vis = cache.visibility[idx]
    if cfg.visibility_noise:
        vis = (vis + cfg.visibility_noise * torch.randn(vis.shape, generator=g)).clamp(0, 1)
    seq = torch.from_numpy(cache.frame_seq[pick.numpy()])
    cat = torch.tensor([cat_index[int(s)] for s in seq])
    drop = torch.rand(b, generator=g) < cfg.category_dropout
    cat = torch.where(drop, torch.full_like(cat, unknown), cat)
    roll = None
    target = cache.R[idx]
    if cfg.roll_deg:
        roll = math.radians(cfg.roll_deg) * (2 * torch.rand(b, 1, generator=g) - 1)
        R_aug = roll_rotations(cache.rays[idx], roll.expand(b, w))
        target = R_aug @ target
        human = rotate_human_features(human, R_aug)
        roll = roll.expand(b, w)
    if cfg.body_error_deg:
        axis = torch.randn(b, 3, generator=g)
        angle = math.radians(cfg.body_error_deg) * torch.randn(b, 1, generator=g)
        R_err = axis_angle_to_matrix(axis / axis.norm(dim=-1, keepdim=True) * angle)
        human = rotate_human_features(human, R_err[:, None].expand(b, w, 3, 3))
    images = render_crops(cache.rgb[idx], cache.mask[idx], cfg.image_size, cache.context,
                          jitter=CropJitter() if cfg.augment else None, generator=g, roll=roll)  # fmt: skip
    offset = torch.randint(0, max(cfg.max_position - w, 0) + 1, (b, 1), generator=g).float()
    positions = offset + torch.arange(w, dtype=torch.float32)
    return {"images": images, "human": human, "visibility": vis, "category": cat, "positions": positions,
            "target": matrix_to_rotation_6d(target)}  # fmt: skip


def category_mean_rotations(cache: TopNetCache) -> dict[str, torch.Tensor]:
    """Chordal mean of the GT rotations of each category: the best constant predictor of the
    training set, the baseline a useful model must beat."""
    out = {}
    for c in sorted(set(cache.categories)):
        frames = torch.from_numpy(np.isin(cache.frame_seq, [i for i, x in enumerate(cache.categories) if x == c]))
        out[c] = chordal_mean(cache.R[frames].double()).float()
    return out


def body_rotations(human: torch.Tensor, num_joints: int = 25) -> torch.Tensor:
    """The body's global orientation (camera space) from human features (T, D) -> (T, 3, 3)."""
    return rotation_6d_to_matrix(human[..., 6 * num_joints : 6 * num_joints + 6].float())


def category_body_offsets(cache: TopNetCache) -> dict[str, torch.Tensor]:
    """Chordal mean per category of ``R_body^T R_obj``: with it, ``R_body @ offset`` is the
    body-heading baseline (ProciGen-Video places objects relative to the body)."""
    rel = body_rotations(cache.human).transpose(1, 2) @ cache.R
    out = {}
    for c in sorted(set(cache.categories)):
        frames = torch.from_numpy(np.isin(cache.frame_seq, [i for i, x in enumerate(cache.categories) if x == c]))
        out[c] = chordal_mean(rel[frames].double()).float()
    return out


@torch.no_grad()
def evaluate_rotations(cache: TopNetCache, predict) -> dict:
    """Mean (over frames) rotation error of ``predict(i, inputs) -> (T, 3, 3)`` on every sequence of
    ``cache``, overall and per category: geodesic degrees, the paper's pose error (Chamfer, cm,
    between the GT object's vertices under the predicted and the GT rotation; blind to symmetries)
    and vertex-to-vertex cm."""
    per_cat: dict[str, list[np.ndarray]] = {}
    rows = []
    for i in range(len(cache)):
        R = predict(i, cache.sequence(i))
        a, b = int(cache.offsets[i]), int(cache.offsets[i + 1])
        R_gt = cache.R[a:b]
        pts = cache.object_points[i].float()[None] * cache.scale[a:b, None, None]
        vp, vg = pts @ R.transpose(1, 2), pts @ R_gt.transpose(1, 2)
        m = torch.stack([torch.rad2deg(geodesic_distance(R, R_gt)), 100 * chamfer_distance(vp, vg),
                         100 * (vp - vg).norm(dim=-1).mean(-1)], -1).numpy()  # fmt: skip
        rows.append(m)
        per_cat.setdefault(cache.categories[i], []).append(m)
    names = ("deg", "chamfer_cm", "v2v_cm")
    allm = np.concatenate(rows)
    res = {k: float(allm[:, j].mean()) for j, k in enumerate(names)}
    res["deg_median"] = float(np.median(allm[:, 0]))
    res["categories"] = {c: {k: float(np.concatenate(v)[:, j].mean()) for j, k in enumerate(names)} for c, v in sorted(per_cat.items())}
    return res


def evaluate_topnet(model: TOPNet, cache: TopNetCache, *, window: int = 64) -> dict:
    """:func:`evaluate_rotations` of the model, predicting every sequence as at test time."""
    return evaluate_rotations(cache, lambda i, inp: predict_rotations(model, inp, window=window))


def evaluate_constant(cache: TopNetCache, means: dict[str, torch.Tensor]) -> dict:
    """:func:`evaluate_rotations` of the per-category constant predictor (:func:`category_mean_rotations`)."""
    eye = torch.eye(3)
    return evaluate_rotations(cache, lambda i, inp: means.get(inp.category, eye).expand(len(inp), 3, 3))


def evaluate_body_heading(cache: TopNetCache, offsets: dict[str, torch.Tensor]) -> dict:
    """:func:`evaluate_rotations` of the body-heading baseline ``R_body @ offset[category]``
    (:func:`category_body_offsets`), which needs no image at all."""
    eye = torch.eye(3)
    return evaluate_rotations(cache, lambda i, inp: body_rotations(torch.as_tensor(inp.human)) @ offsets.get(inp.category, eye))


def train_topnet(cfg: TopNetTrainConfig, *, progress: bool = True) -> Path:
    """Train (or resume) and write ``cfg.out/topnet.safetensors``; returns its path."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.window < 1 or cfg.batch_size < 1 or cfg.steps < 1:
        raise ValueError("window, batch_size and steps must be positive")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", _plain(cfg))
    t_start = time.time()
    data = datasets(cfg.data)
    train_cache = TopNetCache(build_cache(data, "train", out / "cache" / "train.npz", image_size=cfg.image_size,
                                          context=CACHE_CONTEXT, progress=progress))  # fmt: skip
    val_cache = None
    if cfg.val_data is not None:
        val_cache = TopNetCache(build_cache(cfg.val_data, "val", out / "cache" / "val.npz", image_size=cfg.image_size,
                                            context=CACHE_CONTEXT, progress=progress))  # fmt: skip
    starts = train_cache.window_starts(cfg.window)
    if len(starts) == 0:
        raise UserError(f"{', '.join(map(str, data))}: no sequence has {cfg.window} frames (--window)")
    human_dim = train_cache.human.shape[-1]
    mcfg = model_config(cfg, human_dim)
    if human_dim != human_feature_dim(35) and mcfg.body_model == "anny":
        log.warning("human features have %d values; Anny's are %d", human_dim, human_feature_dim(35))
    cat_index = [category_index(mcfg, c) for c in train_cache.categories]
    vel_mask = velocity_mask(25, human_dim)
    means = category_mean_rotations(train_cache)
    offsets = category_body_offsets(train_cache)
    val_constant = evaluate_constant(val_cache, means) if val_cache is not None else {}
    val_body = evaluate_body_heading(val_cache, offsets) if val_cache is not None else {}

    torch.manual_seed(cfg.seed)
    model = TOPNet(mcfg)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=tuple(cfg.betas))
    ckpt = out / "checkpoint.pt"
    step = resume_checkpoint(ckpt, model, opt)
    log_path = out / "log.jsonl"
    if step:
        if log_path.exists():  # drop rows an interrupted run wrote after its last checkpoint
            rows = [r for r in log_path.read_text().splitlines() if r.strip() and json.loads(r).get("step", 0) <= step]
            with atomic_path(log_path) as tmp:
                tmp.write_text("".join(r + "\n" for r in rows))
    elif log_path.exists():
        log_path.unlink()
    logf = open(log_path, "a")
    if step == 0 and val_constant:
        logf.write(json.dumps({"step": 0, "val_constant": val_constant, "val_body_heading": val_body}) + "\n")
    end = min(cfg.steps, cfg.stop_step) if cfg.stop_step else cfg.steps
    bar = tqdm(total=cfg.steps, initial=step, desc="train topnet", disable=not progress, unit="step")
    t0 = time.time()

    def save_checkpoint() -> None:
        with atomic_path(ckpt) as tmp:
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step}, tmp)

    while step < end:
        model.train()
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        batch = sample_batch(train_cache, starts, cfg, cat_index, g, vel_mask, len(mcfg.categories))
        torch.manual_seed(cfg.seed * 7_919 + step)  # dropout
        lr = _lr(cfg, step)
        for group in opt.param_groups:
            group["lr"] = lr
        pred = model(batch["images"], batch["human"], batch["visibility"], batch["category"], batch["positions"])
        loss, parts = topnet_loss(pred, batch["target"], cfg.acc_weight)
        opt.zero_grad()
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        step += 1
        with torch.no_grad():
            deg = float(torch.rad2deg(geodesic_distance(rotation_6d_to_matrix(pred), rotation_6d_to_matrix(batch["target"]))).mean())
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss.detach()):.4f}", deg=f"{deg:.1f}")
        row = {"step": step, "loss": float(loss.detach()), **parts, "train_deg": deg, "grad_norm": float(gnorm), "lr": lr,
               "time_s": time.time() - t0}  # fmt: skip
        out_of_time = cfg.minutes is not None and time.time() - t0 > cfg.minutes * 60
        if step % cfg.val_every == 0 or step == end or out_of_time:
            if val_cache is not None:
                row["val"] = evaluate_topnet(model, val_cache, window=cfg.val_window)
                bar.write(f"step {step}: val {row['val']['deg']:.1f} deg, {row['val']['chamfer_cm']:.2f} cm")
            save_checkpoint()
        logf.write(json.dumps(row) + "\n")
        logf.flush()
        if out_of_time:
            log.info("stopping after %.1f minutes at step %d (rerun the command to continue)", cfg.minutes, step)
            break
    bar.close()
    logf.close()
    final_val = evaluate_topnet(model, val_cache, window=cfg.val_window) if val_cache is not None else {}
    meta = {"model": "topnet", "config": model.config.to_json(), "step": step, "complete": step >= cfg.steps,
            "train": _plain(cfg), "train_sequences": train_cache.names,
            "val_sequences": val_cache.names if val_cache is not None else [], "val": final_val,
            "val_constant": val_constant, "val_body_heading": val_body,
            "category_mean_rotation": {c: R.tolist() for c, R in means.items()},
            "category_body_offset": {c: R.tolist() for c, R in offsets.items()},
            "wall_s_this_run": time.time() - t_start}  # fmt: skip
    return save_state(out / "topnet.safetensors", model, meta)
