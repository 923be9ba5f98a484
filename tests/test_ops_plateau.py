import math

import pytest

from intertrack.ops.plateau import Plateau


def _run(plateau: Plateau, losses) -> int | None:
    for i, loss in enumerate(losses, 1):
        if plateau.update(loss):
            return i
    return None


def test_stops_at_the_first_window_whose_gain_is_below_tol():
    # loss halves every 20 steps, then stays flat from step 200 on
    losses = [math.exp(-k / 30) if k < 200 else math.exp(-200 / 30) for k in range(1000)]
    stop = _run(Plateau(1e-3, window=50, min_steps=100), losses)
    # the window 201-250 is flat but the one before (151-200) is not: first flat pair ends at 300
    assert stop == 300
    # naive reference: the same test spelled out over every multiple of the window
    ref = next(n for n in range(100, 1001, 50) if (sum(losses[n - 100 : n - 50]) - sum(losses[n - 50 : n])) / 50
               <= 1e-3 * abs(sum(losses[n - 100 : n - 50]) / 50))  # fmt: skip
    assert stop == ref


def test_a_steadily_falling_loss_runs_to_the_end_and_tol_zero_never_stops():
    falling = [1.0 - 5e-4 * k for k in range(1000)]  # ~2.5% per window of 50
    assert _run(Plateau(1e-3, window=50), falling) is None
    assert _run(Plateau(0.0, window=50), [1.0] * 1000) is None


def test_min_steps_and_noise():
    flat = [1.0] * 400
    assert _run(Plateau(1e-3, window=50, min_steps=300), flat) == 300
    # a noisy but flat loss stops; a noisy falling one does not (window means, not steps)
    noisy_flat = [1.0 + (0.05 if k % 2 else -0.05) for k in range(400)]
    assert _run(Plateau(1e-3, window=50), noisy_flat) == 100
    noisy_falling = [1.0 - 1e-3 * k + (0.05 if k % 2 else -0.05) for k in range(400)]
    assert _run(Plateau(1e-3, window=50), noisy_falling) is None


def test_rising_loss_stops_and_bad_settings_are_refused():
    p = Plateau(1e-3, window=10, min_steps=0)
    assert _run(p, [1.0 + k for k in range(100)]) == 20 and p.stopped_at == 20
    with pytest.raises(ValueError, match="window"):
        Plateau(1e-3, window=0)
    with pytest.raises(ValueError, match="finite"):
        Plateau(float("nan"))
