"""Contact sheets and GIFs of a sequence: frames with the visible human (red), visible object
(green) and the outline of the full object mask (blue)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from intertrack.data.sequence import read_sequence

__all__ = ["overlay", "preview_sequence"]


def overlay(rgb: np.ndarray, human: np.ndarray, obj: np.ndarray, full: np.ndarray | None) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    out[human] = 0.55 * out[human] + 0.45 * np.array([255, 40, 40])
    out[obj] = 0.55 * out[obj] + 0.45 * np.array([40, 255, 40])
    if full is not None:
        edge = full & ~ndimage.binary_erosion(full)
        out[edge] = [40, 80, 255]
    return out.astype(np.uint8)


def preview_sequence(seq: str | os.PathLike, out: str | os.PathLike | None = None, *, num: int = 8) -> tuple[Path, Path]:
    """Write ``<out>/preview.png`` (``num`` frames: RGB above, overlay below) and ``preview.gif``
    (every frame, overlaid) for a sequence; ``out`` defaults to the sequence folder."""
    s = read_sequence(seq)
    dest = Path(out) if out else s.root
    dest.mkdir(parents=True, exist_ok=True)
    idx = np.linspace(0, len(s) - 1, min(num, len(s))).round().astype(int)
    frames = {i: s.frame(int(i)) for i in sorted(set(idx.tolist()) | set(range(len(s))))}
    top = np.concatenate([frames[i].rgb for i in idx], 1)
    bottom = np.concatenate([overlay(frames[i].rgb, frames[i].human_mask, frames[i].object_mask, frames[i].object_full_mask) for i in idx], 1)
    png = dest / "preview.png"
    Image.fromarray(np.concatenate([top, bottom], 0)).save(png)
    gif = dest / "preview.gif"
    imgs = [Image.fromarray(overlay(f.rgb, f.human_mask, f.object_mask, f.object_full_mask)) for f in frames.values()]
    imgs[0].save(gif, save_all=True, append_images=imgs[1:], duration=int(1000 / s.meta.fps), loop=0)
    return png, gif
