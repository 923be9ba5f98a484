"""The shared training loop: resume continues the same run, a wall-clock stop saves, and two
data-parallel CPU processes (gloo) train the same model as one process with the same global batch."""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest
import torch
from torch import nn

from intertrack.models.training import LoopConfig, run_training
from intertrack.models.weights import load_state


class _Regression:
    """A tiny task: a two-layer MLP fitting y = sin(x W) on fixed random data; each sample's noise
    comes from its own seed (as every real task's augmentation does)."""

    name = "toy"

    def __init__(self):
        g = np.random.default_rng(0)
        self.x = g.normal(size=(64, 4)).astype(np.float32)
        self.y = np.sin(self.x @ g.normal(size=(4, 2))).astype(np.float32)

    def build_model(self):
        return nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 2))

    def train_size(self):
        return len(self.x)

    def make_batch(self, indices, seeds):
        noise = np.stack([np.random.default_rng(int(s)).normal(0, 0.01, 4) for s in seeds]).astype(np.float32)
        return torch.as_tensor(self.x[indices] + noise), torch.as_tensor(self.y[indices])

    def loss(self, model, batch, device):
        x, y = batch
        loss = ((model(x) - y) ** 2).mean()
        return loss, {"mse": loss.item()}

    def validate(self, model, device):
        with torch.no_grad():
            return {"mse": float(((model(torch.as_tensor(self.x)) - torch.as_tensor(self.y)) ** 2).mean())}

    def metadata(self):
        return {"model": "toy"}


def _cfg(**kw):
    return LoopConfig(**{"steps": 30, "batch": 8, "lr": 1e-2, "warmup": 5, "val_every": 10, "save_every": 5, "threads": 1, **kw})


def test_training_learns_resumes_and_errors(tmp_path):
    task = _Regression()
    full = run_training(task, _cfg(), tmp_path / "a", progress=False)
    state_full, meta = load_state(full)
    assert meta["step"] == 30
    # the written weights, evaluated here, fit the data better than the weights the run started from
    # (seed 0) and than the best constant (the mean of y); measured 0.377 against 0.663 and 0.485
    trained = task.build_model()
    trained.load_state_dict(state_full)
    torch.manual_seed(0)
    start = task.build_model()
    mse = task.validate(trained, "cpu")["mse"]
    assert mse < 0.7 * task.validate(start, "cpu")["mse"] and mse < 0.9 * float(np.var(task.y, axis=0).mean()), mse
    assert meta["val"]["mse"] == pytest.approx(mse, rel=1e-3)  # what the run recorded is what the weights give
    # 12 steps, then the same command to 30: the same weights as one run (the checkpoint holds everything)
    with pytest.raises(_Stop):  # killed after step 12 (its last checkpoint: step 11)
        run_training(_Regression(), _cfg(save_every=1), tmp_path / "b", progress=False,
                     on_step=lambda step, loss: _stop_at(step, 12))  # fmt: skip
    state_b, meta_b = load_state(run_training(_Regression(), _cfg(), tmp_path / "b", progress=False))
    assert meta_b["step"] == 30
    for k in state_full:
        torch.testing.assert_close(state_b[k], state_full[k], rtol=0, atol=2e-3)  # fp16 files
    with pytest.raises(ValueError, match="batch"):
        LoopConfig(batch=0)


class _Stop(Exception):
    pass


def _stop_at(step: int, at: int) -> None:
    if step == at:
        raise _Stop


def _worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    try:
        run_training(_Regression(), _cfg(), out, progress=False)
    finally:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_train_the_model_of_one(tmp_path):
    import torch.multiprocessing as mp

    one = run_training(_Regression(), _cfg(), tmp_path / "one", progress=False)
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path / "two")), nprocs=2, join=True)
    a, meta_a = load_state(one)
    b, meta_b = load_state(tmp_path / "two" / "toy.safetensors")
    assert meta_b["processes"] == 2 and meta_a["processes"] == 1
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=2e-3)
    # and it is not trivially equal: a different seed trains a different model
    c, _ = load_state(run_training(_Regression(), _cfg(seed=1), tmp_path / "three", progress=False))
    assert max((c[k] - a[k]).abs().max().item() for k in a) > 1e-2
