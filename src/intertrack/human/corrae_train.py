"""Training CorrAE (``intertrack train corrae``): reproducible, resumable, with progress.

Loss (paper Eq. 1): Chamfer(prediction, input points) + ``v2v_weight`` (100) x mean squared
vertex-to-vertex error, both in the normalised frame of the input cloud. Adam, lr 3e-4 (paper)
with cosine decay to 10%. The bank of bodies is drawn from ``seed`` and every step's batch from a
generator seeded by (seed, step), so a resumed run sees exactly the data an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from intertrack.data.files import atomic_path, write_json_atomic
from intertrack.human.corrae_data import BodyPointSampler, load_procigen_bodies
from intertrack.models.corrae import CorrAE, CorrAEConfig, normalize_points
from intertrack.models.weights import load_state, resume_checkpoint, save_state
from intertrack.ops.knn import chamfer_distance

__all__ = ["CorrAETrainConfig", "corrae_loss", "evaluate_corrae", "train_corrae"]

log = logging.getLogger(__name__)


@dataclass
class CorrAETrainConfig:
    """Settings of ``intertrack train corrae``."""

    out: Path = Path("runs/train/corrae")
    """run folder: checkpoint.pt (resume), log.jsonl, corrae.safetensors (fp16), config.json."""
    steps: int = 4000
    """optimisation steps."""
    batch_size: int = 32
    """bodies per step."""
    num_points: int = 1024
    """input points per body (HDM's 8,192 are subsampled to this at test time)."""
    lr: float = 3e-4
    """Adam learning rate (paper: 3e-4), cosine-decayed to 10%."""
    v2v_weight: float = 100.0
    """weight of the vertex-to-vertex term (paper: 100)."""
    seed: int = 0
    """random seed (data and initialisation)."""
    procigen: Path | None = None
    """optional ProciGen-Video dataset whose train-split GT bodies are mixed in."""
    procigen_fraction: float = 0.3
    """share of each batch taken from --procigen bodies."""
    bank_size: int = 16384
    """bodies drawn once (seed) and re-used with fresh rotations, subsets and corruption."""
    val_bodies: int = 256
    """held-out random bodies (seed + 1,000,003) for validation."""
    checkpoint_every: int = 200
    """steps between checkpoints (and validations)."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""
    device: str = "cpu"
    """torch device of the model and each batch (``cuda``: the same script on a GPU; the bodies and
    every batch are still drawn on the CPU from the same seeds, so a run sees the same data there)."""
    init_from: Path | None = None
    """start from these weights (e.g. the packaged corrae_anny.safetensors) when OUT has no
    checkpoint: a fine-tune with this run's own schedule (step 0, warm restart of the cosine) and a
    fresh optimiser; how a later session continues the committed weights without their optimiser."""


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


def _plain(cfg: CorrAETrainConfig) -> dict:
    return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cfg).items()}


def _lr(cfg: CorrAETrainConfig, step: int) -> float:
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(step / max(cfg.steps, 1), 1.0))))


def train_corrae(cfg: CorrAETrainConfig, *, progress: bool = True) -> Path:
    """Train (or resume) and write ``cfg.out/corrae.safetensors``; returns its path."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {cfg.device}: no CUDA device here; use --device cpu")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", _plain(cfg))
    procigen = load_procigen_bodies(cfg.procigen) if cfg.procigen else None
    sampler = BodyPointSampler(num_points=cfg.num_points, procigen=procigen, procigen_fraction=cfg.procigen_fraction)
    val_pts = val_tgt = None
    if cfg.val_bodies:  # random bodies only, never ProciGen ones
        sampler_val = BodyPointSampler(num_points=cfg.num_points)
        val_pts, val_tgt = sampler_val.sample(cfg.val_bodies, torch.Generator().manual_seed(cfg.seed + 1_000_003))
    bank_pts, bank_tgt = sampler.bank(cfg.bank_size, torch.Generator().manual_seed(cfg.seed), progress=progress)

    torch.manual_seed(cfg.seed)
    model = CorrAE(CorrAEConfig(num_vertices=sampler.tracking.num_vertices)).to(cfg.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt = out / "checkpoint.pt"
    step = resume_checkpoint(ckpt, model, opt)
    if not step and cfg.init_from is not None:
        state, meta = load_state(cfg.init_from)
        if meta.get("model") != "corrae" or meta.get("config") != json.loads(json.dumps(model.config.to_json())):
            raise ValueError(f"--init-from {cfg.init_from}: not CorrAE weights of this architecture "
                             f"(header model {meta.get('model')!r})")  # fmt: skip
        model.load_state_dict(state)
        log.info("starting from %s (fresh optimiser, step 0 of this run's schedule)", cfg.init_from)
    logf = open(out / "log.jsonl", "a")
    bar = tqdm(total=cfg.steps, initial=step, desc="train corrae", disable=not progress, unit="step")
    t0 = time.time()
    while step < cfg.steps:
        model.train()
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        pts, tgt = (x.to(cfg.device) for x in sampler.from_bank(bank_pts, bank_tgt, cfg.batch_size, g))
        pts_n, c, s = normalize_points(pts)
        tgt_n = (tgt - c) / s
        for group in opt.param_groups:
            group["lr"] = _lr(cfg, step)
        loss, parts = corrae_loss(model.forward_normalized(pts_n), pts_n, tgt_n, cfg.v2v_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        loss = loss.detach()
        bar.set_postfix(loss=f"{float(loss):.4f}", v2v_cm=f"{math.sqrt(parts['v2v_sq']) * 100 * float(s.mean()):.1f}")
        row = {"step": step, "loss": float(loss), **parts, "lr": _lr(cfg, step - 1), "time_s": time.time() - t0}
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            if val_pts is not None:
                row["val"] = evaluate_corrae(model, val_pts, val_tgt)
                bar.write(f"step {step}: val {row['val']}")
            with atomic_path(ckpt) as tmp:
                torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step}, tmp)
        logf.write(json.dumps(row) + "\n")
        logf.flush()
    bar.close()
    logf.close()
    final_val = evaluate_corrae(model, val_pts, val_tgt) if val_pts is not None else {}
    meta = {"model": "corrae", "config": model.config.to_json(), "body_model": "anny", "topology": "tracking",
            "train": _plain(cfg),
            "val_random_bodies": final_val}  # fmt: skip
    return save_state(out / "corrae.safetensors", model, meta)
