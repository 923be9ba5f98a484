"""Shared fixtures and helpers (dtype-aware tolerances, float64 gradcheck)."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("INTERTRACK_LOG_LEVEL", "WARNING")


def tol(dtype: torch.dtype) -> dict[str, float]:
    return {"rtol": 1e-4, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-9, "atol": 1e-10}


def assert_close(a: torch.Tensor, b: torch.Tensor, **kw) -> None:
    kw = {**tol(a.dtype), **kw}
    torch.testing.assert_close(a, b, **kw)


def gradcheck(fn, *inputs: torch.Tensor) -> None:
    ins = [x.detach().to(torch.float64).requires_grad_(True) for x in inputs]
    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)
