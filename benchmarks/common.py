"""Timing and the BENCHMARKS.md table shared by the benchmarks (not tests)."""

from __future__ import annotations

import datetime
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import torch

BENCH_FILE = Path(__file__).resolve().parent.parent / "BENCHMARKS.md"
HEADER = "| date | machine | benchmark | case | time (ms) | baseline (ms) | speed-up |\n|---|---|---|---|---|---|---|\n"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads)"


def timeit(fn: Callable[[], object], *, repeat: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    times.sort()
    return times[len(times) // 2]


def record(rows: list[tuple[str, str, float, float | None]]) -> None:
    """Append rows (benchmark, case, ms, baseline ms) to BENCHMARKS.md and print them."""
    today = datetime.date.today().isoformat()
    m = machine()
    if not BENCH_FILE.exists():
        BENCH_FILE.write_text("# Benchmarks\n\nRows appended by `benchmarks/*.py` (median of repeats; baseline run in the same process).\n\n" + HEADER)
    with BENCH_FILE.open("a") as f:
        for bench, case, ms, base in rows:
            ratio = f"{base / ms:.1f}x" if base else "-"
            line = f"| {today} | {m} | {bench} | {case} | {ms:.1f} | {f'{base:.1f}' if base else '-'} | {ratio} |"
            f.write(line + "\n")
            print(line)
