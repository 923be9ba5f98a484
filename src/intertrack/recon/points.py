"""``PointsSeq``: per-frame unordered human and object points, the output of a reconstruction source."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from intertrack.data.files import FormatError, write_npz_atomic

__all__ = ["PointsSeq"]


@dataclass
class PointsSeq:
    """``human_points`` (T, N, 3) and ``object_points`` (T, M, 3), camera space, metres
    (or HDM's normalised-then-mapped-back units); ``source`` names what produced them."""

    human_points: np.ndarray
    object_points: np.ndarray
    source: str
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("human_points", "object_points"):
            a = np.asarray(getattr(self, name), dtype=np.float32)
            if a.ndim != 3 or a.shape[-1] != 3:
                raise ValueError(f"PointsSeq.{name} must be (T, N, 3), got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"PointsSeq.{name} contains NaN or inf")
            setattr(self, name, a)
        if self.human_points.shape[0] != self.object_points.shape[0]:
            raise ValueError(f"{self.human_points.shape[0]} human frames but {self.object_points.shape[0]} object frames")

    def __len__(self) -> int:
        return self.human_points.shape[0]

    def scaled(self, k: float) -> PointsSeq:
        """Both point sets scaled by ``k`` about the camera centre (their projections unchanged), with
        ``info["scene_scale"]`` = ``k`` (times any earlier one)."""
        if not k > 0:
            raise ValueError(f"scale must be > 0, got {k}")
        info = {**self.info, "scene_scale": float(k) * float(self.info.get("scene_scale", 1.0))}
        return PointsSeq(self.human_points * np.float32(k), self.object_points * np.float32(k), self.source, info)

    def at_depths(self, depths) -> PointsSeq:
        """The points with each frame scaled about the camera centre from its depth ``info["depth_m"]``
        (the metric depth a learned source placed it at) to ``depths`` (T,): what the source gives
        with those depths, since HDM and the depth-map model draw their samples at unit depth and
        scale them last."""
        if "depth_m" not in self.info:
            raise ValueError(f"{self.source} points have no per-frame depth (info['depth_m']) to rescale from")
        old = np.asarray(self.info["depth_m"], np.float64)
        new = np.asarray(depths, np.float64).reshape(-1)
        if old.shape != (len(self),) or new.shape != (len(self),):
            raise ValueError(f"depths must be ({len(self)},), got {new.shape} (points' depths {old.shape})")
        if not (old > 0).all() or not (new > 0).all():
            raise ValueError("depths must be > 0")
        k = (new / old).astype(np.float32)[:, None, None]
        info = {**self.info, "depth_m": new.round(4).tolist()}
        return PointsSeq(self.human_points * k, self.object_points * k, self.source, info)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``points.npz``."""
        return {"human_points": self.human_points, "object_points": self.object_points,
                "source": np.array(self.source), "info": np.array(json.dumps(self.info))}  # fmt: skip

    @classmethod
    def from_arrays(cls, d, where: str = "points") -> PointsSeq:
        missing = [k for k in ("human_points", "object_points") if k not in d]
        if missing:
            raise FormatError(f"{where}: missing arrays {', '.join(missing)}")
        source = str(d["source"]) if "source" in d else "unknown"
        info = json.loads(str(d["info"])) if "info" in d else {}
        return cls(d["human_points"], d["object_points"], source, info)

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        write_npz_atomic(path, **self.to_arrays())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> PointsSeq:
        path = Path(path)
        if not path.is_file():
            raise FormatError(f"{path}: missing")
        with np.load(path) as d:
            return cls.from_arrays(d, str(path))


def frame_indices(frames: list[int] | None, num_frames: int) -> list[int]:
    """The frames a per-frame source reconstructs: every one of ``num_frames``, or the listed ones (in
    that order), checked to be a non-empty list of valid indices."""
    out = list(range(num_frames)) if frames is None else [int(i) for i in frames]
    if not out or min(out) < 0 or max(out) >= num_frames:
        raise ValueError(f"frames must be a non-empty list of indices in [0, {num_frames})")
    return out


def copy_nearest_valid(valid: list[int], empty: list[int], *arrays: np.ndarray) -> None:
    """Each ``empty`` row of every array (frames without mask pixels) takes the nearest ``valid`` row's
    values, in place (ties: the earlier frame)."""
    for i in empty:
        j = min(valid, key=lambda k: abs(k - i))
        for a in arrays:
            a[i] = a[j]
