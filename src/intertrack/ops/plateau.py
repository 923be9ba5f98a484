"""When an optimisation has stopped gaining: a plateau test on its loss, for the stages' Adam loops."""

from __future__ import annotations

import math

__all__ = ["Plateau"]


class Plateau:
    """Feed it the loss of every step; :meth:`update` says when to stop: at a multiple of ``window``
    steps, once ``min_steps`` have run, when the mean loss of the last ``window`` steps is less than
    ``tol`` (relative) below the mean of the ``window`` before them. Window means, not single steps:
    the stages' losses are noisy (random frame subsets, nearest neighbours refreshed every few
    steps). ``tol <= 0`` never stops."""

    def __init__(self, tol: float, *, window: int = 50, min_steps: int = 100):
        if window < 1:
            raise ValueError(f"Plateau window must be >= 1, got {window}")
        if not math.isfinite(tol):
            raise ValueError(f"Plateau tol must be finite, got {tol}")
        self.tol, self.window, self.min_steps = float(tol), int(window), int(min_steps)
        self.losses: list[float] = []
        self.stopped_at: int | None = None

    def update(self, loss: float) -> bool:
        """Record one step's loss; True when the optimisation should stop after this step."""
        self.losses.append(float(loss))
        n, w = len(self.losses), self.window
        if self.tol <= 0 or n < max(self.min_steps, 2 * w) or n % w:
            return False
        prev = sum(self.losses[-2 * w : -w]) / w
        cur = sum(self.losses[-w:]) / w
        if prev - cur <= self.tol * abs(prev):
            self.stopped_at = n
            return True
        return False
