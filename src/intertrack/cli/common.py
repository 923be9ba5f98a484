"""Helpers shared by the CLI commands: logging, saved configs, one-line errors."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import yaml

__all__ = ["is_user_error", "save_config", "setup_logging", "user_input"]


def setup_logging(verbose: bool = False) -> None:
    level = os.environ.get("INTERTRACK_LOG_LEVEL", "DEBUG" if verbose else "INFO").upper()
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for noisy in ("trimesh", "PIL", "matplotlib", "OpenGL", "anny"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if not verbose:  # Ray's start-up and scheduling INFO lines (`--engine ray`); --verbose shows them
        logging.getLogger("ray").setLevel(logging.WARNING)


def _plain(v):
    """YAML-safe copy: paths as strings, tuples as lists, recursively."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return str(v) if isinstance(v, Path) else v


def save_config(out_dir: Path, command: str, /, **values) -> Path:
    """Write the resolved arguments of a run to ``out/config.yaml`` (atomically)."""
    from intertrack import __version__
    from intertrack.data.files import atomic_path

    out_dir.mkdir(parents=True, exist_ok=True)
    plain = _plain(values)
    path = out_dir / "config.yaml"
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump({"command": command, "intertrack": __version__, "args": plain}, sort_keys=False))
    return path


def is_user_error(e: BaseException) -> bool:
    """Whether the command line prints ``e`` as one line (the user's to fix) rather than as a bug:
    a :class:`~intertrack.errors.UserError` (bad values, missing inputs; ``FormatError``: bad or
    missing data files), a ``FileNotFoundError`` (a missing input path; the body model files and the
    mediapipe tool environment are kinds of it) and a failed task of ``synth`` / ``track-dataset``
    whose own error is one of these."""
    from intertrack.engine import TaskError
    from intertrack.errors import UserError

    if isinstance(e, TaskError):
        return e.__cause__ is not None and is_user_error(e.__cause__)
    return isinstance(e, (UserError, FileNotFoundError))


@contextlib.contextmanager
def user_input() -> Iterator[None]:
    """Around the checks of what the user gave (options, a config built from them): a ``ValueError``
    raised inside is a :class:`~intertrack.errors.UserError` with the same message."""
    from intertrack.errors import UserError

    try:
        yield
    except UserError:
        raise
    except ValueError as e:
        raise UserError(str(e)) from e
