"""Object visibility ratio: how much of the object the person hides in each frame.

From points (the paper's test-time ratio, official ``trainer.py sample()``): render the object
points alone with a hard z-buffer (one point per pixel, radius ~1 px) into a ``size x size`` crop
around the human+object points, count the object points that own at least one pixel, render
human + object together and count the object points that still own one; the ratio is the second
count over the first. From masks (synthetic data): visible object pixels over unoccluded ones
(:func:`visibility_from_masks`: the one definition TOPNet's training data and ``--visibility masks``
share; 0 when the object has left the frame).

Degenerate cases (documented choices):

- no object point is visible even alone (no object points, all behind the camera or outside the
  frame): 1.0, i.e. "the person hides nothing" (the official code divides 0 by 0). The object
  stage's gate then keeps the frame, whose data terms are empty or say "not in view" anyway;
- no human points: 1.0 (nothing can occlude);
- object points outside the frame (``image_size``) count as neither visible nor hidden: they are
  left out of both renders, as the official crop of the image leaves them out;
- with the object points placed first in the joint render, exact depth ties go to the object, so
  a point visible with the person is always visible alone and the ratio lies in [0, 1].
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Bool, Float
from torch import Tensor

from intertrack.ops.crop import crop_intrinsics, square_box
from intertrack.ops.splat import owned_points, zbuffer_owners

__all__ = [
    "visibility_from_masks",
    "visibility_from_points",
    "visibility_from_sequence_masks",
    "visibility_sequence",
]

_Z_EPS = 1e-6  # as ops.splat: points with z <= this are behind the camera
_CHUNK = 64  # frames per z-buffer call in visibility_sequence


def _as_points(x: object, name: str, ndim: int) -> Tensor:
    try:
        if isinstance(x, Tensor):
            t = x.detach().to("cpu", torch.float64)
        else:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected an array of numbers ({e})") from None
    want = "(N, 3)" if ndim == 2 else "(T, N, 3)"
    if t.ndim != ndim or t.shape[-1] != 3:
        raise ValueError(f"{name} must be {want}, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return t


def _as_intrinsics(K: object, t: int) -> np.ndarray:
    k = np.asarray(K, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.broadcast_to(k, (t, 3, 3)).copy()
    if k.shape != (t, 3, 3):
        raise ValueError(f"K must be (3, 3) or ({t}, 3, 3), got shape {k.shape}")
    if not np.isfinite(k).all() or (k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any():
        raise ValueError("K must be finite with positive focal lengths")
    if not np.allclose(k[:, 2], [0.0, 0.0, 1.0]):
        raise ValueError("K must have last row [0, 0, 1]")
    return k


def _as_image_size(image_size: object) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in image_size)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (W, H) of two positive ints, got {image_size!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be (W, H) of two positive ints, got {image_size!r}")
    return w, h


def _in_frame(points: Tensor, K: Tensor, w: int, h: int) -> tuple[Tensor, Tensor, Tensor]:
    """points (T, P, 3), K (T, 3, 3) -> u, v (T, P) frame pixels and in-frame mask (T, P)."""
    z = points[..., 2]
    front = z > _Z_EPS
    zs = torch.where(front, z, torch.ones_like(z))
    uvw = points @ K.transpose(-1, -2)
    u, v = uvw[..., 0] / zs, uvw[..., 1] / zs
    inside = front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    return u, v, inside


def _crop_cameras(u: Tensor, v: Tensor, inside: Tensor, K: np.ndarray, size: int, box_scale: float) -> Tensor:
    """Per frame: the crop camera (3, 3) of the square box around the in-frame points (T, 3, 3)."""
    inf = torch.tensor(np.inf, dtype=u.dtype)
    x0 = torch.where(inside, u, inf).amin(1) - 0.5
    x1 = torch.where(inside, u, -inf).amax(1) + 0.5
    y0 = torch.where(inside, v, inf).amin(1) - 0.5
    y1 = torch.where(inside, v, -inf).amax(1) + 0.5
    out = np.empty((u.shape[0], 3, 3))
    for i in range(u.shape[0]):
        if not bool(inside[i].any()):
            out[i] = K[i]  # nothing in view: any camera, nothing will be rendered
            continue
        box = square_box((float(x0[i]), float(y0[i]), float(x1[i]), float(y1[i])), scale=box_scale, min_size=4.0)
        out[i] = crop_intrinsics(K[i], box, size)
    return torch.from_numpy(out)


def visibility_sequence(
    human_points: Float[np.ndarray, "T N 3"] | Float[Tensor, "T N 3"],
    object_points: Float[np.ndarray, "T M 3"] | Float[Tensor, "T M 3"],
    K: Float[np.ndarray, "3 3"] | Float[np.ndarray, "T 3 3"],
    image_size: tuple[int, int],
    *,
    size: int = 256,
    radius_px: float = 0.96,
    box_scale: float = 1.1,
    progress: bool = False,
) -> Float[np.ndarray, " T"]:
    """Per-frame visibility ratio (T,) float32 of camera-space object points behind human points
    (see the module docstring, which also lists the degenerate cases).

    ``K`` are the frame intrinsics (pixels) of an ``image_size = (W, H)`` frame; each frame is
    rendered into the ``size x size`` crop of the square box ``box_scale`` times the box of its
    projected (in-frame) human + object points. ``radius_px`` is in crop pixels; 0.96 is the
    official 0.0075 NDC at 256 px. Not differentiable.
    """
    hum = _as_points(human_points, "human_points", 3)
    obj = _as_points(object_points, "object_points", 3)
    if hum.shape[0] != obj.shape[0]:
        raise ValueError(f"human_points has {hum.shape[0]} frames but object_points has {obj.shape[0]}")
    t, m = obj.shape[0], obj.shape[1]
    Kf = _as_intrinsics(K, t)
    w, h = _as_image_size(image_size)
    if int(size) != size or size <= 0:
        raise ValueError(f"size must be a positive int, got {size!r}")
    if not box_scale >= 1.0:
        raise ValueError(f"box_scale must be >= 1 (the crop must contain every point), got {box_scale!r}")
    out = np.ones(t, dtype=np.float32)
    if m == 0 or t == 0:
        return out
    chunks = range(0, t, _CHUNK)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc="visibility", unit="chunk")
    for s in chunks:
        pts = torch.cat([obj[s : s + _CHUNK], hum[s : s + _CHUNK]], dim=1)  # object first: ties go to it
        Kc = torch.from_numpy(np.ascontiguousarray(Kf[s : s + _CHUNK]))
        u, v, inside = _in_frame(pts, Kc, w, h)
        Kcrop = _crop_cameras(u, v, inside, Kc.numpy(), int(size), float(box_scale))
        alone = owned_points(
            zbuffer_owners(pts[:, :m], Kcrop, (size, size), radius_px=radius_px, valid=inside[:, :m]), m
        ).sum(1)
        joint = owned_points(zbuffer_owners(pts, Kcrop, (size, size), radius_px=radius_px, valid=inside), m).sum(1)
        ratio = torch.where(alone > 0, joint.double() / alone.clamp_min(1).double(), torch.ones_like(joint.double()))
        out[s : s + _CHUNK] = ratio.numpy().astype(np.float32)
    return out


def visibility_from_points(
    human_points: Float[np.ndarray, "N 3"] | Float[Tensor, "N 3"],
    object_points: Float[np.ndarray, "M 3"] | Float[Tensor, "M 3"],
    K: Float[np.ndarray, "3 3"],
    image_size: tuple[int, int],
    *,
    size: int = 256,
    radius_px: float = 0.96,
    box_scale: float = 1.1,
) -> float:
    """Visibility ratio in [0, 1] of one frame's object points behind its human points (camera
    space, metres); :func:`visibility_sequence` for one frame."""
    hum = _as_points(human_points, "human_points", 2)
    obj = _as_points(object_points, "object_points", 2)
    return float(visibility_sequence(hum[None], obj[None], K, image_size, size=size, radius_px=radius_px,
                                     box_scale=box_scale)[0])  # fmt: skip


def visibility_from_masks(
    object_mask: Bool[np.ndarray, "H W"], object_full_mask: Bool[np.ndarray, "H W"]
) -> float:
    """Visible over unoccluded object pixels, ``|visible & full| / |full|`` in [0, 1]: the share
    of the object's in-frame pixels that nothing hides (visible pixels outside the full mask, i.e.
    label noise, are not counted). The one mask definition: TOPNet's training inputs
    (:func:`intertrack.object.topnet_data.gt_visibility`) and the tracker's ``--visibility masks``
    both use it.

    An empty full mask (the object has left the frame) gives 0.0: no pixel of the object is seen,
    so the frame carries no evidence of it. That is what the ratio is used for: the object stage's
    data terms skip frames at or below ``visibility_gate`` (a frame without the object has no mask
    to fit, and HDM's points there are copied from the nearest frame with mask pixels), its
    canonical shape starts from the most visible frame (never one without the object), and TOPNet
    learns how far to trust a frame's crop from it. 1.0 ("the person hides nothing") would feed
    those frames to the data terms and could pick one for the canonical shape."""
    vis = np.asarray(object_mask)
    full = np.asarray(object_full_mask)
    if vis.ndim != 2:
        raise ValueError(f"object_mask must be (H, W), got shape {vis.shape}")
    if full.shape != vis.shape:
        raise ValueError(f"object_full_mask must have object_mask's shape {vis.shape}, got {full.shape}")
    vis, full = vis > 0, full > 0
    n = int(full.sum())
    return 0.0 if n == 0 else float((vis & full).sum()) / n


def visibility_from_sequence_masks(seq: object, *, progress: bool = False) -> Float[np.ndarray, " T"] | None:
    """Per-frame :func:`visibility_from_masks` (T,) float32 of an
    :class:`intertrack.data.sequence.IntertrackSequence`, or None when its frames have no
    ``object_full_mask`` (real data: use :func:`visibility_sequence` on reconstructed points)."""
    if not hasattr(seq, "masks"):
        raise ValueError(f"seq must be an IntertrackSequence (read_sequence), got {type(seq).__name__}")
    obj, _, full = seq.masks()  # type: ignore[attr-defined]
    if full is None:
        return None
    frames = range(len(obj))
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="visibility", unit="frame")
    return np.array([visibility_from_masks(obj[i], full[i]) for i in frames], dtype=np.float32)
