"""``.npz`` files written a chunk of frames at a time and read without loading them whole.

:class:`NpzStreamWriter` writes an uncompressed (stored) ``.npz``, numpy's own format, so that
``np.load`` reads it as any other: each array is either added whole or streamed in row chunks
(the first axis, frames) after declaring its full shape, so that a long sequence's per-frame arrays
never have to be in memory at once. :func:`open_npz` opens such a file with every large stored array
as a read-only ``np.memmap`` (slicing ``[a:b]`` reads only those frames); compressed members (an
older file) are read whole.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np

from intertrack.data.files import atomic_path, write_json_atomic, write_npz_atomic

__all__ = ["NpzStreamWriter", "WindowStore", "clear_windows", "open_npz", "write_npz_stored_atomic"]


class _Rows:
    """One array being streamed: its declared shape and the rows written so far."""

    def __init__(self, writer: NpzStreamWriter, name: str, shape: tuple[int, ...], dtype: np.dtype):
        self.writer, self.name, self.shape, self.dtype, self.rows = writer, name, shape, dtype, 0

    def write(self, chunk: np.ndarray) -> None:
        chunk = np.ascontiguousarray(chunk, dtype=self.dtype)
        if chunk.shape[1:] != self.shape[1:]:
            raise ValueError(f"{self.name}: chunk rows are {chunk.shape[1:]}, the array's {self.shape[1:]}")
        if self.rows + len(chunk) > self.shape[0]:
            raise ValueError(f"{self.name}: {self.rows + len(chunk)} rows written, the array has {self.shape[0]}")
        self.writer._fp.write(chunk.tobytes())
        self.rows += len(chunk)


class NpzStreamWriter:
    """Write ``path`` (an uncompressed ``.npz``) atomically: nothing is at ``path`` until the context
    exits without an error.

        with NpzStreamWriter(path) as w:
            w.add("faces", faces)
            rows = w.begin("vertices", (T, V, 3), np.float32)
            for a in range(0, T, 64):
                rows.write(chunk_of(a))
            w.end()
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._atomic = None
        self._zip: zipfile.ZipFile | None = None
        self._fp = None
        self._open: _Rows | None = None
        self.names: list[str] = []

    def __enter__(self) -> NpzStreamWriter:
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._zip = zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True)
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if self._open is not None and exc_type is None:
                raise ValueError(f"{self._open.name}: begun but not ended")
            if self._fp is not None:
                self._fp.close()
            self._zip.close()
        except BaseException as e:
            self._atomic.__exit__(type(e), e, e.__traceback__)
            raise
        return bool(self._atomic.__exit__(exc_type, exc, tb))

    def _member(self, name: str):
        if self._open is not None:
            raise ValueError(f"{self._open.name}: end it before writing {name}")
        if name in self.names:
            raise ValueError(f"{name}: written twice")
        self.names.append(name)
        return self._zip.open(f"{name}.npy", "w", force_zip64=True)

    def add(self, name: str, array) -> None:
        """Write a whole array."""
        with self._member(name) as fp:
            np.lib.format.write_array(fp, np.asanyarray(array), allow_pickle=False)

    def begin(self, name: str, shape: tuple[int, ...], dtype) -> _Rows:
        """Start array ``name`` of ``shape``; write its rows (first axis) with the returned object's
        ``write``, then call :meth:`end`."""
        dtype = np.dtype(dtype)
        self._fp = self._member(name)
        header = np.lib.format.header_data_from_array_1_0(np.empty((0, *shape[1:]), dtype))
        header["shape"] = tuple(int(s) for s in shape)
        np.lib.format.write_array_header_1_0(self._fp, header)
        self._open = _Rows(self, name, tuple(header["shape"]), dtype)
        return self._open

    def end(self) -> None:
        rows = self._open
        if rows is None:
            raise ValueError("no array begun")
        if rows.rows != rows.shape[0]:
            raise ValueError(f"{rows.name}: {rows.rows} rows written, the array has {rows.shape[0]}")
        self._fp.close()
        self._fp, self._open = None, None


def write_npz_stored_atomic(path: str | os.PathLike, **arrays) -> None:
    """``np.savez`` (uncompressed, so :func:`open_npz` can map its arrays) written atomically."""
    with NpzStreamWriter(path) as w:
        for k, v in arrays.items():
            w.add(k, v)


def open_npz(path: str | os.PathLike, *, mmap_bytes: int = 1 << 20) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path``: stored (uncompressed) arrays of at least
    ``mmap_bytes`` as read-only ``np.memmap`` views of the file, the others read."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    with open(path, "rb") as f, zipfile.ZipFile(f) as z:
        for info in z.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if info.compress_type == zipfile.ZIP_STORED and info.file_size >= mmap_bytes:
                f.seek(info.header_offset)
                local = f.read(30)
                n_name, n_extra = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
                f.seek(info.header_offset + 30 + n_name + n_extra)
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read(f)
                if not dtype.hasobject:
                    out[name] = np.memmap(path, dtype=dtype, mode="r", offset=f.tell(), shape=shape,
                                          order="F" if fortran else "C")  # fmt: skip
                    continue
            with z.open(info) as m:
                out[name] = np.lib.format.read_array(m, allow_pickle=False)
    return out


class WindowStore:
    """The finished windows of one stage of a run (``folder/wNNNN.npz``), so that a run stopped
    part-way continues with the first unfinished window. ``key`` (the stage's fingerprint: its
    settings, inputs and windows) is kept in ``folder/windows.json``; windows written under another
    key are removed when the store opens. ``folder`` None: nothing is kept."""

    def __init__(self, folder: str | os.PathLike | None, key: str):
        self.folder = None if folder is None else Path(folder)
        self.key = key
        if self.folder is None:
            return
        meta = self.folder / "windows.json"
        try:
            same = json.loads(meta.read_text()).get("key") == key
        except (OSError, json.JSONDecodeError):
            same = False
        if not same:
            if self.folder.exists():
                shutil.rmtree(self.folder)
            write_json_atomic(meta, {"key": key})

    def path(self, k: int, name: str = "w") -> Path:
        return self.folder / f"{name}{k:04d}.npz"

    def load(self, k: int, name: str = "w") -> dict[str, np.ndarray] | None:
        """Window ``k``'s arrays, or None when it has not finished (or cannot be read)."""
        if self.folder is None or not self.path(k, name).is_file():
            return None
        try:
            with np.load(self.path(k, name)) as z:
                return {key: z[key] for key in z.files}
        except (OSError, ValueError, zipfile.BadZipFile):
            return None

    def save(self, k: int, arrays: dict[str, np.ndarray], name: str = "w") -> None:
        """Keep window ``k``'s arrays (atomically: a window is there whole or not at all)."""
        if self.folder is not None:
            write_npz_atomic(self.path(k, name), **arrays)
        window_finished(self.folder, name, k)


def clear_windows(folder: str | os.PathLike) -> None:
    """Remove a :class:`WindowStore`'s folder (the stage's result is written, or is to be redone)."""
    if Path(folder).exists():
        shutil.rmtree(folder)


def window_finished(folder: Path | None, name: str, k: int) -> None:
    """Called after every finished window (a test stops a run here to check that it resumes)."""
