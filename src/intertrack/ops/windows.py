"""Overlapping frame windows of a long sequence (the tracker's bounded-memory mode).

A sequence of T frames longer than ``size`` is cut into windows ``[a_k, b_k)`` of ``size`` frames
(the last one shorter), each after the first starting ``overlap`` frames before the previous one
ended. In a window after the first, the first :data:`HOLD` frames (2: the reach of an acceleration
term) are the previous window's results, held fixed, so that every acceleration term across the
seam sees finished frames on one side and free ones on the other; the rest of the overlap is
optimised again, now with frames on both sides, and replaces the previous window's results there
(those frames were that window's last, seen from one side only). Window k thus contributes frames
``[a_k + HOLD, a_{k+1} + HOLD)`` (the first from 0, the last to T): every frame once
(:func:`contributed`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["HOLD", "WindowConfig", "contributed", "freeze_rows", "head_rows", "held", "plan_windows", "stitch"]

HOLD = 2
"""Frames at the start of a window after the first that keep the previous window's results."""


@dataclass(frozen=True)
class WindowConfig:
    """Windows of the optimisation stages for long sequences."""

    size: int = 128
    """frames per window of the human, object and joint stages (and per chunk of the recon stage); a
    sequence no longer than this runs as one piece, exactly as without windows; 0: never cut (memory
    then grows with the sequence)."""
    overlap: int = 16
    """frames each window after the first shares with the one before: its first two keep the previous
    window's results (held fixed, so the acceleration terms run across the seam), the others are
    optimised again with frames on both sides (at least 2, at most half of ``size``)."""

    def __post_init__(self) -> None:
        if self.size == 0:
            return
        if self.size < 8:
            raise ValueError(f"window size must be 0 (off) or at least 8 frames, got {self.size}")
        if not HOLD <= self.overlap <= self.size // 2:
            raise ValueError(f"window overlap must be between 2 and half the window ({self.size // 2}), got {self.overlap}")

    def applies(self, num_frames: int) -> bool:
        """Whether a sequence of ``num_frames`` is cut into windows."""
        return self.size > 0 and num_frames > self.size

    def windows(self, num_frames: int) -> list[tuple[int, int]]:
        """The windows ``(start, stop)`` of a sequence of ``num_frames`` (one window when it does not apply)."""
        return plan_windows(num_frames, self.size if self.applies(num_frames) else num_frames, self.overlap)


def plan_windows(num_frames: int, size: int, overlap: int) -> list[tuple[int, int]]:
    """Windows ``(start, stop)`` of ``size`` frames over ``num_frames``, each after the first starting
    ``overlap`` frames before the previous one's stop (see the module docstring)."""
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if size >= num_frames:
        return [(0, num_frames)]
    if not 0 <= overlap < size:
        raise ValueError(f"overlap must be in [0, {size}), got {overlap}")
    out = [(0, size)]
    while out[-1][1] < num_frames:
        a = out[-1][1] - overlap
        out.append((a, min(a + size, num_frames)))
    return out


def freeze_rows(tensors: list[Tensor], rows: int) -> None:
    """Zero the gradient of the first ``rows`` rows (frames) of each leaf tensor: with Adam (no
    weight decay) those rows then never move (a window's held frames)."""
    for x in tensors:
        keep = torch.ones(x.shape[0], *([1] * (x.dim() - 1)), dtype=x.dtype)
        keep[:rows] = 0
        x.register_hook(lambda g, keep=keep: g * keep)


def held(k: int) -> int:
    """Frames window ``k`` holds at the previous window's results."""
    return 0 if k == 0 else HOLD


def contributed(wins: list[tuple[int, int]], k: int) -> tuple[int, int]:
    """The frames ``[start, stop)`` whose results window ``k`` of ``wins`` gives."""
    stop = wins[k + 1][0] + HOLD if k + 1 < len(wins) else wins[k][1]
    return wins[k][0] + held(k), stop


def head_rows(wins: list[tuple[int, int]], k: int) -> slice:
    """The rows of window ``k``'s free frames (those after its held ones) that window ``k + 1`` holds."""
    r = wins[k + 1][0] - (wins[k][0] + held(k))
    return slice(r, r + HOLD)


def stitch(pieces: list[dict], wins: list[tuple[int, int]], names) -> dict:
    """The per-frame arrays ``names`` of every frame, from each window's arrays of its free frames
    (``pieces[k][name]``: rows for frames ``[a_k + held(k), b_k)``), each frame from the window that
    :func:`contributed` it."""
    out = {}
    for name in names:
        parts = []
        for k, p in enumerate(pieces):
            start, stop = contributed(wins, k)
            parts.append(p[name][: stop - start])
        out[name] = np.concatenate(parts)
    return out
