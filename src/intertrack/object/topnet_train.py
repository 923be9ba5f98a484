"""Training TOPNet (``intertrack train topnet``) with the shared loop
(:mod:`intertrack.models.training`: resumable, seeded, held-out curve, data-parallel with ``torchrun``).

Data: windows of ``window`` (16, the paper's) consecutive frames of the train split of a
ProciGen-Video dataset, cached once (:func:`~intertrack.object.topnet_data.build_cache`).
Augmentation: crop box scale / shift jitter, colour jitter, mask erode / dilate, time reversal
with p = 0.5 (the release; velocities flip sign), camera roll about each crop's viewing ray (crop,
target and human features rotated together), a random rotation of the body about its pelvis
(tracking error: the target stays), small noise on the human features and the visibility
(test-time inputs are estimates), category dropout (the ``unknown`` entry), and a random offset of
the frame positions so that windows longer than 16 at test time see positions they were trained on.

Loss (the release's ``rot+acc-l1``): ``L1(pred6d, gt6d) + acc_weight * L1(acc(pred6d), acc(gt6d))``,
``acc(x)_t = x[t-1] - 2 x[t] + x[t+1]``, ``acc_weight`` = 0.2 (TOPNet-5obj). The loop's settings for
TOPNet (:data:`TOPNET_LOOP`): AdamW (lr 3e-4, weight decay 1e-6 on every parameter, betas
0.95 / 0.999, the release's defaults), gradient-norm clipping at 1, 100 warm-up steps and cosine
decay to 5%, no EMA. The loop picks each step's windows; each window's augmentation comes from its
own seed (so a batch is the same however it is split) and the dropout from the first seed of the
process's share, so a resumed run sees exactly the batches an uninterrupted one would (a
data-parallel run differs from one process by its dropout masks only).
Validation (every ``val_every`` steps, on the val split of ``--val-data``) runs the inference path
(:func:`~intertrack.object.rotation.predict_rotations`, windows of ``val_window``, averaged) and
logs the geodesic rotation error (degrees) and the paper's pose error (Chamfer, cm, between the
GT object's vertices under the predicted and the GT rotation).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.files import write_json_atomic
from intertrack.data.sequence import datasets
from intertrack.errors import UserError
from intertrack.models.topnet import TOPNet, TOPNetConfig, category_index, human_feature_dim
from intertrack.models.training import LoopConfig, main_process_first, run_training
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

__all__ = ["TOPNET_LOOP", "TopNetTask", "TopNetTrainConfig", "body_rotations", "category_body_offsets", "category_mean_rotations", "evaluate_body_heading",
           "evaluate_constant", "evaluate_rotations", "evaluate_topnet", "sample_batch", "sample_windows", "topnet_loss",
           "train_topnet"]

log = logging.getLogger(__name__)

CACHE_CONTEXT = 1.25

TOPNET_LOOP = LoopConfig(steps=4000, batch=8, lr=3e-4, weight_decay=1e-6, decay_norms=True, betas=(0.95, 0.999),
                         warmup=100, min_lr=0.05, ema=0.0, clip=1.0, val_every=200, save_every=200)  # fmt: skip
"""TOPNet's loop settings (the release's and the packaged weights' recipe): ``intertrack train topnet``'s defaults."""


@dataclass
class TopNetTrainConfig:
    """TOPNet's own settings of ``intertrack train topnet`` (the loop's are :class:`LoopConfig`)."""

    data: tuple[Path, ...] = (Path("data/procigen-video"),)
    """ProciGen-Video dataset(s) (``intertrack synth``); their train splits (``<data>/train/*/sequence.json``)
    are trained on together (e.g. the first generator's look and today's)."""
    val_data: Path | None = None
    """dataset whose val split gives the held-out curve (default: none)."""
    out: Path = Path("runs/train/topnet")
    """run folder: cache/ (crops), checkpoint.pt (resume), log.jsonl, topnet.safetensors (fp16), config.json."""
    window: int = 16
    """frames per training window (paper: 16)."""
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
    val_window: int = 64
    """test-time window of the validation (paper: 64)."""


def _plain(cfg) -> dict:
    def plain(v):
        return str(v) if isinstance(v, Path) else [plain(x) for x in v] if isinstance(v, (tuple, list)) else v

    return {k: plain(v) for k, v in dataclasses.asdict(cfg).items()}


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


def sample_windows(cache: TopNetCache, starts: np.ndarray, cfg: TopNetTrainConfig, cat_index: list[int], seeds: np.ndarray,
                   vel_mask: torch.Tensor, unknown: int) -> dict:  # fmt: skip
    """The training windows starting at frames ``starts``, each augmented from its own seed (so a
    batch is the same however it is split): :func:`sample_batch` of one window per seed, stacked."""
    one = [sample_batch(cache, starts[i : i + 1], cfg, cat_index, torch.Generator().manual_seed(int(seed)), vel_mask,
                        unknown, batch=1) for i, seed in enumerate(seeds)]  # fmt: skip
    return {k: torch.cat([x[k] for x in one]) for k in one[0]}


def sample_batch(cache: TopNetCache, starts: np.ndarray, cfg: TopNetTrainConfig, cat_index: list[int],
                 g: torch.Generator, vel_mask: torch.Tensor, unknown: int, batch: int = 1) -> dict:  # fmt: skip
    """``batch`` training windows drawn from ``starts`` (deterministic given the generator ``g``);
    ``unknown``: the category index of category dropout."""
    b, w = batch, cfg.window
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


class TopNetTask:
    """TOPNet as a :class:`intertrack.models.training.TrainTask` (one sample: a window of frames)."""

    name = "topnet"

    def __init__(self, cfg: TopNetTrainConfig, *, progress: bool = True):
        if cfg.window < 1:
            raise ValueError("window must be positive")
        self.cfg = cfg
        out = Path(cfg.out)
        data = datasets(cfg.data)
        self.train = TopNetCache(build_cache(data, "train", out / "cache" / "train.npz", image_size=cfg.image_size,
                                             context=CACHE_CONTEXT, progress=progress))  # fmt: skip
        self.val = None
        if cfg.val_data is not None:
            self.val = TopNetCache(build_cache(cfg.val_data, "val", out / "cache" / "val.npz", image_size=cfg.image_size,
                                               context=CACHE_CONTEXT, progress=progress))  # fmt: skip
        self.starts = self.train.window_starts(cfg.window)
        if len(self.starts) == 0:
            raise UserError(f"{', '.join(map(str, data))}: no sequence has {cfg.window} frames (--window)")
        human_dim = self.train.human.shape[-1]
        self.net_cfg = model_config(cfg, human_dim)
        if human_dim != human_feature_dim(35) and self.net_cfg.body_model == "anny":
            log.warning("human features have %d values; Anny's are %d", human_dim, human_feature_dim(35))
        self.cat_index = [category_index(self.net_cfg, c) for c in self.train.categories]
        self.vel_mask = velocity_mask(25, human_dim)
        self.means = category_mean_rotations(self.train)
        self.offsets = category_body_offsets(self.train)
        self.val_constant = evaluate_constant(self.val, self.means) if self.val is not None else {}
        self.val_body = evaluate_body_heading(self.val, self.offsets) if self.val is not None else {}

    def build_model(self) -> TOPNet:
        return TOPNet(self.net_cfg)

    def train_size(self) -> int:
        return len(self.starts)

    def make_batch(self, indices: np.ndarray, seeds: np.ndarray) -> dict:
        batch = sample_windows(self.train, self.starts[indices], self.cfg, self.cat_index, seeds, self.vel_mask,
                               len(self.net_cfg.categories))  # fmt: skip
        batch["dropout_seed"] = int(seeds[0])
        return batch

    def loss(self, model, batch: dict, device: str):
        torch.manual_seed(batch["dropout_seed"])
        x = {k: v.to(device) for k, v in batch.items() if k != "dropout_seed"}
        pred = model(x["images"], x["human"], x["visibility"], x["category"], x["positions"])
        loss, parts = topnet_loss(pred, x["target"], self.cfg.acc_weight)
        with torch.no_grad():
            parts["train_deg"] = float(torch.rad2deg(geodesic_distance(rotation_6d_to_matrix(pred),
                                                                       rotation_6d_to_matrix(x["target"]))).mean())  # fmt: skip
        return loss, parts

    def validate(self, model, device: str) -> dict:
        if self.val is None:
            return {}
        if device != "cpu":  # the inference path runs on the CPU
            model = copy.deepcopy(model).cpu()
        return evaluate_topnet(model, self.val, window=self.cfg.val_window)

    def check_init(self, meta: dict) -> None:
        if meta.get("model") != "topnet" or meta.get("config") != json.loads(json.dumps(self.net_cfg.to_json())):
            raise ValueError(f"--init-from: not TOPNet weights of this configuration (header model {meta.get('model')!r})")

    def metadata(self) -> dict:
        return {"model": "topnet", "config": self.net_cfg.to_json(), "train": _plain(self.cfg),
                "train_sequences": self.train.names, "val_sequences": self.val.names if self.val is not None else [],
                "val_constant": self.val_constant, "val_body_heading": self.val_body,
                "category_mean_rotation": {c: R.tolist() for c, R in self.means.items()},
                "category_body_offset": {c: R.tolist() for c, R in self.offsets.items()}}  # fmt: skip


def train_topnet(cfg: TopNetTrainConfig, loop: LoopConfig = TOPNET_LOOP, *, progress: bool = True) -> Path:
    """Train (or resume) and write ``cfg.out/topnet.safetensors``; returns its path."""
    if loop.threads:
        torch.set_num_threads(loop.threads)
    out = Path(cfg.out)
    with main_process_first(loop.device) as ctx:  # rank 0 builds the caches, the others then read them
        if ctx.main:
            out.mkdir(parents=True, exist_ok=True)
        task = TopNetTask(cfg, progress=progress and ctx.main)
    if ctx.main:
        write_json_atomic(out / "config.json", {**_plain(cfg), **_plain(loop)})
        if not (out / "checkpoint.pt").exists():  # a new run: a new log, the baselines a model must beat first
            with open(out / "log.jsonl", "w") as f:
                if task.val_constant:
                    f.write(json.dumps({"step": 0, "val_constant": task.val_constant, "val_body_heading": task.val_body}) + "\n")
    return run_training(task, loop, out, progress=progress)
