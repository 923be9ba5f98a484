"""The learned mask step of ``intertrack prepare``: each frame's person and object masks, as the
classical steps made them (pose model, occluder and background steps, object propagation), decided
again by the mask network (:class:`intertrack.models.masknet.MaskNet`) on a square crop around them.

The crop (:func:`crop_box`) is the box of the person mask, the object mask and the pose model's
mask (probability > 0.5), made square and grown by :attr:`MaskRefineConfig.margin` of its side on
each side; it may reach past the frame (zeros there). The crop goes to the network at
:attr:`~intertrack.models.masknet.MaskNetConfig.image_size` px (:func:`crop`), its three logits come
back to the frame's pixels by the inverse map (:func:`paste`) and each pixel takes the most likely
class. Outside the crop nothing changes (both masks are inside it by construction).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["MaskRefineConfig", "MaskRefiner", "crop", "crop_box", "crop_inputs", "paste"]


@dataclass(frozen=True)
class MaskRefineConfig:
    margin: float = 0.12
    """the square crop grown by this fraction of its side on each side."""


def crop_box(human: np.ndarray, obj: np.ndarray, prob: np.ndarray | None = None, margin: float = 0.12) -> tuple[float, float, float] | None:
    """(x0, y0, side) in pixels of the square crop around the masks (see the module docstring);
    None when all three are empty."""
    m = human | obj
    if prob is not None:
        m = m | (prob > 0.5)
    ys, xs = np.nonzero(m)
    if not len(xs):
        return None
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0, 8) * (1 + 2 * margin)
    return float((x0 + x1 - side) / 2), float((y0 + y1 - side) / 2), float(side)


def _affine(box: tuple[float, float, float], size: int) -> np.ndarray:
    """The 2x3 map from frame pixels to crop pixels (pixel centres to pixel centres)."""
    x0, y0, side = box
    s = size / side
    return np.array([[s, 0, (0.5 - x0) * s - 0.5], [0, s, (0.5 - y0) * s - 0.5]], np.float64)


def crop(image: np.ndarray, box: tuple[float, float, float], size: int) -> np.ndarray:
    """``image`` (H, W[, C]) sampled on the crop's ``size`` x ``size`` grid (bilinear, zeros outside
    the frame); a float32 array. Downscaling is prefiltered (area-like) so thin parts are not lost."""
    import cv2

    x0, y0, side = box
    scale = size / side
    h, w = image.shape[:2]
    # only the window the crop reads (and a blur's reach around it)
    pad = 2 + (int(np.ceil(1.5 / scale)) if scale < 0.75 else 0)
    c0, r0 = min(w, max(0, int(np.floor(x0)) - pad)), min(h, max(0, int(np.floor(y0)) - pad))
    c1, r1 = max(c0, min(w, int(np.ceil(x0 + side)) + pad)), max(r0, min(h, int(np.ceil(y0 + side)) + pad))
    img = np.asarray(image[r0:r1, c0:c1], np.float32)
    if img.size == 0:
        return np.zeros((size, size, *image.shape[2:]), np.float32)
    if scale < 0.75:  # blur to about the crop's pixel before sampling
        img = cv2.GaussianBlur(img, (0, 0), 0.5 / scale, borderType=cv2.BORDER_REPLICATE)
    return cv2.warpAffine(img, _affine((x0 - c0, y0 - r0, side), size), (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip


def crop_inputs(rgb: np.ndarray, prob: np.ndarray, human: np.ndarray, obj: np.ndarray, box: tuple[float, float, float],
                size: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The network's inputs from the crop ``box`` of a frame: RGB (S, S, 3) in [0, 255] and the
    probability, person and object masks (3, S, S) in [0, 1], float32 (training stores them as
    uint8, :func:`intertrack.prepare.masks_train.crop_frame`)."""
    return crop(rgb, box, size), np.stack([crop(np.asarray(a, np.float32), box, size) for a in (prob, human, obj)])


def paste(logits: np.ndarray, box: tuple[float, float, float], shape: tuple[int, int]) -> tuple[np.ndarray, tuple[slice, slice]]:
    """The crop's (C, S, S) ``logits`` on the frame's pixels inside the crop: ((C, h, w) float32, the
    (rows, cols) slices of the frame they cover)."""
    import cv2

    h, w = shape
    x0, y0, side = box
    c0, r0 = max(0, int(np.floor(x0))), max(0, int(np.floor(y0)))
    c1, r1 = min(w, int(np.ceil(x0 + side))), min(h, int(np.ceil(y0 + side)))
    size = logits.shape[-1]
    a = _affine(box, size)
    a[:, 2] += a[:, :2] @ np.array([c0, r0], np.float64)  # the window's pixel (0, 0) is the frame's (c0, r0)
    out = np.stack([cv2.warpAffine(np.ascontiguousarray(ch, np.float32), a, (c1 - c0, r1 - r0),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
                    for ch in logits])  # fmt: skip
    return out, (slice(r0, r1), slice(c0, c1))


class MaskRefiner:
    """The mask network with its weights (a file written by ``intertrack train masks``; none is
    packaged, see docs/own-videos.md), on the CPU. ``refiner(rgb, prob, human, obj) -> (human, obj)``."""

    def __init__(self, weights: str | Path, config: MaskRefineConfig | None = None):
        import torch

        from intertrack.models.masknet import MaskNet, MaskNetConfig
        from intertrack.models.weights import file_id, load_state

        self.path = Path(weights)
        state, meta = load_state(self.path)
        self.id = file_id(self.path)
        self.net = MaskNet(MaskNetConfig.from_dict(meta.get("net", {}))).eval()
        self.net.load_state_dict(state)
        # the crop the network was trained on (its training settings are in the header)
        self.cfg = config or MaskRefineConfig(margin=float(meta.get("data", {}).get("margin", MaskRefineConfig.margin)))
        self.size = self.net.cfg.image_size
        self._torch = torch

    def logits(self, rgb: np.ndarray, prob: np.ndarray, human: np.ndarray, obj: np.ndarray,
               box: tuple[float, float, float]) -> np.ndarray:  # fmt: skip
        """(3, S, S) logits of the crop ``box`` of a frame (``rgb`` uint8, ``prob`` in [0, 1])."""
        torch, s = self._torch, self.size
        x, (p, hm, om) = crop_inputs(rgb, prob, human, obj, box, s)
        with torch.no_grad():
            t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))[None]  # noqa: E731
            out = self.net(t(x.transpose(2, 0, 1) / 255.0), t(p), t(hm), t(om))
        return out[0].numpy()

    def __call__(self, rgb: np.ndarray, prob: np.ndarray, human: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The person and object masks (H, W) bool of frame ``rgb`` (H, W, 3) uint8 from the pose
        model's probability ``prob`` (H, W) in [0, 1] and the classical masks ``human``, ``obj``."""
        human, obj = np.asarray(human, bool), np.asarray(obj, bool)
        box = crop_box(human, obj, prob, self.cfg.margin)
        if box is None:
            return human, obj
        lg, (rows, cols) = paste(self.logits(rgb, prob, human, obj, box), box, human.shape)
        cls = lg.argmax(0)
        new_h, new_o = np.zeros_like(human), np.zeros_like(obj)
        new_h[rows, cols], new_o[rows, cols] = cls == 1, cls == 2
        return new_h, new_o
