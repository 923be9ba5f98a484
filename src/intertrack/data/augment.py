"""Training-time augmentation that makes synthetic frames look like real ones (numpy, scipy, PIL).

Synthetic masks are exact renders; real ones are not. BEHAVE's person mask is a segmentation
network's output and its object mask a render of the fitted template, both stored as JPEGs.
:func:`augment_masks` makes the perfect masks imperfect in those ways: edges moved in or out by
1-5 px, boundary jitter (a warp by smooth low-frequency noise), small holes, cut-outs where
something would occlude, a JPEG round-trip then a threshold; the two masks stay disjoint.
:func:`augment_image` is photometric jitter (brightness, contrast, saturation, hue), a Gaussian
blur on half the images (as HDM's ``aug_blur``) and pixel noise.

Every random choice comes from the ``rng`` passed in, so a generator state gives one result;
``strength`` scales how often and how much (0: the inputs unchanged).
"""

from __future__ import annotations

import io

import numpy as np

__all__ = ["augment_image", "augment_masks", "erode_dilate", "jitter_boundary", "jpeg_roundtrip_mask"]


def erode_dilate(mask: np.ndarray, radius: float) -> np.ndarray:
    """``mask`` grown by ``radius`` px (> 0) or shrunk by ``-radius`` (< 0), by Euclidean distance."""
    from scipy import ndimage

    m = np.asarray(mask, bool)
    if radius == 0 or not m.any():
        return m.copy()
    if radius > 0:
        return ndimage.distance_transform_edt(~m) <= radius
    return ndimage.distance_transform_edt(m) > -radius


def _smooth_field(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """(2, H, W) smooth random field, unit std per component, ``cells`` control points across."""
    from PIL import Image

    gh, gw = (max(2, round(cells * n / max(h, w)) + 1) for n in (h, w))
    g = rng.standard_normal((2, gh, gw)).astype(np.float32)
    return np.stack([np.asarray(Image.fromarray(c, mode="F").resize((w, h), Image.BILINEAR)) for c in g])


def jitter_boundary(masks: list[np.ndarray], rng: np.random.Generator, amplitude: float, cells: int = 8) -> list[np.ndarray]:
    """Warp ``masks`` (same shape) by one smooth displacement field of ``amplitude`` px (std)."""
    h, w = masks[0].shape
    f = _smooth_field(rng, h, w, cells) * amplitude
    yy, xx = np.mgrid[0:h, 0:w]
    ys = np.clip(np.round(yy + f[0]), 0, h - 1).astype(np.intp)
    xs = np.clip(np.round(xx + f[1]), 0, w - 1).astype(np.intp)
    return [np.asarray(m, bool)[ys, xs] for m in masks]


def jpeg_roundtrip_mask(mask: np.ndarray, quality: int) -> np.ndarray:
    """``mask`` saved as a greyscale JPEG of ``quality``, read back and thresholded at 128."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(mask, bool).astype(np.uint8) * 255).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("L")) >= 128


def _blobs(rng: np.random.Generator, shape: tuple[int, int], centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Union of ellipses (random aspect) at ``centres`` (K, 2) (row, col) with ``radii`` (K,)."""
    h, w = shape
    out = np.zeros(shape, bool)
    for (cy, cx), r in zip(centres, radii, strict=False):
        a, b = r * rng.uniform(0.6, 1.4), r * rng.uniform(0.6, 1.4)
        y0, y1 = int(max(0, cy - b - 1)), int(min(h, cy + b + 2))
        x0, x1 = int(max(0, cx - a - 1)), int(min(w, cx + a + 2))
        yy, xx = np.mgrid[y0:y1, x0:x1]
        out[y0:y1, x0:x1] |= ((yy - cy) / b) ** 2 + ((xx - cx) / a) ** 2 <= 1
    return out


def augment_masks(human: np.ndarray, obj: np.ndarray, rng: np.random.Generator, *,
                  strength: float = 1.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Realistic errors on the visible masks ``human`` and ``obj`` (H, W) bool: returns new disjoint
    masks (see the module doc). Each effect is applied with a probability that grows with
    ``strength`` (at 1: edges moved 70 %, jitter 50 %, holes 30 %, cut-outs 20 %, JPEG 50 %), and
    ``strength`` scales its size; 0 returns copies."""
    h0, o0 = np.asarray(human, bool), np.asarray(obj, bool)
    if h0.shape != o0.shape or h0.ndim != 2:
        raise ValueError(f"masks must be two (H, W) arrays of one shape, got {h0.shape} and {o0.shape}")
    if strength <= 0:
        return h0.copy(), o0.copy()
    s = float(strength)
    p = lambda base: rng.random() < min(1.0, base * s)  # noqa: E731
    out = [h0.copy(), o0.copy()]
    for k in range(2):  # each mask's edges in or out by 1-5 px
        if p(0.7):
            r = int(rng.integers(1, max(1, round(5 * min(s, 1.0))) + 1))
            out[k] = erode_dilate(out[k], r if rng.random() < 0.5 else -r)
    if p(0.5):
        out = jitter_boundary(out, rng, amplitude=float(rng.uniform(0.5, 2.5)) * s, cells=int(rng.integers(4, 12)))
    H, W = h0.shape
    for k in range(2):  # small holes inside
        if p(0.3) and out[k].any():
            ys, xs = np.nonzero(out[k])
            n = int(rng.integers(1, 4))
            pick = rng.integers(len(ys), size=n)
            out[k] &= ~_blobs(rng, (H, W), np.stack([ys[pick], xs[pick]], 1), rng.uniform(1, 4, n) * s)
    if p(0.2) and (out[0] | out[1]).any():  # an occluder cuts into both masks
        ys, xs = np.nonzero(out[0] | out[1])
        extent = max(ys.max() - ys.min(), xs.max() - xs.min()) + 1
        i = int(rng.integers(len(ys)))
        cut = _blobs(rng, (H, W), np.array([[ys[i], xs[i]]]), np.array([rng.uniform(0.04, 0.12) * extent * min(s, 2.0)]))
        out = [m & ~cut for m in out]
    if p(0.5):  # BEHAVE stores masks as JPEGs
        q = int(rng.integers(70, 96))
        out = [jpeg_roundtrip_mask(m, q) for m in out]
    hm, om = out
    both = hm & om
    if both.any():  # disjoint again: a pixel the object had keeps to it, the rest to the person
        om = om & ~(both & ~o0)
        hm = hm & ~om
    return hm, om


def augment_image(rgb: np.ndarray, rng: np.random.Generator, *, strength: float = 1.0,
                  blur_p: float = 0.5) -> np.ndarray:  # fmt: skip
    """Photometric jitter of (H, W, 3) uint8 ``rgb``: brightness x[1 - 0.25 s, 1 + 0.25 s], contrast
    and saturation x[1 -+ 0.3 s], hue rotation up to 0.1 s rad, a Gaussian blur (sigma 0.3-1.5 px)
    with probability ``blur_p``, Gaussian noise of std up to 4 s grey levels. ``strength`` s = 0
    returns a copy."""
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
    if strength <= 0:
        return img.copy()
    s = float(strength)
    x = img.astype(np.float32)
    m = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float32)
    yiq = x @ m.T
    t = rng.uniform(-0.1, 0.1) * s
    c, sn = np.cos(t), np.sin(t)
    sat = rng.uniform(1 - 0.3 * s, 1 + 0.3 * s)
    rot = np.array([[c, sn], [-sn, c]], np.float32) * np.float32(max(sat, 0.0))
    yiq[..., 1:] = yiq[..., 1:] @ rot
    contrast = rng.uniform(1 - 0.3 * s, 1 + 0.3 * s)
    mean_y = float(yiq[..., 0].mean())
    yiq[..., 0] = (yiq[..., 0] - mean_y) * contrast + mean_y
    yiq *= np.float32(max(rng.uniform(1 - 0.25 * s, 1 + 0.25 * s), 0.0))
    x = yiq @ np.linalg.inv(m).T.astype(np.float32)
    if rng.random() < blur_p:
        from scipy import ndimage

        sigma = rng.uniform(0.3, 1.5)
        x = ndimage.gaussian_filter(x, (sigma, sigma, 0), mode="nearest", truncate=3.0)
    x = x + rng.standard_normal(x.shape, dtype=np.float32) * np.float32(rng.uniform(0, 4) * s)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)
