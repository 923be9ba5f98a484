"""One training loop for the project's networks, in one process or data-parallel over several.

A model plugs in as a :class:`TrainTask`: its network, its training-set size, how to make a batch
from frame indices (each sample's randomness from its own seed, so a batch is the same however it is
split), its loss, and its held-out validation. :func:`run_training` does the rest the same way for
every model: AdamW with a warm-up and a cosine schedule, gradient clipping, an EMA of the weights,
a checkpoint in the run folder that a rerun resumes from (model, EMA, optimiser, step), a held-out
curve in ``log.jsonl``, a progress bar, a wall-clock budget (``minutes``), the EMA weights as fp16
safetensors with the settings and the last validation in the header.

Data-parallel: started by ``torchrun --nproc_per_node N intertrack train ...`` (``WORLD_SIZE`` > 1
in the environment), the processes join a ``torch.distributed`` group (gloo on CPU, NCCL on CUDA),
draw the same global batch of ``batch`` frames, each computes its share (``batch / N``) and the
gradients are averaged (``DistributedDataParallel``), so N processes train the model one process
would with the same ``batch``. Rank 0 validates, saves and shows progress; the wall-clock stop is
rank 0's decision, shared with the others every step.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from intertrack.models.weights import save_state

__all__ = ["LoopConfig", "TrainTask", "distributed_context", "run_training"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    """Settings every training command shares."""

    steps: int = 4000
    """optimiser steps (the learning-rate schedule follows this number)."""
    batch: int = 16
    """frames per step, over all processes."""
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    """steps of linear warm-up; then cosine decay to 10% at ``steps``."""
    ema: float = 0.999
    clip: float = 10.0
    """gradient-norm clip."""
    minutes: float | None = None
    """stop after this many minutes of training (resume later with the same command)."""
    val_every: int = 500
    save_every: int = 100
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    """torch threads per process (None: torch's default)."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "val_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")


class TrainTask(Protocol):
    """What :func:`run_training` needs of a model."""

    name: str
    """the weights' file name (``<name>.safetensors``)."""

    def build_model(self) -> nn.Module: ...

    def train_size(self) -> int:
        """frames in the training set (batches are drawn from ``range(train_size())``)."""
        ...

    def make_batch(self, indices: np.ndarray, seeds: np.ndarray) -> Any:
        """the batch of these frames; ``seeds`` (one per frame) drive all of its randomness."""
        ...

    def loss(self, model: nn.Module, batch: Any, device: str) -> tuple[torch.Tensor, dict[str, float]]: ...

    def validate(self, model: nn.Module, device: str) -> dict[str, float]:
        """held-out scores of ``model`` (the EMA weights)."""
        ...

    def metadata(self) -> dict:
        """JSON-serialisable facts for the weights' header (network config, data)."""
        ...


@dataclass(frozen=True)
class DistributedContext:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def distributed_context(device: str) -> DistributedContext:
    """Join the process group ``torchrun`` describes in the environment (``WORLD_SIZE`` > 1), or run
    alone. gloo on CPU, NCCL on CUDA (each process on GPU ``LOCAL_RANK``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistributedContext()
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend)
    return DistributedContext(dist.get_rank(), dist.get_world_size())


def _lr(cfg: LoopConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t)))


def _settings(cfg: LoopConfig) -> dict:
    return {k: str(v) for k, v in asdict(cfg).items()}


def run_training(task: TrainTask, cfg: LoopConfig, out: str | os.PathLike, *, progress: bool = True,
                 on_step: Callable[[int, float], None] | None = None) -> Path:  # fmt: skip
    """Train ``task`` with ``cfg`` in the run folder ``out`` (checkpoint, ``log.jsonl``, the weights;
    a rerun resumes from its checkpoint); returns the path of the EMA weights (written by rank 0)."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {cfg.device}: no CUDA device here; use --device cpu")
    ctx = distributed_context(cfg.device)
    if cfg.batch % ctx.world:
        raise ValueError(f"batch {cfg.batch} must be divisible by the {ctx.world} processes")
    device = cfg.device
    if device.startswith("cuda") and ctx.world > 1:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    torch.manual_seed(cfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = task.build_model().to(device)
    ema = copy.deepcopy(model).eval()
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or "norm" in name else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=(0.9, 0.999))  # fmt: skip
    ckpt = out / "checkpoint.pt"
    step, minutes_before = 0, 0.0
    if ckpt.exists():
        saved = torch.load(ckpt, map_location="cpu", weights_only=False)
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema"])
        opt.load_state_dict(saved["optimizer"])
        step, minutes_before = int(saved["step"]), float(saved.get("minutes", 0.0))
        if ctx.main:
            log.info("resuming %s at step %d", ckpt, step)
    net = model
    if ctx.world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[int(device.split(":")[1])] if ":" in device else None)
    weights = out / f"{task.name}.safetensors"
    last_val: dict = {}
    n = task.train_size()
    if n < 1:
        raise ValueError("the training set is empty")

    def save_weights() -> None:
        save_state(weights, ema, {**task.metadata(), "step": step, "train": _settings(cfg), "val": last_val,
                                  "processes": ctx.world})  # fmt: skip

    def minutes() -> float:
        return round((time.time() - t_start) / 60 + minutes_before, 2)

    def save_checkpoint() -> None:
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "minutes": minutes()}, tmp)  # fmt: skip
        tmp.replace(ckpt)

    def validate() -> None:
        nonlocal last_val
        last_val = {"step": step, "minutes": minutes(), **task.validate(ema, device)}
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps({"val": last_val}) + "\n")
        save_weights()

    t_start = time.time()
    bar = tqdm(total=cfg.steps, initial=step, desc=f"train {task.name}", disable=not (progress and ctx.main), unit="step")
    share = cfg.batch // ctx.world
    stop = torch.zeros(1)
    while step < cfg.steps:
        if ctx.main and cfg.minutes is not None and time.time() - t_start > 60 * cfg.minutes:
            stop[0] = 1
        if ctx.world > 1:
            import torch.distributed as dist

            dist.broadcast(stop, 0)
        if stop[0] > 0:
            break
        rng = np.random.default_rng([cfg.seed, step])
        idx = rng.choice(n, cfg.batch, replace=n < cfg.batch)
        seeds = rng.integers(0, 2**31 - 1, cfg.batch)
        mine = slice(ctx.rank * share, (ctx.rank + 1) * share)
        batch = task.make_batch(idx[mine], seeds[mine])
        model.train()
        loss, parts = task.loss(net, batch, device)
        for grp in opt.param_groups:
            grp["lr"] = _lr(cfg, step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
        opt.step()
        with torch.no_grad():
            d = min(cfg.ema, (1 + step) / (10 + step))
            for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                pe.lerp_(pm, 1 - d)
            for be, bm in zip(ema.buffers(), model.buffers(), strict=True):
                be.copy_(bm)
        step += 1
        if on_step is not None:
            on_step(step, float(loss.item()))
        if ctx.main:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % 50 == 0:
                with open(out / "log.jsonl", "a") as f:
                    f.write(json.dumps({"step": step, "loss": loss.item(), **parts, "lr": _lr(cfg, step),
                                        "minutes": minutes()}) + "\n")  # fmt: skip
            if step % cfg.save_every == 0:
                save_checkpoint()
            if step % cfg.val_every == 0:
                validate()
    bar.close()
    if ctx.main:
        save_checkpoint()
        if last_val.get("step") != step:
            validate()
        log.info("%s: %d steps, val %s, weights %s", task.name, step, last_val, weights)
    if ctx.world > 1:
        import torch.distributed as dist

        dist.barrier()
    return weights
