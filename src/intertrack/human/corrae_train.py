"""Training CorrAE (``intertrack train corrae``) with the shared loop
(:mod:`intertrack.models.training`: resumable, seeded, held-out curve, data-parallel with ``torchrun``).

Loss (paper Eq. 1): Chamfer(prediction, input points) + ``v2v_weight`` (100) x mean squared
vertex-to-vertex error, both in the normalised frame of the input cloud. The loop's settings for
CorrAE (:data:`CORRAE_LOOP`): Adam (AdamW without weight decay), lr 3e-4 (paper), no warm-up,
cosine decay to 10%, no gradient clipping, no EMA (the weights as trained are saved). The bank of
bodies is drawn once from the loop's seed; every sample of a step is a bank entry picked by the
loop, with its view, point subset and corruption drawn from the sample's own seed, so a resumed or
data-parallel run sees exactly the data an uninterrupted one-process run would.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from intertrack.data.files import write_json_atomic
from intertrack.human.corrae_data import BodyPointSampler, load_procigen_bodies
from intertrack.models.corrae import CorrAE, CorrAEConfig, normalize_points
from intertrack.models.training import LoopConfig, main_process_first, run_training
from intertrack.ops.knn import chamfer_distance

__all__ = ["CORRAE_LOOP", "CorrAETask", "CorrAETrainConfig", "corrae_loss", "evaluate_corrae", "train_corrae"]

log = logging.getLogger(__name__)

CORRAE_LOOP = LoopConfig(steps=4000, batch=32, lr=3e-4, weight_decay=0.0, warmup=0, min_lr=0.1, ema=0.0, clip=None,
                         val_every=200, save_every=200, init_continue=False)  # fmt: skip
"""CorrAE's loop settings (the packaged weights' recipe): ``intertrack train corrae``'s defaults."""

VAL_SEED_OFFSET = 1_000_003
"""the held-out bodies are drawn from the loop's seed + this."""


@dataclass
class CorrAETrainConfig:
    """CorrAE's own settings of ``intertrack train corrae`` (the loop's are :class:`LoopConfig`)."""

    out: Path = Path("runs/train/corrae")
    """run folder: checkpoint.pt (resume), log.jsonl, corrae.safetensors (fp16), config.json."""
    num_points: int = 1024
    """input points per body (HDM's 8,192 are subsampled to this at test time)."""
    v2v_weight: float = 100.0
    """weight of the vertex-to-vertex term (paper: 100)."""
    procigen: Path | None = None
    """optional ProciGen-Video dataset whose train-split GT bodies are mixed in."""
    procigen_fraction: float = 0.3
    """share of the bank's bodies taken from --procigen bodies."""
    bank_size: int = 16384
    """bodies drawn once (seed) and re-used with fresh rotations, subsets and corruption."""
    val_bodies: int = 256
    """held-out random bodies (seed + 1,000,003) for validation."""


def corrae_loss(pred_n: torch.Tensor, points_n: torch.Tensor, target_n: torch.Tensor, v2v_weight: float) -> tuple[torch.Tensor, dict]:
    cd = chamfer_distance(pred_n, points_n).mean()
    v2v = ((pred_n - target_n) ** 2).sum(-1).mean()
    return cd + v2v_weight * v2v, {"chamfer": float(cd.detach()), "v2v_sq": float(v2v.detach())}


@torch.no_grad()
def evaluate_corrae(model: CorrAE, points: torch.Tensor, target: torch.Tensor, batch: int = 64) -> dict[str, float]:
    """Mean / 95th-percentile per-vertex error (cm, in the units of ``target``) and Chamfer to the
    input (cm); the batches go to the model's device."""
    model.eval()
    dev = next(model.parameters()).device
    errs, cds = [], []
    for i in range(0, points.shape[0], batch):
        pts, tgt = points[i : i + batch].to(dev), target[i : i + batch].to(dev)
        pred = model(pts)
        errs.append((pred - tgt).norm(dim=-1).mean(-1).cpu())
        cds.append(chamfer_distance(pred, pts).cpu())
    e = torch.cat(errs) * 100
    return {"v2v_cm": float(e.mean()), "v2v_cm_p95": float(e.quantile(0.95)), "chamfer_cm": float(torch.cat(cds).mean() * 100)}


def _plain(cfg) -> dict:
    return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cfg).items()}


class CorrAETask:
    """CorrAE as a :class:`intertrack.models.training.TrainTask`."""

    name = "corrae"

    def __init__(self, cfg: CorrAETrainConfig, seed: int = 0, *, progress: bool = True):
        self.cfg = cfg
        procigen = load_procigen_bodies(cfg.procigen) if cfg.procigen else None
        self.sampler = BodyPointSampler(num_points=cfg.num_points, procigen=procigen, procigen_fraction=cfg.procigen_fraction)
        self.val_pts = self.val_tgt = None
        if cfg.val_bodies:  # random bodies only, never ProciGen ones
            sampler_val = BodyPointSampler(num_points=cfg.num_points)
            self.val_pts, self.val_tgt = sampler_val.sample(cfg.val_bodies, torch.Generator().manual_seed(seed + VAL_SEED_OFFSET))
        self.bank_pts, self.bank_tgt = self.sampler.bank(cfg.bank_size, torch.Generator().manual_seed(seed), progress=progress)
        self.net_cfg = CorrAEConfig(num_vertices=self.sampler.tracking.num_vertices)
        self.last_val: dict = {}

    def build_model(self) -> CorrAE:
        return CorrAE(self.net_cfg)

    def train_size(self) -> int:
        return self.bank_pts.shape[0]

    def make_batch(self, indices: np.ndarray, seeds: np.ndarray):
        return self.sampler.from_bank_seeded(self.bank_pts, self.bank_tgt, indices, seeds)

    def loss(self, model, batch, device: str):
        pts, tgt = (x.to(device) for x in batch)
        pts_n, c, s = normalize_points(pts)
        # through the model's forward (so data-parallel averages the gradients), back to the normalised frame
        pred_n = (model(pts) - c) / s
        return corrae_loss(pred_n, pts_n, (tgt - c) / s, self.cfg.v2v_weight)

    def validate(self, model, device: str) -> dict[str, float]:
        self.last_val = evaluate_corrae(model, self.val_pts, self.val_tgt) if self.val_pts is not None else {}
        return self.last_val

    def check_init(self, meta: dict) -> None:
        if meta.get("model") != "corrae" or meta.get("config") != json.loads(json.dumps(self.net_cfg.to_json())):
            raise ValueError(f"--init-from: not CorrAE weights of this architecture (header model {meta.get('model')!r})")

    def metadata(self) -> dict:
        return {"model": "corrae", "config": self.net_cfg.to_json(), "body_model": "anny", "topology": "tracking",
                "train": _plain(self.cfg), "val_random_bodies": self.last_val}  # fmt: skip


def train_corrae(cfg: CorrAETrainConfig, loop: LoopConfig = CORRAE_LOOP, *, progress: bool = True) -> Path:
    """Train (or resume) and write ``cfg.out/corrae.safetensors``; returns its path."""
    if loop.threads:
        torch.set_num_threads(loop.threads)
    with main_process_first(loop.device) as ctx:
        task = CorrAETask(cfg, loop.seed, progress=progress and ctx.main)
    if ctx.main:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(cfg.out) / "config.json", {**_plain(cfg), **_plain(loop)})
    return run_training(task, loop, cfg.out, progress=progress)
