"""One training loop for the project's networks, in one process or data-parallel over several.

A model plugs in as a :class:`TrainTask`: its network, its training-set size, how to make a batch
from frame indices (each sample's randomness from its own seed, so a batch is the same however it is
split), its loss, and its held-out validation. :func:`run_training` does the rest the same way for
every model: AdamW with a warm-up and a cosine schedule, gradient clipping, an EMA of the weights,
a checkpoint in the run folder that a rerun resumes from (model, EMA, optimiser, step), a start from
a weights file (``init_from``), a held-out curve in ``log.jsonl``, a progress bar, a wall-clock
budget (``minutes``), the EMA weights as fp16 safetensors with the settings and the last validation
in the header. The hyper-parameters a model sets differently (betas, clipping, EMA, the cosine's
floor, ...) are fields of :class:`LoopConfig` whose per-model defaults its command sets.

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
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Protocol

import numpy as np
import torch
import tyro
from torch import nn

from intertrack.models.weights import load_state, save_state

__all__ = ["LoopConfig", "TrainTask", "distributed_context", "learning_rate", "main_process_first", "run_training"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    """Settings every training command shares."""

    steps: int = 4000
    """optimiser steps (the learning-rate schedule follows this number; 0: only write the weights,
    e.g. those of --init-from, with their validation)."""
    batch: Annotated[int, tyro.conf.arg(aliases=("--batch-size",))] = 16
    """samples per step, over all processes."""
    lr: float = 1e-3
    """peak AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay (of the weight matrices; also of biases and norms with --decay-norms)."""
    decay_norms: bool = False
    """apply the weight decay to biases and normalisation weights too."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    warmup: int = 200
    """steps of linear warm-up (again after --init-from); then cosine decay to --min-lr at ``steps``."""
    min_lr: float = 0.1
    """the cosine's floor, a fraction of --lr."""
    ema: float = 0.999
    """EMA decay of the saved weights (0: no EMA, the weights as trained)."""
    clip: Annotated[float | None, tyro.conf.arg(aliases=("--grad-clip",))] = 10.0
    """gradient-norm clip (None: no clipping)."""
    minutes: float | None = None
    """stop after this many minutes of training (resume later with the same command)."""
    stop_step: int | None = None
    """stop (with checkpoint and weights) at this step without changing the schedule."""
    val_every: int = 500
    """steps between held-out validations (and weights written)."""
    save_every: int = 100
    """steps between checkpoints."""
    init_from: Path | None = None
    """start from these weights when the run folder has no checkpoint: model and EMA from the file,
    a fresh optimiser (with a new warm-up); a checkpoint in the run folder wins over it."""
    init_continue: bool = True
    """with --init-from: continue the step count of the file's header (--no-init-continue: step 0 of
    this run's schedule)."""
    seed: int = 0
    """random seed (initialisation, batches, augmentation)."""
    device: str = "cpu"
    """torch device (cuda: the same run on a GPU; each process of torchrun on its own)."""
    threads: int | None = None
    """torch threads per process (None: torch's default)."""

    def __post_init__(self) -> None:
        for name in ("batch", "val_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")
        if not 0 <= self.ema < 1:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if self.warmup < 0 or not 0 <= self.min_lr <= 1:
            raise ValueError(f"warmup must be >= 0 and min_lr in [0, 1], got {self.warmup}, {self.min_lr}")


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
        """JSON-serialisable facts for the weights' header (network config, data); a ``train`` entry
        is merged with the loop's settings into the header's ``train``."""
        ...

    # Optional: ``check_init(self, meta: dict) -> None`` raises when the header ``meta`` of the
    # ``init_from`` file is not weights of this model (checked before they are loaded).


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


@contextmanager
def main_process_first(device: str):
    """Rank 0 runs the block (e.g. building a data cache) before the other processes do (they then
    read what it wrote); alone, just the block. Yields the :class:`DistributedContext`."""
    ctx = distributed_context(device)
    if ctx.world > 1 and not ctx.main:
        torch.distributed.barrier()
    yield ctx
    if ctx.world > 1 and ctx.main:
        torch.distributed.barrier()


def learning_rate(cfg: LoopConfig, step: int, warm_from: int = 0) -> float:
    """The learning rate of ``step``: cosine from ``lr`` after the warm-up to ``min_lr * lr`` at
    ``steps``, scaled by a linear warm-up over the ``warmup`` steps after ``warm_from`` (0, or the
    step a run started from ``init_from`` weights)."""
    t = min(1.0, max(0.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)))
    lr = cfg.lr * (cfg.min_lr + (1 - cfg.min_lr) * 0.5 * (1 + math.cos(math.pi * t)))
    if step - warm_from < cfg.warmup:
        lr *= (step - warm_from + 1) / cfg.warmup
    return lr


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
        if p.requires_grad:  # frozen parts (e.g. a pretrained backbone) stay out of the optimiser
            (no_decay if not cfg.decay_norms and (p.ndim <= 1 or "norm" in name) else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=tuple(cfg.betas))  # fmt: skip
    ckpt = out / "checkpoint.pt"
    step, minutes_before, warm_from = 0, 0.0, 0
    if ckpt.exists():
        saved = torch.load(ckpt, map_location="cpu", weights_only=False)
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema"])
        opt.load_state_dict(saved["optimizer"])
        step, minutes_before = int(saved["step"]), float(saved.get("minutes", 0.0))
        warm_from = int(saved.get("warm_from", 0))
        if ctx.main:
            log.info("resuming %s at step %d", ckpt, step)
    elif cfg.init_from is not None:
        state, meta = load_state(cfg.init_from)
        check = getattr(task, "check_init", None)
        if check is not None:
            check(meta)
        model.load_state_dict(state)
        ema.load_state_dict(state)
        step = warm_from = int(meta.get("step", 0)) if cfg.init_continue else 0
        if ctx.main:
            log.info("starting from %s at step %d (fresh optimiser)", cfg.init_from, step)
    net = model
    if ctx.world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[int(device.split(":")[1])] if ":" in device else None)
    weights = out / f"{task.name}.safetensors"
    last_val: dict = {}
    n = task.train_size()
    if n < 1:
        raise ValueError("the training set is empty")

    def save_weights() -> None:
        meta = task.metadata()
        save_state(weights, ema, {**meta, "step": step, "complete": step >= cfg.steps,
                                  "train": {**meta.get("train", {}), **_settings(cfg)}, "val": last_val,
                                  "processes": ctx.world})  # fmt: skip

    def minutes() -> float:
        return round((time.time() - t_start) / 60 + minutes_before, 2)

    def save_checkpoint() -> None:
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(), "step": step,
                    "minutes": minutes(), "warm_from": warm_from}, tmp)  # fmt: skip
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
    end = cfg.steps if cfg.stop_step is None else min(cfg.steps, cfg.stop_step)
    while step < end:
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
            grp["lr"] = learning_rate(cfg, step, warm_from)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.clip is not None:
            parts = {**parts, "grad_norm": float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip))}
        opt.step()
        with torch.no_grad():
            d = min(cfg.ema, (1 + step) / (10 + step))
            for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                if d > 0:
                    pe.lerp_(pm, 1 - d)
                else:
                    pe.copy_(pm)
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
                    f.write(json.dumps({"step": step, "loss": loss.item(), **parts, "lr": learning_rate(cfg, step, warm_from),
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
