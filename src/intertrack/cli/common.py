"""Helpers shared by the CLI commands: logging, saved configs, one-line errors."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import yaml

__all__ = ["USER_ERRORS", "save_config", "setup_logging"]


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


def _user_errors() -> tuple[type[BaseException], ...]:
    from intertrack.body.smpl_model import BodyModelFileNotFound
    from intertrack.data.files import FormatError
    from intertrack.engine import TaskError

    # TaskError: a failed task of synth / track-dataset, printed as one line naming it
    return (FormatError, BodyModelFileNotFound, FileNotFoundError, ValueError, KeyError, TaskError)


USER_ERRORS = _user_errors
