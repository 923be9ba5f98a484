"""Where intertrack keeps its caches (never inside the repository or site-packages)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["anny_cache_dir", "user_cache_dir"]


def user_cache_dir() -> Path:
    """``$INTERTRACK_CACHE_DIR``, else ``$XDG_CACHE_HOME/intertrack``, else ``~/.cache/intertrack``."""
    if os.environ.get("INTERTRACK_CACHE_DIR"):
        return Path(os.environ["INTERTRACK_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "intertrack"


def anny_cache_dir() -> Path:
    """``$ANNY_CACHE_DIR`` when the user set it, else ``<user cache>/anny``."""
    if os.environ.get("ANNY_CACHE_DIR"):
        return Path(os.environ["ANNY_CACHE_DIR"]).expanduser()
    return user_cache_dir() / "anny"
