"""Square crops of frames and the intrinsics that go with them.

A crop is a box ``(x0, y0, x1, y1)`` in pixel coordinates of the full frame (pixel ``i`` covers
``[i - 0.5, i + 0.5]``, so a box may start or end at half pixels and may extend past the frame;
outside pixels read as zero). Resizing the box to ``size x size`` gives the crop camera
``K_crop = crop_intrinsics(K, box, size)``: a camera-space point projects with ``K_crop`` to the
crop pixel at which :func:`crop_image` shows it.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

__all__ = ["crop_image", "crop_intrinsics", "crop_to_frame", "mask_box", "square_box"]


def mask_box(mask: np.ndarray, *, min_pixels: int = 1) -> tuple[float, float, float, float] | None:
    """Tight box ``(x0, y0, x1, y1)`` (pixel edges) of the nonzero pixels of ``mask`` (H, W), or
    None when fewer than ``min_pixels`` are set."""
    m = np.asarray(mask) > 0
    if m.sum() < min_pixels:
        return None
    ys, xs = np.nonzero(m)
    return float(xs.min()) - 0.5, float(ys.min()) - 0.5, float(xs.max()) + 0.5, float(ys.max()) + 0.5


def square_box(box: tuple[float, float, float, float], *, scale: float = 1.5,
               min_size: float = 16.0) -> tuple[float, float, float, float]:  # fmt: skip
    """The square of side ``scale x max(w, h)`` (at least ``min_size``) centred on ``box``."""
    x0, y0, x1, y1 = box
    side = max(scale * max(x1 - x0, y1 - y0), min_size)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2


def crop_intrinsics(K: Float[np.ndarray, "3 3"], box: tuple[float, float, float, float], size: int) -> np.ndarray:
    """Intrinsics of the ``size x size`` image made from ``box`` of a frame with intrinsics ``K``."""
    x0, y0, x1, y1 = box
    sx, sy = size / (x1 - x0), size / (y1 - y0)
    # frame pixel coordinate u maps to crop coordinate (u - x0) * sx - 0.5 (pixel centres at integers)
    A = np.array([[sx, 0.0, -x0 * sx - 0.5], [0.0, sy, -y0 * sy - 0.5], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def crop_to_frame(uv: np.ndarray, box: tuple[float, float, float, float], size: int) -> np.ndarray:
    """Frame pixel coordinates (..., 2) of crop coordinates ``uv`` (..., 2) of the ``size x size`` crop
    of ``box``: crop pixel j has its centre at (j + 0.5) / size of the box, i.e. at frame coordinate
    x0 + (j + 0.5) * width / size - 0.5 (the inverse of :func:`crop_intrinsics`' map)."""
    x0, y0, x1, y1 = box
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([x0 + (uv[..., 0] + 0.5) * (x1 - x0) / size - 0.5, y0 + (uv[..., 1] + 0.5) * (y1 - y0) / size - 0.5], -1)


def crop_image(image: np.ndarray, box: tuple[float, float, float, float], size: int, *, nearest: bool = False) -> np.ndarray:
    """``image`` (H, W[, C]) resampled to ``size x size`` over ``box`` (bilinear, or nearest for
    masks); pixels outside the frame are zero. Same dtype as the input."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    j = np.arange(size, dtype=np.float64)
    xs, ys = crop_to_frame(np.stack([j, j], -1), box, size).T
    src = img.astype(np.float32)
    if src.ndim == 2:
        src = src[..., None]
    if nearest:
        xi, yi = np.rint(xs).astype(int), np.rint(ys).astype(int)
        valid = (xi >= 0) & (xi < w), (yi >= 0) & (yi < h)
        out = src[np.clip(yi, 0, h - 1)][:, np.clip(xi, 0, w - 1)]
        out = out * (valid[1][:, None] & valid[0][None, :])[..., None]
    else:
        xf, yf = np.floor(xs).astype(int), np.floor(ys).astype(int)
        ax, ay = (xs - xf)[None, :, None], (ys - yf)[:, None, None]

        def tap(yy, xx):
            ok = ((yy >= 0) & (yy < h))[:, None] & ((xx >= 0) & (xx < w))[None, :]
            return src[np.clip(yy, 0, h - 1)][:, np.clip(xx, 0, w - 1)] * ok[..., None]

        out = ((1 - ay) * ((1 - ax) * tap(yf, xf) + ax * tap(yf, xf + 1))
               + ay * ((1 - ax) * tap(yf + 1, xf) + ax * tap(yf + 1, xf + 1)))  # fmt: skip
    if img.ndim == 2:
        out = out[..., 0]
    if np.issubdtype(img.dtype, np.integer):
        out = np.clip(np.rint(out), np.iinfo(img.dtype).min, np.iinfo(img.dtype).max)
    return out.astype(img.dtype)
