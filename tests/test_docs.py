"""The docs say what the code does: every ``intertrack ...`` command written in README.md, docs/*.md
and the model cards names a subcommand that exists, with flags that its parser knows (collected from
the parser, nothing is run); and no machine paths or work-tracking words in those files."""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
CARDS = sorted((ROOT / "src" / "intertrack" / "weights").glob("*.md"))
GLOBAL_FLAGS = frozenset({"-h", "--help", "--debug", "--verbose"})  # main() takes --debug / --verbose anywhere

FORBIDDEN = [
    (re.compile(r"/work/|/root/|/home/"), "machine path"),
    (re.compile(r"\bsession\b", re.I), "work-tracking word"),
    (re.compile(r"\bissue \d+", re.I), "work-tracking word"),
    (re.compile(r"round-?\d", re.I), "work-tracking word"),
]

_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)
_COMMAND = re.compile(r"(?<![\w./$-])intertrack\s+([A-Za-z][\w-]*)")
_SEPARATOR = re.compile(r"&&|;|\|\||\n")
_FLAG = re.compile(r"^(--?[A-Za-z][\w.-]*)")


def code_snippets(text: str) -> list[tuple[int, str]]:
    """(line number, code) of every line of a fenced block (shell comments and line continuations
    handled) and of every inline code span of ``text`` (Markdown)."""
    out: list[tuple[int, str]] = []
    prose: list[str] = []
    fence = None
    pending, pending_line = "", 0
    for no, line in enumerate(text.splitlines(), 1):
        m = _FENCE.match(line)
        if m and (fence is None or m.group(1) == fence):
            fence = m.group(1) if fence is None else None
            prose.append("")
            continue
        if fence is None:
            prose.append(line)
            continue
        prose.append("")
        code = re.sub(r"(^|\s)#.*$", "", line)
        if not pending:
            pending_line = no
        if code.rstrip().endswith("\\"):
            pending += code.rstrip()[:-1] + " "
            continue
        out.append((pending_line, pending + code))
        pending = ""
    joined = "\n".join(prose)
    for m in _INLINE.finditer(joined):
        if "\n\n" not in m.group(2):
            out.append((joined.count("\n", 0, m.start()) + 1, m.group(2).replace("\\|", "|")))
    return sorted(out)


def commands_in(code: str) -> list[list[str]]:
    """The ``intertrack`` invocations in a snippet, each as its words after ``intertrack``."""
    found = []
    for m in _COMMAND.finditer(code):
        rest = code[m.start(1):]
        nxt = _COMMAND.search(rest, len(m.group(1)))
        rest = rest[: nxt.start()] if nxt else rest
        rest = _SEPARATOR.split(rest, maxsplit=1)[0]
        found.append(rest.split())
    return found


@functools.cache
def _commands() -> dict:
    from intertrack.cli.commands import COMMANDS

    return COMMANDS


@functools.cache
def option_strings(command: str) -> frozenset[str]:
    """Every option string the subcommand's parser accepts."""
    import tyro

    fn = _commands()[command]
    opts: set[str] = set(GLOBAL_FLAGS)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            parser = tyro.extras.get_parser(fn)
    except AttributeError:  # a tyro without get_parser: read the flags off the command's --help
        from intertrack.cli.main import main

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf), pytest.raises(SystemExit):
            main([command, "--help"])
        return frozenset(opts | set(re.findall(r"(?<![\w-])--[A-Za-z][\w.-]*", buf.getvalue())))

    def walk(p: argparse.ArgumentParser) -> None:
        for action in p._actions:
            opts.update(action.option_strings)
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    walk(sub)

    walk(parser)
    return frozenset(opts)


def resolve(words: list[str]) -> tuple[str | None, list[str]]:
    """(subcommand, its arguments) as ``intertrack.cli.main`` reads them (its own
    ``resolve_command``: ``synth preview`` is ``synth-preview``, ``track dataset`` a sequence named
    dataset); None when no subcommand of that name exists."""
    from intertrack.cli.main import resolve_command

    commands = _commands()
    words = [w.rstrip(")]}.,:'\"") if i < 2 else w for i, w in enumerate(words)]
    words = resolve_command(words, commands)
    if words and words[0] in commands:
        return words[0], words[1:]
    return None, words[1:]


def flags(args: list[str]) -> list[str]:
    """The option names among a command's words (``[--preset fast|paper]`` -> ``--preset``)."""
    out = []
    for word in args:
        for part in word.split("|"):
            m = _FLAG.match(part.strip("[](){}'\","))
            if m:
                out.append(m.group(1).split("=", 1)[0])
    return out


def command_problems(text: str, name: str = "<doc>") -> list[str]:
    """What is wrong with the ``intertrack`` commands written in a Markdown text."""
    problems = []
    for line, code in code_snippets(text):
        for words in commands_in(code):
            command, args = resolve(words)
            where = f"{name}:{line}: `intertrack {' '.join(words)}`"
            if command is None:
                problems.append(f"{where}: no subcommand {words[0]!r}")
                continue
            known = option_strings(command)
            problems += [f"{where}: `intertrack {command}` has no flag {flag}" for flag in flags(args) if flag not in known]
    return problems


def hygiene_problems(text: str, name: str = "<doc>") -> list[str]:
    """Machine paths and work-tracking words in a text."""
    problems = []
    for no, line in enumerate(text.splitlines(), 1):
        for pattern, what in FORBIDDEN:
            for m in pattern.finditer(line):
                problems.append(f"{name}:{no}: {what} {m.group(0)!r}")
    return problems


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def test_commands_in_docs_exist_and_their_flags_parse():
    problems = []
    for path in DOCS + CARDS:
        problems += command_problems(path.read_text(), _rel(path))
    assert not problems, "\n".join(problems)


def test_docs_name_many_commands():
    """The extraction finds the commands (an empty result would make the check above vacuous)."""
    found = {resolve(words)[0] for path in DOCS for _, code in code_snippets(path.read_text()) for words in commands_in(code)}
    assert set(_commands()) <= found, f"subcommands no doc mentions: {sorted(set(_commands()) - found)}"


@pytest.mark.parametrize("path", DOCS + CARDS, ids=_rel)
def test_no_machine_paths_or_work_tracking_words(path: Path):
    problems = hygiene_problems(path.read_text(), _rel(path))
    assert not problems, "\n".join(problems)


BAD_DOC = """# A doc with mistakes

Run `intertrack trak SEQ --out RUN` first, then

```bash
intertrack track SEQ --out RUN \\
    --no-such-flag 3   # a comment --also-not-checked
intertrack synth preview SEQ --frames 8 && intertrack synth summary DS --bogus
```

| `intertrack eval RUN SEQ [--protocol normalized\\|all] [--protokol all]` | scores |

Measured in session 4 (issue 12, round-3 weights) on /work/data/pg_test and /home/me/x.
"""

GOOD_DOC = """Use `intertrack track SEQ --out RUN [--preset fast|paper] [--hdm.no-guide]`, or

```bash
intertrack synth --out DS --split test \\
    --sequences 10 --seed 1 --no-room   # the test split
intertrack train hdm --data DS --val-data VAL --stage 1 --device cuda --debug
```

and `intertrack.data.result.TrackResult`, `pip install intertrack[video]`, `src/intertrack/weights`.
"""


def test_the_checker_flags_a_bad_doc():
    problems = command_problems(BAD_DOC, "bad.md")
    assert any("no subcommand 'trak'" in p for p in problems)
    assert any(p.startswith("bad.md:6:") and p.endswith("no flag --no-such-flag") for p in problems)  # a continued line
    assert any(p.endswith("`intertrack synth-summary` has no flag --bogus") for p in problems)
    reported = sorted(p.rsplit(" no flag ", 1)[1] for p in problems if " no flag " in p)
    assert reported == ["--bogus", "--no-such-flag", "--protokol"], problems  # not --frames, --protocol, the comment
    assert len(problems) == 4, problems
    found = hygiene_problems(BAD_DOC, "bad.md")
    assert {m.split(" ", 1)[1] for m in found} >= {"machine path '/work/'", "machine path '/home/'",
                                                   "work-tracking word 'session'", "work-tracking word 'issue 12'",
                                                   "work-tracking word 'round-3'"}  # fmt: skip


def test_the_checker_passes_a_good_doc():
    assert command_problems(GOOD_DOC) == []
    assert hygiene_problems(GOOD_DOC) == []
    assert [resolve(w)[0] for _, c in code_snippets(GOOD_DOC) for w in commands_in(c)] == ["track", "synth", "train-hdm"]


def _bench_common():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_common", ROOT / "benchmarks" / "common.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_results_md_has_one_row_per_benchmark_case_and_machine():
    common = _bench_common()
    text = (ROOT / "docs" / "results.md").read_text()
    assert common.BEGIN in text and common.END in text
    rows = [r for r in map(common.parse_row, text.split(common.BEGIN, 1)[1].split(common.END, 1)[0].splitlines()) if r]
    keys = [common.row_key(r) for r in rows]
    assert len(rows) > 20 and len(set(keys)) == len(keys), [k for k in keys if keys.count(k) > 1]


def test_record_replaces_the_row_of_the_same_benchmark_case_and_machine(tmp_path, monkeypatch, capsys):
    common = _bench_common()
    results = tmp_path / "results.md"
    results.write_text("# Results\n\nHand-written text stays.\n")
    monkeypatch.setattr(common, "machine", lambda: "CPU X, 2 cores, torch 9 (1 threads)")
    monkeypatch.setattr("sys.argv", ["/abs/bench_x.py", "--dataset", "/data/sets/pg_test", "--out=/tmp/run", "--n", "3"])
    common.record([("bench a", "case 1: F 0.1", 10.0, 20.0), ("bench b", "case |x|", 5.0, None)], path=results)
    common.record([("bench a", "case 2", 1.0, None)], path=results)
    monkeypatch.setattr(common, "machine", lambda: "CPU X, 2 cores, torch 9 (2 threads)")
    common.record([("bench a", "case 1: F 0.2", 8.0, 20.0)], path=results)  # same machine, same case label: replaced
    monkeypatch.setattr(common, "machine", lambda: "CPU Y, 16 cores, torch 9 (16 threads)")
    common.record([("bench a", "case 1: F 0.3", 2.0, None)], path=results)  # another machine: a row of its own
    text = results.read_text()
    assert text.startswith("# Results\n\nHand-written text stays.\n")
    rows = [r for r in map(common.parse_row, text.splitlines()) if r]
    assert [(r["benchmark"], r["case"], r["machine"].split(",")[0]) for r in rows] == [
        ("bench a", "case 1: F 0.2", "CPU X"), ("bench a", "case 2", "CPU X"), ("bench a", "case 1: F 0.3", "CPU Y"),
        ("bench b", "case |x|", "CPU X")]  # fmt: skip
    assert rows[0]["speed-up"] == "2.5x" and rows[0]["command"] == "python benchmarks/bench_x.py --dataset pg_test --out=run --n 3"
    assert "/data/" not in text and "/abs/" not in text and "case \\|x\\|" in text
    assert "| bench a | case 1: F 0.3 |" in capsys.readouterr().out
