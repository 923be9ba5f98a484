"""Atomic file writes and image I/O helpers shared by the readers and writers."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from intertrack.errors import UserError

__all__ = [
    "FormatError",
    "atomic_path",
    "read_mask",
    "read_npz",
    "read_rgb",
    "write_json_atomic",
    "write_npz_atomic",
    "write_png_atomic",
]


def _umask() -> int:
    """The process umask (read by setting and restoring it; not while other threads create files)."""
    m = os.umask(0o022)
    os.umask(m)
    return m


class FormatError(UserError):
    """A data file is missing or malformed; the message names the file and the fix (a
    :class:`~intertrack.errors.UserError`: one line from the command line)."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds,
    so an interrupted write never leaves a half file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; the final file gets the usual permissions
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")


def write_npz_atomic(path: str | os.PathLike, **arrays) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


PNG_COMPRESS_LEVEL = 1
"""zlib level of every PNG written: 1 encodes a 480x360 frame's five PNGs (colour, three masks,
depth) in 16 ms instead of 47 ms at PIL's default 6, for 7% larger colour files (sensor noise does
not compress) and masks of 1 KB instead of under 1 KB (measured on ProciGen-Video frames)."""


def write_png_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        Image.fromarray(array).save(tmp, format="PNG", compress_level=PNG_COMPRESS_LEVEL)


def read_rgb(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise FormatError(f"{path}: missing image") from None
    except OSError as e:
        raise FormatError(f"{path}: unreadable image ({e})") from None


def read_gray(path: Path, what: str = "image") -> np.ndarray:
    """A one-channel uint8 image (H, W) (colour images converted to luminance)."""
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("L"))
    except FileNotFoundError:
        raise FormatError(f"{path}: missing {what}") from None
    except OSError as e:
        raise FormatError(f"{path}: unreadable {what} ({e})") from None


def read_mask(path: Path, *, strict: bool = True) -> np.ndarray:
    """A binary mask as bool (H, W). ``strict``: values must be exactly 0 or 255 (lossless PNG);
    otherwise (JPEG masks, as BEHAVE ships) values are thresholded at 127."""
    a = read_gray(path, "mask")
    if strict:
        bad = ~np.isin(a, (0, 255))
        if bad.any():
            vals = np.unique(a[bad])[:5].tolist()
            raise FormatError(f"{path}: mask is not binary (values {vals} besides 0/255); save masks as uint8 0/255 PNG")
    return a > 127


def read_npz(path: str | os.PathLike, required: tuple[str, ...] = (), *, missing_hint: str = "") -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file (no pickles); a missing or unreadable file, or a missing one
    of the ``required`` arrays, raises :class:`FormatError` naming the file (``missing_hint``, e.g.
    "run `intertrack track` to make it", follows "missing" in the message)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise FormatError(f"{path}: missing" + (f" ({missing_hint})" if missing_hint else "")) from None
    except (OSError, ValueError) as e:
        raise FormatError(f"{path}: unreadable ({e})") from None
    missing = [k for k in required if k not in d]
    if missing:
        raise FormatError(f"{path}: missing array(s) {', '.join(missing)}")
    return d
