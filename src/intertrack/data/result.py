"""The tracker's output file ``RUN/result.npz`` (DESIGN.md, run folder): typed loader and writer.

This module is the one place that knows the keys::

    human_vertices (T, V, 3) float32 camera space   human_faces (F, 3)   param_* (T, ...) body params
    object_points_canonical (N, 3)                    # point mode, or in template mode:
    object_template_vertices (N, 3) + object_faces (M, 3)
    R (T, 3, 3)  t (T, 3)  scale (T,)  [visibility (T,)]

with the object in camera space ``scale[i] * p @ R[i].T + t[i]``. A human-only result has none of
the object keys. Other arrays are kept in :attr:`TrackResult.extra` and written back unchanged;
the tracker adds, with the image landmarks, the per-frame confidences of the body
``human_confidence_landmarks`` (T,) (the mean confidence of MediaPipe's mapped landmarks, 0 without
a detection) and ``human_confidence_mask`` (T,) (IoU of the body's silhouette with the person mask,
object pixels left out; 0 where neither has pixels), and of the object ``object_confidence_mask``
(T,) (IoU of the tracked object's projection with the object mask, person pixels left out; 0 where
neither has pixels; ``visibility`` says how much of it the masks show).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from intertrack.data.files import FormatError, read_npz, write_npz_atomic

__all__ = ["HUMAN_KEYS", "OBJECT_POSE_KEYS", "TrackResult"]

HUMAN_KEYS = ("human_vertices", "human_faces")
OBJECT_POSE_KEYS = ("R", "t", "scale")
_OBJECT_KEYS = ("object_points_canonical", "object_template_vertices", "object_faces", *OBJECT_POSE_KEYS, "visibility")
_PARAM = "param_"


@dataclass
class TrackResult:
    """A tracking result. Either ``object_points_canonical`` or ``object_template_vertices`` +
    ``object_faces`` is set together with ``R``/``t``/``scale`` (object present), or all object
    fields are ``None`` (human-only run). ``params`` holds the body parameters without the
    ``param_`` prefix; ``extra`` any other arrays of the file."""

    human_vertices: np.ndarray  # (T, V, 3) float32, camera space, metres
    human_faces: np.ndarray  # (F, 3) int
    params: dict[str, np.ndarray] = field(default_factory=dict)
    object_points_canonical: np.ndarray | None = None  # (N, 3)
    object_template_vertices: np.ndarray | None = None  # (N, 3)
    object_faces: np.ndarray | None = None  # (M, 3), template mode only
    R: np.ndarray | None = None  # (T, 3, 3) R_canon_to_cam
    t: np.ndarray | None = None  # (T, 3)
    scale: np.ndarray | None = None  # (T,)
    visibility: np.ndarray | None = None  # (T,) visible fraction of the object
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate("TrackResult")

    # ---------------------------------------------------------------- properties
    @property
    def num_frames(self) -> int:
        return int(self.human_vertices.shape[0])

    def __len__(self) -> int:
        return self.num_frames

    @property
    def has_object(self) -> bool:
        return self.R is not None

    @property
    def is_template(self) -> bool:
        """Template mode: the object is a mesh (``object_template_vertices`` + ``object_faces``)."""
        return self.object_template_vertices is not None

    @property
    def object_canonical(self) -> np.ndarray | None:
        """(N, 3) canonical object points or template vertices; ``None`` for a human-only result."""
        return self.object_template_vertices if self.is_template else self.object_points_canonical

    def object_points_cam(self, i: int | slice | None = None) -> np.ndarray:
        """Object points (or template vertices) in camera space: (T, N, 3) for ``i=None`` or a
        slice, (N, 3) for one frame ``i``."""
        p = self.object_canonical
        if p is None or self.R is None or self.t is None or self.scale is None:
            raise ValueError("this result has no object (human-only run)")
        sl = slice(None) if i is None else i
        R, t, s = self.R[sl], self.t[sl], self.scale[sl]
        v = np.einsum("...ij,nj->...ni", R, p.astype(np.float64))
        return (np.asarray(s)[..., None, None] * v + np.asarray(t)[..., None, :]).astype(np.float32)

    # ---------------------------------------------------------------- checks
    def validate(self, where: str) -> None:
        """Raise :class:`FormatError` naming ``where`` and the field when shapes disagree."""

        def bad(msg: str) -> FormatError:
            return FormatError(f"{where}: {msg}")

        hv = np.asarray(self.human_vertices)
        if hv.ndim != 3 or hv.shape[-1] != 3 or hv.shape[0] == 0:
            raise bad(f"human_vertices must be (T, V, 3) with T >= 1, got {hv.shape}")
        T, V = hv.shape[:2]
        _check_faces(self.human_faces, V, "human_faces", bad)
        for k, v in self.params.items():
            if np.ndim(v) == 0 or np.shape(v)[0] != T:
                raise bad(f"{_PARAM}{k} must have T={T} rows, got shape {np.shape(v)}")
        pose = [self.R, self.t, self.scale]
        shape_fields = [self.object_points_canonical, self.object_template_vertices, self.object_faces]
        if all(x is None for x in pose + shape_fields) and self.visibility is None:
            return  # human-only
        if self.R is None or self.t is None or self.scale is None:
            missing = [k for k, x in zip(OBJECT_POSE_KEYS, pose, strict=True) if x is None]
            raise bad(f"object part incomplete: missing {', '.join(missing)}")
        if (self.object_points_canonical is None) == (self.object_template_vertices is None):
            raise bad("an object needs exactly one of object_points_canonical or object_template_vertices (+ object_faces)")
        if self.object_points_canonical is not None and self.object_faces is not None:
            raise bad("object_faces given with object_points_canonical; faces belong to object_template_vertices")
        p = np.asarray(self.object_canonical)
        name = "object_template_vertices" if self.is_template else "object_points_canonical"
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise bad(f"{name} must be (N, 3) with N >= 1, got {p.shape}")
        if self.is_template:
            if self.object_faces is None:
                raise bad("template mode: object_template_vertices without object_faces")
            _check_faces(self.object_faces, p.shape[0], "object_faces", bad)
        for k, x, shape in [("R", self.R, (T, 3, 3)), ("t", self.t, (T, 3)), ("scale", self.scale, (T,)),
                            ("visibility", self.visibility, (T,))]:  # fmt: skip
            if x is not None and np.shape(x) != shape:
                raise bad(f"{k} must be {shape} (T={T} from human_vertices), got {np.shape(x)}")

    def check_frames(self, num_frames: int, where: str) -> None:
        """Raise ValueError when the result and a sequence (``where``) differ in frame count."""
        if self.num_frames != num_frames:
            raise ValueError(f"result has {self.num_frames} frames but {where} has {num_frames}; "
                             "was the result tracked on another sequence?")  # fmt: skip

    # ---------------------------------------------------------------- I/O
    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {
            "human_vertices": np.asarray(self.human_vertices, np.float32),
            "human_faces": np.asarray(self.human_faces, np.int64),
        }
        out.update({f"{_PARAM}{k}": np.asarray(v) for k, v in self.params.items()})
        for k, dtype in [("object_points_canonical", np.float32), ("object_template_vertices", np.float32),
                         ("object_faces", np.int64), ("R", np.float32), ("t", np.float32),
                         ("scale", np.float32), ("visibility", np.float32)]:  # fmt: skip
            v = getattr(self, k)
            if v is not None:
                out[k] = np.asarray(v, dtype)
        clash = set(self.extra) & set(out)
        if clash:
            raise ValueError(f"extra arrays clash with result keys: {', '.join(sorted(clash))}")
        out.update(self.extra)
        return out

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (``.npz``) atomically; returns the path."""
        path = Path(path)
        write_npz_atomic(path, **self.to_arrays())
        return path

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray], where: str = "result") -> TrackResult:
        missing = [k for k in HUMAN_KEYS if k not in d]
        if missing:
            raise FormatError(f"{where}: missing array(s) {', '.join(missing)} (not a tracking result?)")
        for k, v in d.items():
            if np.asarray(v).dtype.kind == "f" and not np.all(np.isfinite(v)):
                raise FormatError(f"{where}: {k} contains NaN or inf")
        has_shape = "object_points_canonical" in d or "object_template_vertices" in d
        missing_pose = [k for k in OBJECT_POSE_KEYS if k not in d]
        if has_shape and missing_pose:
            raise FormatError(f"{where}: has an object shape but is missing array(s) {', '.join(missing_pose)}")
        if not has_shape and len(missing_pose) < len(OBJECT_POSE_KEYS):
            raise FormatError(f"{where}: has object poses but is missing array object_points_canonical "
                              "(or object_template_vertices + object_faces)")  # fmt: skip
        if "object_template_vertices" in d and "object_faces" not in d:
            raise FormatError(f"{where}: template mode (object_template_vertices) is missing array object_faces")
        known = set(HUMAN_KEYS) | set(_OBJECT_KEYS)
        res = cls.__new__(cls)
        res.human_vertices, res.human_faces = d["human_vertices"], d["human_faces"]
        res.params = {k[len(_PARAM):]: v for k, v in d.items() if k.startswith(_PARAM)}
        for k in _OBJECT_KEYS:
            setattr(res, k, d.get(k))
        res.extra = {k: v for k, v in d.items() if k not in known and not k.startswith(_PARAM)}
        res.validate(where)
        return res

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrackResult:
        """Read ``RUN/result.npz``; a missing file, missing array or bad shape raises
        :class:`FormatError` naming the file and the key."""
        path = Path(path)
        return cls.from_arrays(read_npz(path, missing_hint="run `intertrack track` to make it"), str(path))


def _check_faces(faces, num_vertices: int, name: str, bad) -> None:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
        raise bad(f"{name} must be (F, 3) integers, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= num_vertices):
        raise bad(f"{name} index outside [0, {num_vertices})")
