"""Timing and the benchmark table of docs/results.md shared by the benchmarks (not tests).

:func:`record` keeps one current row per benchmark, case and machine in docs/results.md: a new
measurement replaces the row it supersedes instead of being appended beside it.
"""

from __future__ import annotations

import datetime
import os
import platform
import re
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

RESULTS_FILE = Path(__file__).resolve().parent.parent / "docs" / "results.md"
BEGIN = "<!-- benchmark rows: written by benchmarks/common.py record(), one row per benchmark, case and machine -->"
END = "<!-- end of benchmark rows -->"
COLUMNS = ("benchmark", "case", "time (ms)", "baseline (ms)", "speed-up", "command", "date", "machine", "load")
HEADER = "| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS) + "\n"
_SECTION = ("\n## Benchmark rows\n\n"
            "Median of repeats; a baseline is run in the same process. `load` is the 1-minute load average when the "
            "script started -> when it recorded (the machine's cores are in `machine`).\n\n")  # fmt: skip
_LOAD_AT_START = os.getloadavg()[0] if hasattr(os, "getloadavg") else None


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


def case_label(case: str) -> str:
    """The part of a case that names it: the text before its first ': ' (what follows is measured)."""
    return case.split(": ", 1)[0].strip()


def machine_key(m: str) -> str:
    """The machine without its torch version and thread count: a rerun there replaces the row."""
    return m.split(", torch ", 1)[0].strip()


def row_key(row: dict[str, str]) -> tuple[str, str, str]:
    """A row's identity: benchmark, case label, machine."""
    return row["benchmark"], case_label(row["case"]), machine_key(row["machine"])


def _cell(text: str) -> str:
    return str(text).replace("\n", " ").replace("|", "\\|").strip()


def _uncell(text: str) -> str:
    return text.strip().replace("\\|", "|")


def parse_row(line: str) -> dict[str, str] | None:
    """A table line as {column: text}, or None when it is not a row of the benchmark table."""
    line = line.strip()
    if not line.startswith("|") or not line.endswith("|"):
        return None
    cells = [_uncell(c) for c in re.split(r"(?<!\\)\|", line[1:-1])]
    if len(cells) != len(COLUMNS) or cells[0] == COLUMNS[0] or set(line) <= set("|-: "):
        return None
    return dict(zip(COLUMNS, cells, strict=True))


def format_row(row: dict[str, str]) -> str:
    return "| " + " | ".join(_cell(row[c]) for c in COLUMNS) + " |"


def command_line(argv: list[str] | None = None) -> str:
    """How the benchmark was run, without machine paths: an absolute path is written as its name."""
    argv = list(sys.argv if argv is None else argv)
    if not argv:
        return "-"

    def name(value: str) -> str:
        return (Path(value).name or value) if value.startswith(("/", "~")) else value

    def clean(a: str) -> str:
        if a.startswith("-"):
            flag, eq, value = a.partition("=")
            return f"{flag}={shlex.quote(name(value))}" if eq else a
        return shlex.quote(name(a))

    script = Path(argv[0])
    head = f"python benchmarks/{script.name}" if script.suffix == ".py" else script.name
    return " ".join([head, *(clean(a) for a in argv[1:])])


def merge_rows(text: str, new: list[dict[str, str]]) -> str:
    """``text`` (docs/results.md) with ``new`` rows written into its benchmark table: a row with the
    same benchmark, case label and machine is replaced in place; another case of a benchmark goes after
    that benchmark's last row; a new benchmark at the end. The table (and its section) is created when
    missing; the text around it is kept."""
    if BEGIN not in text or END not in text:
        text = text.rstrip("\n") + ("\n" if text.strip() else "# Results\n") + _SECTION + BEGIN + "\n" + HEADER + END + "\n"
    head, rest = text.split(BEGIN, 1)
    body, tail = rest.split(END, 1)
    rows = [r for r in (parse_row(line) for line in body.splitlines()) if r is not None]
    for row in new:
        key = row_key(row)
        at = next((i for i, r in enumerate(rows) if row_key(r) == key), None)
        if at is not None:
            rows[at] = row
            continue
        same = [i for i, r in enumerate(rows) if r["benchmark"] == row["benchmark"]]
        rows.insert(same[-1] + 1 if same else len(rows), row)
    table = HEADER + "".join(format_row(r) + "\n" for r in rows)
    return head + BEGIN + "\n" + table + END + tail


def record(rows: list[tuple[str, str, float, float | None]], *, path: Path | None = None) -> None:
    """Write rows (benchmark, case, ms, baseline ms) into docs/results.md's benchmark table and print
    them. Each replaces the row of the same benchmark, case (its text before the first ': ') and
    machine; the row also says how the script was run, the date and the machine's load."""
    path = RESULTS_FILE if path is None else Path(path)
    end_load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    load = "-" if end_load is None or _LOAD_AT_START is None else f"{_LOAD_AT_START:.1f} -> {end_load:.1f}"
    common = {"command": command_line(), "date": datetime.date.today().isoformat(), "machine": machine(), "load": load}
    new = []
    for bench, case, ms, base in rows:
        row = {"benchmark": bench, "case": case, "time (ms)": f"{ms:.1f}", "baseline (ms)": f"{base:.1f}" if base else "-",
               "speed-up": f"{base / ms:.1f}x" if base else "-", **common}  # fmt: skip
        new.append(row)
        print(format_row(row))
    path.parent.mkdir(parents=True, exist_ok=True)
    text = path.read_text() if path.exists() else ""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(merge_rows(text, new))
    tmp.replace(path)


def gt_reference_depths(recon: str, seq):
    """The per-frame GT reference depths (T,) at which a learned source (``hdm`` or ``depthmaps``)
    places its points with ``depth="gt"``: rescaling a learned-depth run's points to them
    (``PointsSeq.at_depths``) gives that source's GT-depth points (tests/test_recon.py checks it)."""
    from intertrack.recon.depthmaps import gt_depths as depthmaps_gt_depths
    from intertrack.recon.hdm import gt_depths as hdm_gt_depths

    if recon not in ("hdm", "depthmaps"):
        raise ValueError(f"{recon} points have no learned depth to replace")
    return hdm_gt_depths(seq) if recon == "hdm" else depthmaps_gt_depths(seq)
