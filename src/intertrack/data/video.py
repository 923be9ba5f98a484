"""Plain videos: a video file or an image folder, with human and object mask folders and intrinsics.

Masks are matched to frames by sorted file order (names need not match; counts must). Intrinsics
come from ``K`` (a 3x3 nested list, a .json/.txt/.npy file holding one, or "fx,fy,cx,cy"), or from
``fov_x_deg`` when the camera is unknown (a guess: metric outputs are then only as good as it).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
from PIL import Image

from intertrack.data.files import FormatError, read_mask, read_rgb
from intertrack.data.sequence import SequenceMeta
from intertrack.errors import UserError
from intertrack.structures.camera import Camera, validate_intrinsics
from intertrack.structures.sequence import Frame

__all__ = ["IMAGE_EXTS", "VideoSequence", "parse_intrinsics"]

log = logging.getLogger(__name__)
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".gif")


def parse_intrinsics(K: object) -> np.ndarray:
    """3x3 K from a nested list/array, a file (.json, .txt, .npy) or a string "fx,fy,cx,cy"."""
    if isinstance(K, (str, os.PathLike)) and Path(K).is_file():
        p = Path(K)
        if p.suffix == ".npy":
            val = np.load(p)
        elif p.suffix == ".json":
            d = json.loads(p.read_text())
            val = d["K"] if isinstance(d, dict) and "K" in d else d
            if isinstance(val, dict):
                val = [[val["fx"], 0, val["cx"]], [0, val["fy"], val["cy"]], [0, 0, 1]]
        else:
            val = np.loadtxt(p)
        return validate_intrinsics(val, where=str(p))
    if isinstance(K, str):
        try:
            fx, fy, cx, cy = (float(x) for x in K.split(","))
        except ValueError:
            raise UserError(f"intrinsics {K!r}: expected a file or 'fx,fy,cx,cy'") from None
        return validate_intrinsics([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    return validate_intrinsics(K)


def _images(folder: Path, what: str) -> list[Path]:
    if not folder.is_dir():
        raise FormatError(f"{folder}: {what} folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise FormatError(f"{folder}: no {what} images ({', '.join(IMAGE_EXTS)})")
    return files


class VideoSequence:
    """Frames of a video file or image folder with mask folders; the ``IntertrackSequence``
    interface without GT."""

    def __init__(
        self,
        video: str | os.PathLike,
        human_masks: str | os.PathLike,
        object_masks: str | os.PathLike,
        *,
        K: object | None = None,
        fov_x_deg: float | None = None,
        fps: float | None = None,
        category: str = "unknown",
    ):
        self.video = Path(video)
        self._frames: list[np.ndarray] | None = None
        if self.video.is_dir():
            self.image_files = _images(self.video, "frame")
            with Image.open(self.image_files[0]) as im:
                w, h = im.size
            n = len(self.image_files)
            fps = fps or 30.0
        elif self.video.is_file():
            if self.video.suffix.lower() not in VIDEO_EXTS:
                raise FormatError(f"{self.video}: not a video ({', '.join(VIDEO_EXTS)}) or an image folder")
            import imageio.v3 as iio

            try:
                self._frames = [np.asarray(f)[..., :3] for f in iio.imiter(self.video)]
                props = iio.immeta(self.video)
            except Exception as e:  # imageio raises plugin-specific errors
                raise FormatError(f"{self.video}: cannot decode ({e})") from None
            if not self._frames:
                raise FormatError(f"{self.video}: no frames")
            self.image_files = []
            h, w = self._frames[0].shape[:2]
            n = len(self._frames)
            fps = fps or float(props.get("fps", 30.0) or 30.0)
        else:
            raise FormatError(f"{self.video}: no such video file or image folder")
        self.human_mask_files = _images(Path(human_masks), "human mask")
        self.object_mask_files = _images(Path(object_masks), "object mask")
        for files, what in [(self.human_mask_files, "human masks"), (self.object_mask_files, "object masks")]:
            if len(files) != n:
                raise FormatError(f"{files[0].parent}: {len(files)} {what} for {n} frames; give one mask per frame")
        if K is not None:
            Kmat = parse_intrinsics(K)
        elif fov_x_deg is not None:
            log.warning("no intrinsics given: assuming a %.0f degree horizontal field of view", fov_x_deg)
            Kmat = Camera.from_fov(w, h, fov_x_deg).K
        else:
            raise UserError("give the camera intrinsics (K=... / --K) or a field of view guess (fov_x_deg=... / --fov)")
        self.camera = Camera(Kmat, w, h)
        self.meta = SequenceMeta(fps=float(fps), width=w, height=h, K=Kmat.tolist(), num_frames=n,
                                 category=category, object_id="unknown", body_model="none", source=f"video:{self.video}")  # fmt: skip

    def __len__(self) -> int:
        return self.meta.num_frames

    def frame(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} outside [0, {len(self)})")
        rgb = self._frames[i] if self._frames is not None else read_rgb(self.image_files[i])
        hm = read_mask(self.human_mask_files[i], strict=False)
        om = read_mask(self.object_mask_files[i], strict=False)
        h, w = self.meta.height, self.meta.width
        for a, p in [(rgb[..., 0], f"frame {i}"), (hm, self.human_mask_files[i]), (om, self.object_mask_files[i])]:
            if a.shape != (h, w):
                raise FormatError(f"{p}: size {a.shape[1]}x{a.shape[0]} differs from the video's {w}x{h}")
        return Frame(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), human_mask=hm, object_mask=om)

    def __iter__(self):
        return (self.frame(i) for i in range(len(self)))

    def gt_human(self):
        return None

    def gt_object(self):
        return None
