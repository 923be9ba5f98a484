"""``intertrack``: one console script, one subcommand per job (``intertrack --help``).

Errors: what the user can fix (:func:`intertrack.cli.common.is_user_error`: bad or missing input
files, bad values, missing inputs) prints one line, ``intertrack: error: ...``, exit code 2; the
parser's own errors (an unknown option, a value of the wrong type or one that an option's config
rejects, e.g. ``--hdm.steps 0``) print tyro's message, exit code 2; anything else is a bug and prints
its traceback and a request to report it, exit code 1. ``--debug`` (anywhere on the line) lets every
exception through with its traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence

__all__ = ["entrypoint", "main", "resolve_command"]

REPORT = ("intertrack: internal error: this is a bug in intertrack, not a problem with your input; please report it "
          "with the command line, the traceback above and the output of `intertrack info`")  # fmt: skip


def takes_positional(fn: Callable) -> bool:
    """Whether a subcommand's function has a positional argument (``tyro.conf.Positional``)."""
    import inspect
    import typing

    import tyro

    marker = typing.get_args(tyro.conf.Positional[int])[1]
    hints = typing.get_type_hints(fn, include_extras=True)
    return any(marker in getattr(hints.get(name), "__metadata__", ()) for name in inspect.signature(fn).parameters)


def resolve_command(args: Sequence[str], commands: Mapping[str, Callable]) -> list[str]:
    """``args`` with a two-word command written as its subcommand: ``synth preview SEQ`` is
    ``synth-preview SEQ``, ``train hdm`` is ``train-hdm``. The two words are joined only when the
    first is no command of its own (``train``, ``import``, ``setup``) or a command without a
    positional argument (``synth``), so a command's positional argument is never taken for the
    second word: ``track dataset --out RUN`` tracks the folder named ``dataset`` (``track-dataset``
    tracks a dataset)."""
    args = list(args)
    if len(args) >= 2 and f"{args[0]}-{args[1]}" in commands:
        first = commands.get(args[0])
        if first is None or not takes_positional(first):
            return [f"{args[0]}-{args[1]}", *args[2:]]
    return args


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    verbose = "--verbose" in args
    args = [a for a in args if a not in ("--debug", "--verbose")]
    if args in ([], ["-h"], ["--help"]):  # the overview, at once (the commands' settings import torch)
        from intertrack.cli.overview import overview

        print(overview())
        return 0

    import traceback

    import tyro

    from intertrack.cli.commands import COMMANDS, with_preset_defaults
    from intertrack.cli.common import is_user_error, setup_logging

    args = resolve_command(args, COMMANDS)
    commands = with_preset_defaults(COMMANDS, args)
    setup_logging(verbose or debug)
    try:
        tyro.extras.subcommand_cli_from_dict(
            commands,
            prog="intertrack",
            description="Template-free human-object tracking from one RGB video. Add --debug for tracebacks.",
            args=args,
        )
    except KeyboardInterrupt:
        print("intertrack: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the output went to a pager or `head` that closed early
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error when Python flushes it
        return 1
    except Exception as e:
        if debug:
            if getattr(e, "remote_traceback", ""):  # a failed task: where it failed, in its worker
                print(e.remote_traceback, file=sys.stderr)
            raise
        if is_user_error(e):
            msg = str(e).strip() or type(e).__name__
            print(f"intertrack: error: {msg}", file=sys.stderr)
            return 2
        traceback.print_exception(e, file=sys.stderr)
        print(REPORT, file=sys.stderr)
        return 1
    return 0


def entrypoint() -> None:
    raise SystemExit(main())
