"""``intertrack``: one console script, one subcommand per job (``intertrack --help``)."""

from __future__ import annotations

import sys

__all__ = ["entrypoint", "main"]


def main(argv: list[str] | None = None) -> int:
    import tyro

    from intertrack.cli.commands import COMMANDS
    from intertrack.cli.common import USER_ERRORS, setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    verbose = "--verbose" in args
    args = [a for a in args if a not in ("--debug", "--verbose")]
    if len(args) >= 2 and f"{args[0]}-{args[1]}" in COMMANDS:  # `intertrack synth preview SEQ`, `train corrae`
        args = [f"{args[0]}-{args[1]}", *args[2:]]
    setup_logging(verbose or debug)
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS,
            prog="intertrack",
            description="Template-free human-object tracking from one RGB video. Add --debug for tracebacks.",
            args=args,
        )
    except USER_ERRORS() as e:
        if debug:
            if getattr(e, "remote_traceback", ""):  # a failed task: where it failed, in its worker
                print(e.remote_traceback, file=sys.stderr)
            raise
        msg = str(e).strip() or type(e).__name__
        print(f"intertrack: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("intertrack: interrupted", file=sys.stderr)
        return 130
    return 0


def entrypoint() -> None:
    raise SystemExit(main())
