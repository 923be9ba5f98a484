"""A camera sensor model for the synthetic renders: what a real RGB(-D) camera does to the image
between the scene and the file (the renders come out perfect otherwise).

Per sequence (:meth:`SensorModel.random`): exposure, a white-balance error (gains on the linear
channels), optical blur (Gaussian, sigma 0-1 px), vignetting, shot and read noise, JPEG quality.
Per frame (:meth:`SensorModel.apply`), in this order, in linear light (the piecewise sRGB curve):
exposure and vignetting, blur, noise (shot noise of variance ``signal / full_well``, read noise of
``read_sigma``, drawn from the given generator, so the same generator state gives the same
frame), white balance, clipping, sRGB encoding, JPEG round-trip in memory (PIL). Only the RGB is
touched: the masks and depth stay ground truth.
"""

from __future__ import annotations

import functools
import io
from dataclasses import dataclass

import numpy as np

__all__ = ["SensorModel", "linear_to_srgb", "srgb_to_linear", "standard_normal"]

_LUT_BITS = 16


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] -> linear (the piecewise IEC 61966-2-1 curve)."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB."""
    x = np.clip(np.asarray(x, np.float64), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


_DECODE = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)
_ENCODE = np.round(linear_to_srgb(np.arange(2**_LUT_BITS) / (2**_LUT_BITS - 1)) * 255).astype(np.uint8)


def _gauss_lut() -> np.ndarray:
    from scipy.special import ndtri

    return ndtri((np.arange(2**16) + 0.5) / 2**16).astype(np.float32)


_GAUSS = _gauss_lut()
"""Standard normal quantiles of the 65,536 uint16 values: a normal draw from two random bytes
(exact to 16 bits, tails cut at 4.3 sigma), several times faster than ``standard_normal``."""


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """float32 standard normal noise of ``shape`` from ``rng`` (see :data:`_GAUSS`)."""
    n = int(np.prod(shape))
    return _GAUSS[np.frombuffer(rng.bytes(2 * n), np.uint16)].reshape(shape)


def _blur(lin: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of (H, W, C) over H and W (3-sigma kernel, edges repeated)."""
    from scipy import ndimage

    return ndimage.gaussian_filter(lin, (sigma, sigma, 0), mode="nearest", truncate=3.0)


def _encode(lin: np.ndarray, gains: tuple[float, float, float] | None = None) -> np.ndarray:
    """Linear (H, W, 3) -> sRGB uint8 through the 16-bit LUT, after per-channel ``gains`` (folded
    into the LUT index: one pass for the white balance and the encoding)."""
    scale = np.float32(2**_LUT_BITS - 1) * (np.float32(1.0) if gains is None else np.asarray(gains, np.float32))
    idx = np.clip(lin * scale + np.float32(0.5), 0, 2**_LUT_BITS - 1).astype(np.uint16)
    return _ENCODE[idx]


@functools.lru_cache(maxsize=16)
def _gain_map(h: int, w: int, exposure: float, vignetting: float) -> np.ndarray:
    """(H, W, 1) float32 exposure x vignetting gain (``1 - vignetting * r**2``, r = 1 at a corner),
    made once per camera and image size."""
    y = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / ((h - 1) / 2 if h > 1 else 1)
    x = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / ((w - 1) / 2 if w > 1 else 1)
    r2 = (x[None] ** 2 + y[:, None] ** 2) / 2
    g = np.float32(exposure) * (1 - vignetting * r2).astype(np.float32)
    g.flags.writeable = False
    return g[..., None]


@dataclass(frozen=True)
class SensorModel:
    """One camera's settings for a sequence (see the module doc)."""

    exposure: float = 1.0
    """gain on the linear signal."""
    wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """linear R, G, B gains (a white-balance error)."""
    full_well: float | None = None
    """signal (linear, 1 = white) to shot-noise variance ratio: variance = signal / full_well
    (photo-electrons at white); None: no shot noise."""
    read_sigma: float = 0.0
    """standard deviation of the read noise (linear)."""
    blur_sigma: float = 0.0
    """Gaussian blur in pixels."""
    vignetting: float = 0.0
    """relative fall-off at the image corners: gain ``1 - vignetting * r**2`` (r = 1 at a corner)."""
    jpeg_quality: int | None = None
    """JPEG round-trip quality (None: none)."""

    @classmethod
    def identity(cls) -> SensorModel:
        return cls()

    @classmethod
    def random(cls, rng: np.random.Generator) -> SensorModel:
        """Settings of a consumer RGB(-D) camera (Kinect-like): exposure 0.75-1.3x, colour cast up to
        ~10 %, 300-3000 electrons at white, read noise 0.1-1 % of white, blur 0-1 px, vignetting
        0-30 %, JPEG quality 75-95."""
        t, g = rng.uniform(-0.1, 0.1), rng.uniform(-0.04, 0.04)  # warm/cool and green/magenta casts
        gains = np.array([1 + t, 1 + g, 1 - t])
        gains = gains / gains.mean()
        return cls(
            exposure=float(np.exp(rng.uniform(np.log(0.75), np.log(1.3)))),
            wb_gains=tuple(float(x) for x in gains),
            full_well=float(np.exp(rng.uniform(np.log(300), np.log(3000)))),
            read_sigma=float(np.exp(rng.uniform(np.log(0.001), np.log(0.01)))),
            blur_sigma=float(rng.uniform(0.0, 1.0)),
            vignetting=float(rng.uniform(0.0, 0.3)),
            jpeg_quality=int(rng.integers(75, 96)),
        )

    def apply(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 sRGB -> (H, W, 3) uint8 as this camera would record it; the noise is drawn
        from ``rng``. Identity settings return the image unchanged."""
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
        h, w = img.shape[:2]
        lin = _DECODE[img]  # (H, W, 3) float32
        if self.vignetting:
            lin = lin * _gain_map(h, w, float(self.exposure), float(self.vignetting))
        elif self.exposure != 1:
            lin = lin * np.float32(self.exposure)
        if self.blur_sigma > 0.05:
            lin = _blur(lin, self.blur_sigma)
        if self.full_well or self.read_sigma:
            var = np.float32(self.read_sigma**2)
            if self.full_well:
                var = np.clip(lin, 0, None) * np.float32(1 / self.full_well) + var
            lin = lin + np.sqrt(var) * standard_normal(rng, lin.shape)
        out = _encode(lin, None if self.wb_gains == (1.0, 1.0, 1.0) else self.wb_gains)  # white balance, clip, sRGB
        if self.jpeg_quality is not None:
            from PIL import Image

            buf = io.BytesIO()
            Image.fromarray(out).save(buf, format="JPEG", quality=int(self.jpeg_quality))
            buf.seek(0)
            out = np.asarray(Image.open(buf).convert("RGB"))
        return out
