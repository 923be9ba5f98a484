"""Random point subsets (intertrack.ops.subset): numpy and torch forms."""

import numpy as np
import torch

from intertrack.ops.subset import random_subset, random_subset_torch


def _check(sub: np.ndarray, pts: np.ndarray, n: int) -> None:
    assert sub.shape == (pts.shape[0], n, 3)
    for t in range(len(pts)):
        rows = [tuple(r) for r in sub[t]]
        assert len(set(rows)) == n  # without replacement (the points are distinct)
        assert set(rows) <= {tuple(r) for r in pts[t]}  # drawn from that frame's points


def test_subsets_draw_without_replacement_per_frame_and_are_seeded():
    pts = np.random.default_rng(0).random((3, 50, 3))
    a = random_subset(pts, 20, np.random.default_rng(1))
    _check(a, pts, 20)
    assert np.array_equal(a, random_subset(pts, 20, np.random.default_rng(1)))
    assert random_subset(pts, 80, np.random.default_rng(1)) is pts  # fewer than n: all of them
    t = torch.tensor(pts)
    b = random_subset_torch(t, 20, torch.Generator().manual_seed(1))
    _check(b.numpy(), pts, 20)
    assert torch.equal(b, random_subset_torch(t, 20, torch.Generator().manual_seed(1)))
    assert not torch.equal(b, random_subset_torch(t, 20, torch.Generator().manual_seed(2)))
    assert random_subset_torch(t, 50, torch.Generator()) is t
