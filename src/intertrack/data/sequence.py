"""The ``intertrack-seq/1`` folder format (DESIGN.md): reader, writer and validator.

```
<seq>/sequence.json
<seq>/frames/000000/{rgb,human_mask,object_mask}.png  [object_full_mask.png depth.png]
<seq>/gt/{human,object}.npz  [gt/contacts.npz gt/camera.npz]
```
``sequence.json`` is written last by :class:`SequenceWriter`, so a folder without it is an
unfinished sequence.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from intertrack.data.files import (
    FormatError,
    read_mask,
    read_npz,
    read_rgb,
    write_json_atomic,
    write_npz_atomic,
    write_png_atomic,
)
from intertrack.structures.camera import Camera, validate_intrinsics
from intertrack.structures.sequence import Frame, HumanGT, ObjectGT

__all__ = [
    "FORMAT",
    "IntertrackSequence",
    "SequenceMeta",
    "SequenceWriter",
    "dataset_cache",
    "datasets",
    "find_sequences",
    "finished_sequences",
    "read_sequence",
    "validate_sequence",
]

log = logging.getLogger(__name__)

FORMAT = "intertrack-seq/1"
FRAME_FILES = ("rgb.png", "human_mask.png", "object_mask.png")
SYNTH_FILES = ("object_full_mask.png", "depth.png")


@dataclass
class SequenceMeta:
    fps: float
    width: int
    height: int
    K: list[list[float]]
    num_frames: int
    category: str = "unknown"
    object_id: str = "unknown"
    body_model: str = "anny"
    source: str = "unknown"
    format: str = FORMAT
    extra: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate("sequence metadata")

    def validate(self, where: str) -> None:
        if self.format != FORMAT:
            raise FormatError(f"{where}: format is {self.format!r}, expected {FORMAT!r}")
        try:
            validate_intrinsics(self.K, where=f"{where}: K")
        except ValueError as e:
            raise FormatError(str(e)) from None
        self.K = np.asarray(self.K, dtype=float).tolist()
        for name in ("width", "height", "num_frames"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise FormatError(f"{where}: {name} must be a positive integer, got {v!r}")
        if not isinstance(self.fps, (int, float)) or self.fps <= 0:
            raise FormatError(f"{where}: fps must be a positive number, got {self.fps!r}")

    @property
    def camera(self) -> Camera:
        return Camera(np.asarray(self.K), self.width, self.height)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        extra = d.pop("extra")
        return {"format": d.pop("format"), **d, **extra}

    @classmethod
    def from_json(cls, d: dict, where: str) -> SequenceMeta:
        if not isinstance(d, dict):
            raise FormatError(f"{where}: expected a JSON object")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        required = ("format", "fps", "width", "height", "K", "num_frames")
        missing = [k for k in required if k not in d]
        if missing:
            raise FormatError(f"{where}: missing field(s) {', '.join(missing)}")
        known = {k: v for k, v in d.items() if k in names}
        return cls(**known, extra={k: v for k, v in d.items() if k not in names})


def _frame_dir(root: Path, i: int) -> Path:
    return root / "frames" / f"{i:06d}"


def _check_finite(d: dict, where: Path) -> None:
    for k, v in d.items():
        a = np.asarray(v)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise FormatError(f"{where}: {k} contains NaN or inf")


def _load_npz(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    d = read_npz(path, required)
    _check_finite(d, path)
    return d


class SequenceWriter:
    """Writes one sequence. Every file is written atomically; ``finish()`` writes ``sequence.json``
    last. Call :meth:`write_frame` for frames ``0..num_frames-1`` (any order)."""

    def __init__(self, root: str | os.PathLike, meta: SequenceMeta):
        self.root = Path(root)
        self.meta = meta
        (self.root / "frames").mkdir(parents=True, exist_ok=True)

    def write_frame(
        self,
        i: int,
        rgb: np.ndarray,
        human_mask: np.ndarray,
        object_mask: np.ndarray,
        *,
        object_full_mask: np.ndarray | None = None,
        depth: np.ndarray | None = None,
    ) -> None:
        """``rgb`` (H, W, 3) uint8; masks (H, W) bool or 0/255; ``depth`` metres (H, W)."""
        h, w = self.meta.height, self.meta.width
        if not 0 <= i < self.meta.num_frames:
            raise ValueError(f"frame index {i} outside [0, {self.meta.num_frames})")
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"frame {i}: rgb must be ({h}, {w}, 3) uint8, got {rgb.shape} {rgb.dtype}")
        d = _frame_dir(self.root, i)
        write_png_atomic(d / "rgb.png", rgb)
        for name, m in [("human_mask", human_mask), ("object_mask", object_mask), ("object_full_mask", object_full_mask)]:
            if m is None:
                continue
            if m.shape != (h, w):
                raise ValueError(f"frame {i}: {name} must be ({h}, {w}), got {m.shape}")
            write_png_atomic(d / f"{name}.png", np.where(np.asarray(m) > 0, 255, 0).astype(np.uint8))
        if depth is not None:
            if depth.shape != (h, w):
                raise ValueError(f"frame {i}: depth must be ({h}, {w}), got {depth.shape}")
            mm = np.clip(np.round(np.nan_to_num(depth) * 1000.0), 0, 65535).astype(np.uint16)
            write_png_atomic(d / "depth.png", mm)

    def write_gt_human(self, vertices: np.ndarray, faces: np.ndarray, joints: np.ndarray, params: dict[str, np.ndarray]) -> None:
        t = self.meta.num_frames
        if vertices.ndim != 3 or vertices.shape[0] != t:
            raise ValueError(f"human vertices must be ({t}, V, 3), got {vertices.shape}")
        arrays = {"vertices": vertices.astype(np.float32), "faces": faces.astype(np.int64), "joints": joints.astype(np.float32)}
        arrays.update({f"param_{k}": np.asarray(v, dtype=np.float32) for k, v in params.items()})
        _check_finite(arrays, self.root / "gt/human.npz")
        write_npz_atomic(self.root / "gt" / "human.npz", **arrays)

    def write_gt_object(self, gt: ObjectGT) -> None:
        t = self.meta.num_frames
        if gt.R.shape != (t, 3, 3) or gt.t.shape != (t, 3) or np.shape(gt.scale) != (t,):
            raise ValueError(f"object pose arrays must be R ({t},3,3), t ({t},3), scale ({t},)")
        arrays = {
            "canonical_vertices": gt.canonical_vertices.astype(np.float32),
            "faces": gt.faces.astype(np.int64),
            "R": gt.R.astype(np.float32),
            "t": gt.t.astype(np.float32),
            "scale": np.asarray(gt.scale, dtype=np.float32),
        }
        _check_finite(arrays, self.root / "gt/object.npz")
        write_npz_atomic(self.root / "gt" / "object.npz", **arrays)

    def write_gt_camera(self, R_cam_from_world: np.ndarray, camera_centre_world: np.ndarray) -> None:
        """The camera of every frame in a world frame of the writer's choosing (a synthetic
        sequence's: the interaction's, Y up): ``R_cam_from_world`` (T, 3, 3), centre (T, 3)."""
        t = self.meta.num_frames
        arrays = {"R_cam_from_world": np.asarray(R_cam_from_world, np.float64),
                  "camera_centre_world": np.asarray(camera_centre_world, np.float64)}  # fmt: skip
        if arrays["R_cam_from_world"].shape != (t, 3, 3) or arrays["camera_centre_world"].shape != (t, 3):
            raise ValueError(f"camera poses must be R ({t},3,3) and centres ({t},3), got "
                             f"{arrays['R_cam_from_world'].shape} and {arrays['camera_centre_world'].shape}")  # fmt: skip
        _check_finite(arrays, self.root / "gt/camera.npz")
        write_npz_atomic(self.root / "gt" / "camera.npz", **arrays)

    def write_gt_contacts(self, **arrays: np.ndarray) -> None:
        write_npz_atomic(self.root / "gt" / "contacts.npz", **arrays)

    def finish(self) -> Path:
        write_json_atomic(self.root / "sequence.json", self.meta.to_json())
        return self.root


class IntertrackSequence:
    """A sequence on disk in ``intertrack-seq/1``. Frames load lazily."""

    def __init__(self, root: str | os.PathLike, *, validate: bool = True):
        self.root = Path(root)
        meta_path = self.root / "sequence.json"
        if not self.root.is_dir():
            raise FormatError(f"{self.root}: not a folder")
        if not meta_path.is_file():
            raise FormatError(f"{meta_path}: missing (not an intertrack sequence, or an unfinished one)")
        try:
            d = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise FormatError(f"{meta_path}: invalid JSON ({e})") from None
        self.meta = SequenceMeta.from_json(d, str(meta_path))
        if validate:
            validate_sequence(self)

    @property
    def camera(self) -> Camera:
        return self.meta.camera

    def __len__(self) -> int:
        return self.meta.num_frames

    def frame_dir(self, i: int) -> Path:
        return _frame_dir(self.root, i)

    def frame(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} outside [0, {len(self)})")
        d = self.frame_dir(i)
        full = d / "object_full_mask.png"
        depth = d / "depth.png"
        depth_m = None
        if depth.is_file():
            with Image.open(depth) as im:
                depth_m = np.asarray(im).astype(np.float32) / 1000.0
        return Frame(
            rgb=read_rgb(d / "rgb.png"),
            human_mask=read_mask(d / "human_mask.png"),
            object_mask=read_mask(d / "object_mask.png"),
            object_full_mask=read_mask(full) if full.is_file() else None,
            depth=depth_m,
        )

    def __iter__(self):
        return (self.frame(i) for i in range(len(self)))

    def masks(self, frames: Sequence[int] | range | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(object (T, H, W), human (T, H, W), object_full (T, H, W) or None) bool masks of every
        frame, or of the listed ``frames`` in that order (a window of a long sequence: only its
        files are read); only the mask files are read. ``object_full`` is None unless every frame
        read has one."""
        frames = range(len(self)) if frames is None else frames
        if len(frames) == 0 or min(frames) < 0 or max(frames) >= len(self):
            raise IndexError(f"masks: frames must be a non-empty list of indices in [0, {len(self)})")
        obj, hum, full = [], [], []
        for i in frames:
            d = self.frame_dir(i)
            obj.append(read_mask(d / "object_mask.png"))
            hum.append(read_mask(d / "human_mask.png"))
            full.append(read_mask(d / "object_full_mask.png") if (d / "object_full_mask.png").is_file() else None)
        full_arr = np.stack(full) if all(m is not None for m in full) else None
        return np.stack(obj), np.stack(hum), full_arr

    @property
    def has_gt(self) -> bool:
        return (self.root / "gt" / "human.npz").is_file() and (self.root / "gt" / "object.npz").is_file()

    def gt_human(self) -> HumanGT | None:
        p = self.root / "gt" / "human.npz"
        if not p.is_file():
            return None
        d = _load_npz(p, ("vertices", "faces", "joints"))
        params = {k[len("param_"):]: v for k, v in d.items() if k.startswith("param_")}
        return HumanGT(d["vertices"], d["faces"], d["joints"], self.meta.body_model, params)

    def gt_object(self) -> ObjectGT | None:
        p = self.root / "gt" / "object.npz"
        if not p.is_file():
            return None
        d = _load_npz(p, ("canonical_vertices", "faces", "R", "t", "scale"))
        return ObjectGT(d["canonical_vertices"], d["faces"], d["R"], d["t"], d["scale"])

    def gt_contacts(self) -> dict[str, np.ndarray] | None:
        p = self.root / "gt" / "contacts.npz"
        return _load_npz(p, ()) if p.is_file() else None

    def gt_camera(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(``R_cam_from_world`` (T, 3, 3), camera centres (T, 3)) of every frame from
        ``gt/camera.npz``; for older synthetic sequences without it, their one fixed camera from
        ``sequence.json``; None when neither is there."""
        p, t = self.root / "gt" / "camera.npz", self.meta.num_frames
        if p.is_file():
            d = _load_npz(p, ("R_cam_from_world", "camera_centre_world"))
            return d["R_cam_from_world"], d["camera_centre_world"]
        extra = self.meta.extra
        if "R_cam_from_world" in extra and "camera_centre_world" in extra:
            R, c = np.asarray(extra["R_cam_from_world"], float), np.asarray(extra["camera_centre_world"], float)
            return np.broadcast_to(R, (t, 3, 3)).copy(), np.broadcast_to(c, (t, 3)).copy()
        return None


def datasets(dataset: str | os.PathLike | Sequence[str | os.PathLike]) -> tuple[Path, ...]:
    """One dataset folder or several, as a tuple of paths (what the training commands' ``--data`` takes)."""
    return (Path(dataset),) if isinstance(dataset, (str, os.PathLike)) else tuple(Path(d) for d in dataset)


def find_sequences(dataset: str | os.PathLike | Sequence[str | os.PathLike], split: str) -> list[Path]:
    """Finished sequences (folders with ``sequence.json``) of ``dataset/<split>/``, sorted by name;
    several datasets: their lists one after the other."""
    if len(roots := datasets(dataset)) != 1:
        return [s for d in roots for s in find_sequences(d, split)]
    root = roots[0]
    if not (root / split).is_dir():
        raise FileNotFoundError(f"{root / split}: no such folder; --data must be a dataset written by `intertrack synth` "
                                f"with a {split!r} split")  # fmt: skip
    return finished_sequences(root / split)


def finished_sequences(folder: str | os.PathLike) -> list[Path]:
    """The finished sequences (subfolders with ``sequence.json``; it is written last) of ``folder``,
    sorted by name."""
    return sorted(p.parent for p in Path(folder).glob("*/sequence.json"))


def dataset_cache(dataset: str | os.PathLike | Sequence[str | os.PathLike], split: str, out: str | os.PathLike,
                  settings: dict) -> tuple[list[Path], str, bool]:  # fmt: skip
    """For a training cache ``out`` of the finished sequences of ``dataset/split`` (or of several
    datasets, see :func:`find_sequences`): (those sequences,
    a digest of their paths + ``settings``, whether ``out`` already holds a cache with that digest in
    its ``key`` array). A clear error when the split has no finished sequence."""
    import hashlib

    seqs = find_sequences(dataset, split)
    if not seqs:
        where = ", ".join(map(str, datasets(dataset)))
        raise FileNotFoundError(f"{where} ({split} split): no finished sequences (*/sequence.json)")
    key = {"split": split, "sequences": [str(s.resolve()) for s in seqs], **settings}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    out = Path(out)
    fresh = False
    if out.is_file():
        with np.load(out) as z:
            fresh = "key" in z.files and str(z["key"]) == digest
    return seqs, digest, fresh


def read_sequence(root: str | os.PathLike, *, validate: bool = True) -> IntertrackSequence:
    """Open an ``intertrack-seq/1`` folder (validated unless ``validate=False``)."""
    return IntertrackSequence(root, validate=validate)


def validate_sequence(seq: IntertrackSequence | str | os.PathLike, *, check_images: bool = True) -> None:
    """Check a sequence folder and raise :class:`FormatError` with every problem found: missing or
    extra frames, missing files, image sizes, non-binary or empty masks, and GT arrays (NaN, shapes,
    frame counts). An empty object mask is allowed (the object can be fully hidden) only where the
    frame has an ``object_full_mask``; a frame's human mask must not be empty."""
    if not isinstance(seq, IntertrackSequence):
        seq = IntertrackSequence(seq, validate=False)
    m, root = seq.meta, seq.root
    problems: list[str] = []
    frames_dir = root / "frames"
    present = sorted(p.name for p in frames_dir.iterdir() if p.is_dir()) if frames_dir.is_dir() else []
    expected = [f"{i:06d}" for i in range(m.num_frames)]
    missing = sorted(set(expected) - set(present))
    extra = sorted(set(present) - set(expected))
    if missing:
        problems.append(f"{frames_dir}: missing frame folder(s) {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''} (num_frames={m.num_frames})")
    if extra:
        problems.append(f"{frames_dir}: frame folder(s) beyond num_frames={m.num_frames}: {', '.join(extra[:5])}")
    if check_images:
        for name in sorted(set(expected) & set(present)):
            d = frames_dir / name
            for f in FRAME_FILES:
                p = d / f
                if not p.is_file():
                    problems.append(f"{p}: missing")
                    continue
                try:
                    with Image.open(p) as im:
                        size = im.size
                except OSError as e:
                    problems.append(f"{p}: unreadable ({e})")
                    continue
                if size != (m.width, m.height):
                    problems.append(f"{p}: size {size[0]}x{size[1]} differs from sequence.json {m.width}x{m.height}")
                    continue
                if f.endswith("mask.png"):
                    try:
                        mask = read_mask(p)
                    except FormatError as e:
                        problems.append(str(e))
                        continue
                    if not mask.any():
                        full = d / "object_full_mask.png"
                        if f == "human_mask.png" or not full.is_file():
                            problems.append(f"{p}: mask is empty")
            if len(problems) > 20:
                break
    for getter, name in [(seq.gt_human, "human"), (seq.gt_object, "object")]:
        try:
            gt = getter()
        except FormatError as e:
            problems.append(str(e))
            continue
        if gt is None:
            continue
        if name == "human":
            if gt.vertices.shape[0] != m.num_frames or gt.vertices.ndim != 3:
                problems.append(f"{root}/gt/human.npz: vertices {gt.vertices.shape}, expected ({m.num_frames}, V, 3)")
            elif gt.faces.size and gt.faces.max() >= gt.vertices.shape[1]:
                problems.append(f"{root}/gt/human.npz: faces index past the {gt.vertices.shape[1]} vertices")
        else:
            t = m.num_frames
            if gt.R.shape != (t, 3, 3) or gt.t.shape != (t, 3) or gt.scale.shape != (t,):
                problems.append(f"{root}/gt/object.npz: R {gt.R.shape}, t {gt.t.shape}, scale {gt.scale.shape}; expected ({t},3,3), ({t},3), ({t},)")
            elif not np.allclose(np.einsum("tij,tkj->tik", gt.R, gt.R), np.eye(3), atol=1e-3):
                problems.append(f"{root}/gt/object.npz: R is not a rotation in every frame")
    if (root / "gt" / "camera.npz").is_file():
        try:
            R, c = seq.gt_camera()
        except FormatError as e:
            problems.append(str(e))
        else:
            t = m.num_frames
            if R.shape != (t, 3, 3) or c.shape != (t, 3):
                problems.append(f"{root}/gt/camera.npz: R_cam_from_world {R.shape}, camera_centre_world {c.shape}; expected ({t},3,3), ({t},3)")
            elif not np.allclose(np.einsum("tij,tkj->tik", R, R), np.eye(3), atol=1e-6):
                problems.append(f"{root}/gt/camera.npz: R_cam_from_world is not a rotation in every frame")
    if problems:
        raise FormatError(f"{root}: invalid intertrack sequence:\n  - " + "\n  - ".join(problems))
