"""Frames of a clip for ``intertrack prepare``: a video file, a folder of images or a glob
pattern (``"shots/*.jpg"``), read one frame at a time, with the processing size (long side at
most ``max_side``) and the resizing between it and full size."""

from __future__ import annotations

import glob
import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from intertrack.data.files import FormatError, read_rgb
from intertrack.data.video import IMAGE_EXTS, VIDEO_EXTS

__all__ = ["FrameSource", "processing_size", "resize_mask", "resize_prob", "resize_rgb"]

log = logging.getLogger(__name__)


def processing_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(w, h) with the long side at most ``max_side`` (never upscaled), aspect kept."""
    s = min(1.0, max_side / max(width, height))
    return max(1, round(width * s)), max(1, round(height * s))


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (rgb.shape[1], rgb.shape[0]) == size:
        return rgb
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def resize_prob(prob: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A float/uint8 map resized bilinearly to ``size`` (w, h)."""
    import cv2

    if (prob.shape[1], prob.shape[0]) == size:
        return prob
    return cv2.resize(prob, size, interpolation=cv2.INTER_LINEAR)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A boolean mask resized to ``size`` (w, h): bilinear on 0/1, then thresholded at 0.5, so edges
    stay smooth when upsampled."""
    if (mask.shape[1], mask.shape[0]) == size:
        return mask.astype(bool)
    return resize_prob(mask.astype(np.float32), size) >= 0.5


class FrameSource:
    """Frames of ``path``: a video file (decoded by ffmpeg through imageio, rotation metadata
    applied), a folder of images (sorted by name) or a glob pattern. ``len()`` is exact for
    images and an estimate (duration x fps) for videos until they are read to the end."""

    def __init__(self, path: str | os.PathLike, *, fps: float | None = None):
        self.path = Path(path)
        self.files: list[Path] = []
        spec = str(path)
        if any(c in spec for c in "*?[") and not self.path.exists():
            self.files = sorted(Path(p) for p in glob.glob(spec) if Path(p).suffix.lower() in IMAGE_EXTS)
            if not self.files:
                raise FormatError(f"{spec}: the pattern matches no images ({', '.join(IMAGE_EXTS)})")
        elif self.path.is_dir():
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_EXTS)
            if not self.files:
                raise FormatError(f"{self.path}: no frame images ({', '.join(IMAGE_EXTS)}) in this folder")
        elif not self.path.is_file():
            raise FormatError(f"{self.path}: no such video file, frame folder or image pattern")
        elif self.path.suffix.lower() not in VIDEO_EXTS:
            raise FormatError(f"{self.path}: not a video ({', '.join(VIDEO_EXTS)}), a frame folder or an image pattern")
        if self.files:
            with Image.open(self.files[0]) as im:
                self.width, self.height = im.size
            self.fps = float(fps or 30.0)
            self._count = len(self.files)
            self.exact_count = True
            return
        import imageio.v3 as iio

        try:
            meta = iio.immeta(self.path)
            first = next(iter(iio.imiter(self.path)))
        except StopIteration:
            raise FormatError(f"{self.path}: the video has no frames") from None
        except Exception as e:  # imageio/ffmpeg raise plugin-specific errors
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            raise FormatError(f"{self.path}: cannot decode this video ({msg}); re-encode it (e.g. "
                              "`ffmpeg -i IN -c:v libx264 -pix_fmt yuv420p OUT.mp4`) or give a folder of frames") from None  # fmt: skip
        self.height, self.width = np.asarray(first).shape[:2]
        self.fps = float(fps or meta.get("fps") or 30.0)
        duration = meta.get("duration")
        n = meta.get("nframes")
        if isinstance(n, (int, float)) and math.isfinite(n) and n > 0:
            self._count = int(n)
        elif duration:
            self._count = max(1, round(float(duration) * self.fps))
        else:
            self._count = 0
        self.exact_count = False

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[np.ndarray]:
        """(H, W, 3) uint8 frames, all of the first frame's size."""
        if self.files:
            for f in self.files:
                rgb = read_rgb(f)
                if rgb.shape[:2] != (self.height, self.width):
                    raise FormatError(f"{f}: size {rgb.shape[1]}x{rgb.shape[0]} differs from the first frame's {self.width}x{self.height}")
                yield rgb
            return
        import imageio.v3 as iio

        n = 0
        try:
            for f in iio.imiter(self.path):
                rgb = np.asarray(f)[..., :3]
                if rgb.ndim == 2:
                    rgb = np.repeat(rgb[..., None], 3, axis=2)
                n += 1
                yield np.ascontiguousarray(rgb, dtype=np.uint8)
        except Exception as e:
            if isinstance(e, (FormatError, GeneratorExit)):
                raise
            raise FormatError(f"{self.path}: decoding stopped at frame {n} ({e}); re-encode the video or give a folder of frames") from None
        self._count = n
        self.exact_count = True
