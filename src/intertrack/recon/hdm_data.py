"""HDM inputs: crops of a frame, the normalised frames they define, and the training cache.

**Crops.** Three square crops per frame, each resized to ``S x S`` with its own intrinsics ``K_crop``:
the union of the human and object mask boxes x 1.1 (stage 1 and the shared frame of stage 2), the
human box x 1.05 and the object box x 1.5 (HDM's stage-2 crops; a nearly invisible object falls back to
the union box). RGB is zeroed outside the union of the two masks (HDM removes the background too).

**Frames (camera space, and the one assumption that makes it metric).** Projection cannot tell a scene
from the same scene scaled about the camera centre, so the networks work in the *unit-depth* frame: the
camera-space scene divided by its depth ``d`` (the mean ``z`` of the human + object surface). There the
union crop defines the normalised frame ``centre = K_crop^-1 (c, c, 1)`` (the crop centre's ray at
``z = 1``, ``c = (S - 1) / 2``) and ``radius = S / (2 f_crop)`` (half the crop at ``z = 1``), and
network coordinates are ``x = (p / d - centre) / (2 radius / 7)``. Every quantity is computable from the
masks and ``K``, so a prediction ``x`` gives unit-depth points exactly; the only unknown is ``d``.
``d`` comes from a learned scale head: it regresses ``log(d * radius)``, the metric half-size of the crop
at the interaction's depth, from the image (people and objects have typical sizes; the synthetic
bodies' heights vary as in the body model's prior). So the output is metric up to that learned size
prior; with a GT depth (``depth = "gt"``) the points are placed as HDM's BEHAVE numbers are (GT centre
and radius).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from intertrack.data.files import FormatError, atomic_path, read_mask, read_rgb
from intertrack.data.sequence import IntertrackSequence, dataset_cache, read_sequence
from intertrack.models.hdm import View
from intertrack.ops.crop import crop_image, crop_intrinsics, mask_box, square_box
from intertrack.ops.mesh import sample_surface

__all__ = ["CROP_SCALES", "FrameViews", "HDMCache", "build_cache", "frame_views", "masks_to_view", "read_frame_views",
           "unit_frame", "views_to_torch"]  # fmt: skip

CROP_SCALES = {"union": 1.1, "human": 1.05, "object": 1.5}
VIEWS = ("union", "human", "object")
MIN_OBJECT_PIXELS = 30
CACHE_VERSION = 2  # 2: masks as bits, transforms computed per batch
GT_POINTS = 2048  # cached surface samples per part and frame


@dataclass
class FrameViews:
    """The three crops of one frame: ``image`` (3, S, S, 3) uint8 (background removed), ``masks`` and
    ``dist`` (3, 2, S, S) uint8 (human, object; distance transforms x 255), ``K`` (3, 3, 3)."""

    image: np.ndarray
    masks: np.ndarray
    dist: np.ndarray
    K: np.ndarray


def _crop_aa(image: np.ndarray, box, size: int) -> np.ndarray:
    """Anti-aliased bilinear crop (2x supersampling), float32."""
    big = crop_image(image.astype(np.float32), box, size * 2)
    return big.reshape(size, 2, size, 2, *big.shape[2:]).mean(axis=(1, 3))


def _distance(mask: np.ndarray) -> np.ndarray:
    """Distance to the mask (0 inside) as a fraction of half the crop, clipped to [0, 1], x 255."""
    s = mask.shape[0]
    if not mask.any():
        return np.full(mask.shape, 255, np.uint8)
    d = distance_transform_edt(~mask) / (s / 2)
    return np.rint(np.clip(d, 0, 1) * 255).astype(np.uint8)


def masks_to_view(image: np.ndarray, masks: np.ndarray, K: np.ndarray,
                  augment: Callable[[np.ndarray], np.ndarray] | None = None) -> View:  # fmt: skip
    """:func:`views_to_torch` of crops whose distance transforms are made here from ``masks`` (B, 2,
    S, S), after ``augment`` when given: a function of the (B, 2, S, S) bool masks returning new ones
    (training's mask augmentation), with the image re-masked by them (pixels a mask gains take the
    removed background's value, 0)."""
    old = np.asarray(masks) > 0
    m = old if augment is None else augment(old)
    dist = np.stack([np.stack([_distance(x[0]), _distance(x[1])]) for x in m])
    view = views_to_torch(image, m.astype(np.uint8), dist, K)
    if augment is not None:
        view = dataclasses.replace(view, image=view.image * torch.as_tensor(old.any(1, keepdims=True)))
    return view


def crop_boxes(human_mask: np.ndarray, object_mask: np.ndarray) -> dict[str, tuple[float, float, float, float]]:
    """The three crop boxes of a frame (frame pixels)."""
    union = mask_box(human_mask | object_mask)
    if union is None:
        raise ValueError("the frame has neither human nor object pixels")
    boxes = {"union": square_box(union, scale=CROP_SCALES["union"])}
    hb = mask_box(human_mask)
    ob = mask_box(object_mask, min_pixels=MIN_OBJECT_PIXELS)
    boxes["human"] = square_box(hb, scale=CROP_SCALES["human"]) if hb is not None else boxes["union"]
    boxes["object"] = square_box(ob, scale=CROP_SCALES["object"]) if ob is not None else boxes["union"]
    return boxes


def frame_views(rgb: np.ndarray, human_mask: np.ndarray, object_mask: np.ndarray, K: np.ndarray, size: int) -> FrameViews:
    """Crops of one frame (RGB (H, W, 3) uint8, bool masks (H, W), intrinsics (3, 3))."""
    boxes = crop_boxes(human_mask, object_mask)
    fg = (human_mask | object_mask).astype(np.float32)
    imgs, masks, dists, Ks = [], [], [], []
    for name in VIEWS:
        box = boxes[name]
        m = np.stack([crop_image(human_mask.astype(np.uint8), box, size, nearest=True),
                      crop_image(object_mask.astype(np.uint8), box, size, nearest=True)]) > 0  # fmt: skip
        alpha = _crop_aa(fg, box, size)[..., None]
        img = _crop_aa(rgb, box, size) * np.clip(alpha, 0, 1)
        imgs.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
        masks.append(m.astype(np.uint8))
        dists.append(np.stack([_distance(m[0]), _distance(m[1])]))
        Ks.append(crop_intrinsics(K, box, size))
    return FrameViews(np.stack(imgs), np.stack(masks), np.stack(dists), np.stack(Ks).astype(np.float32))


def read_frame_views(seq: IntertrackSequence, i: int, size: int) -> FrameViews | None:
    """:func:`frame_views` of frame ``i`` of ``seq`` (only its RGB and its two masks are read), or
    None when the frame has no human or object pixel."""
    d = seq.frame_dir(i)
    hm, om = read_mask(d / "human_mask.png"), read_mask(d / "object_mask.png")
    if not (hm | om).any():
        return None
    return frame_views(read_rgb(d / "rgb.png"), hm, om, np.asarray(seq.meta.K, dtype=np.float64), size)


def unit_frame(K_crop: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(centre (B, 3), radius (B,)) of the normalised frame of crops with intrinsics (B, 3, 3), at z = 1."""
    c = (size - 1) / 2
    pix = torch.tensor([c, c, 1.0], dtype=K_crop.dtype)
    centre = torch.linalg.solve(K_crop, pix.expand(K_crop.shape[0], 3)[..., None])[..., 0]
    centre = centre / centre[:, 2:]
    radius = size / (K_crop[:, 0, 0] + K_crop[:, 1, 1])
    return centre, radius


def views_to_torch(image: np.ndarray, masks: np.ndarray, dist: np.ndarray, K: np.ndarray) -> View:
    """A batch of one kind of crop (B, S, S, 3) / (B, 2, S, S) / (B, 2, S, S) / (B, 3, 3) as a
    :class:`View` in the union frame (part views get their own centre and radius later)."""
    Kt = torch.as_tensor(K, dtype=torch.float32)
    centre, radius = unit_frame(Kt, image.shape[1])
    m = torch.as_tensor(masks).float()
    # the network's image range is [-1, 1] with the removed background at 0 (as training always had it)
    img = (torch.as_tensor(image).permute(0, 3, 1, 2).float() / 127.5 - 1) * m.amax(1, keepdim=True)
    return View(img, m, torch.as_tensor(dist).float() / 255, Kt, centre, radius)


def _gt_samples(seq: IntertrackSequence, frames: np.ndarray, n: int, g: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    gh, go = seq.gt_human(), seq.gt_object()
    if gh is None or go is None:
        raise FormatError(f"{seq.root}: training HDM needs gt/human.npz and gt/object.npz")
    hv = torch.as_tensor(gh.vertices[frames], dtype=torch.float32)
    ov = torch.as_tensor(go.vertices_cam()[frames], dtype=torch.float32)
    h = sample_surface(hv, torch.as_tensor(gh.faces, dtype=torch.long), n, generator=g).points
    o = sample_surface(ov, torch.as_tensor(go.faces, dtype=torch.long), n, generator=g).points
    return h.numpy(), o.numpy()


def build_cache(dataset: str | os.PathLike, split: str, out: str | os.PathLike, *, image_size: int,
                frame_stride: int = 1, progress: bool = True) -> Path:  # fmt: skip
    """Cache every ``frame_stride``-th frame of every finished sequence of ``dataset/split`` in one
    ``.npz``: the three crops, :data:`GT_POINTS` GT surface samples per part (camera space, metres) and
    the depth ``d``. Rebuilt only when the sequence list or the settings change."""
    from tqdm import tqdm

    settings = {"version": CACHE_VERSION, "image_size": image_size, "stride": frame_stride, "gt_points": GT_POINTS}
    seqs, digest, fresh = dataset_cache(dataset, split, out, settings)
    out = Path(out)
    if fresh:
        return out
    g = torch.Generator().manual_seed(0)
    cols: dict[str, list] = {k: [] for k in ("image", "masks", "K", "human", "object", "seq", "frame")}
    names, cats = [], []
    for si, s in enumerate(tqdm(seqs, desc=f"hdm cache {split}", disable=not progress, unit="seq")):
        seq = read_sequence(s, validate=False)
        keep = []
        for i in range(0, len(seq), frame_stride):
            v = read_frame_views(seq, i, image_size)
            if v is None:
                continue
            for k in ("image", "K"):
                cols[k].append(getattr(v, k))
            cols["masks"].append(np.packbits(v.masks.reshape(*v.masks.shape[:2], -1) > 0, axis=-1))
            keep.append(i)
        h, o = _gt_samples(seq, np.array(keep), GT_POINTS, g)
        depth = np.concatenate([h, o], 1)[..., 2].mean(1)
        if np.any(depth <= 0.05):
            raise FormatError(f"{s}: the GT of frame(s) {np.array(keep)[depth <= 0.05].tolist()} lies at or behind the "
                              "camera (mean depth <= 5 cm); the sequence's GT is not in camera space")  # fmt: skip
        cols["human"].extend(h.astype(np.float32))
        cols["object"].extend(o.astype(np.float32))
        cols["seq"].extend([si] * len(keep))
        cols["frame"].extend(keep)
        names.append(s.name)
        cats.append(seq.meta.category)
    arrays = {k: np.stack(v) for k, v in cols.items()}
    arrays["masks_bits"] = arrays.pop("masks")  # (N, 3, 2, S*S/8): one bit per mask pixel
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, key=np.array(digest), names=np.array(names), categories=np.array(cats),
                     image_size=np.int64(image_size), **arrays)  # fmt: skip
    return out


class HDMCache:
    """A cache from :func:`build_cache`, in memory (numpy; batches are made by :meth:`view`). The
    masks are kept one bit per pixel and their distance transforms computed per batch (cache
    version 2: 172 KB a frame at 112 px instead of 313 KB with bytes and stored transforms; files
    of version 1, as ``tests/data/hdm_heldout.npz``, still read)."""

    def __init__(self, path: str | os.PathLike):
        with np.load(path) as z:
            self.image, self.K = z["image"], z["K"]
            self.image_size = int(z["image_size"])
            if "masks_bits" in z:
                self._bits, self._masks, self._dist = z["masks_bits"], None, None
            else:  # version 1: bytes and transforms stored
                self._bits, self._masks, self._dist = None, z["masks"], z["dist"]
            self.human, self.object = z["human"], z["object"]
            self.seq, self.frame = z["seq"], z["frame"]
            self.names = [str(n) for n in z["names"]]
            self.categories = [str(c) for c in z["categories"]]

    def __len__(self) -> int:
        return len(self.seq)

    def view(self, idx: np.ndarray, which: str = "union", augment: Callable[[np.ndarray], np.ndarray] | None = None) -> View:
        """The ``which`` crops of frames ``idx`` as a :class:`View`; ``augment``: see :func:`masks_to_view`
        (the distance transforms are made once, of the augmented masks)."""
        j = VIEWS.index(which)
        if self._bits is None:
            if augment is None:
                return views_to_torch(self.image[idx, j], self._masks[idx, j], self._dist[idx, j], self.K[idx, j])
            masks = self._masks[idx, j]
        else:
            s = self.image_size
            bits = self._bits[idx, j]  # (B, 2, S*S/8)
            masks = np.unpackbits(bits, axis=-1, count=s * s).reshape(len(bits), 2, s, s)
        return masks_to_view(self.image[idx, j], masks, self.K[idx, j], augment)

    def points(self, idx: np.ndarray, n: int | None, rng: np.random.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """GT human and object samples (B, n, 3), camera space (a random subset of n, or all)."""
        from intertrack.ops.subset import random_subset

        h, o = self.human[idx], self.object[idx]
        if n is not None:
            h, o = random_subset(h, n, rng), random_subset(o, n, rng)
        return torch.as_tensor(h), torch.as_tensor(o)
