"""The user's errors: :class:`UserError` (and :class:`intertrack.data.files.FormatError`, one kind of it)."""

from __future__ import annotations

__all__ = ["UserError"]


class UserError(ValueError):
    """A problem with what the user gave, for the user to fix: a missing or malformed input file, a
    bad value of an option, a missing input (no GT for a benchmark option, no object masks, no
    intrinsics) or a missing optional dependency. The message names what is wrong and how to fix it.

    The ``intertrack`` command prints these as one line (exit code 2), as it does missing input
    files (``FileNotFoundError``) and a failed task whose error was one of these
    (:func:`intertrack.cli.common.is_user_error`); every other exception is a bug and is printed with
    its traceback and a request to report it. A ``ValueError``, so code that catches ``ValueError``
    keeps working."""
