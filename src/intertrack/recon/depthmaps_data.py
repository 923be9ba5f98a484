"""Training data of the depth-map model: HDM's union crop of each frame and, from the GT meshes, the
front and back depth and the amodal silhouette of each part in that crop.

Targets are exact at the crop's pixel centres (:func:`intertrack.ops.raster.depth_layers` of the GT
human mesh and the posed GT object mesh, each alone, so a part hidden behind the other keeps its
depths) and stored relative to the frame's reference depth ``d`` (:func:`reference_depth`): ``z / d -
1`` as float16, NaN where the part does not cover the pixel. The crop is HDM's (the same function
makes both models' inputs), at 112 px: HDM's size here, and the largest at which the network trains at
a few steps a minute on a CPU core (its maps are predicted at 56 px and upsampled).
"""

from __future__ import annotations

import collections
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from intertrack.data.files import FormatError, atomic_path
from intertrack.data.sequence import IntertrackSequence, datasets, find_sequences, read_sequence
from intertrack.models.hdm import View
from intertrack.ops.raster import depth_layers
from intertrack.recon.hdm_data import masks_to_view, read_frame_views

__all__ = ["DepthMapCache", "build_cache", "frame_targets", "reference_depth"]

CACHE_VERSION = 1


def _surface_mean_z(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Area-weighted mean depth of a mesh's surface (exact: the mean of each triangle's centroid)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return float((tri[..., 2].mean(1) * area).sum() / max(area.sum(), 1e-12))


def reference_depth(human_vertices, human_faces, object_vertices, object_faces) -> float:
    """A frame's reference depth ``d``: the mean of the two parts' surface-mean depths (each part
    counts once, as HDM's equal numbers of samples per part make its ``d``)."""
    return 0.5 * (_surface_mean_z(np.asarray(human_vertices, np.float64), np.asarray(human_faces))
                  + _surface_mean_z(np.asarray(object_vertices, np.float64), np.asarray(object_faces)))  # fmt: skip


def frame_targets(human, object_, K_crop: np.ndarray, size: int) -> tuple[np.ndarray, float]:
    """``(rel, d)``: relative depths (4, S, S) float32 (human front, human back, object front, object
    back; ``z / d - 1``, NaN off the part) and ``d``, of meshes ``human`` / ``object_`` = (vertices
    (V, 3) camera space, faces) in a crop with intrinsics ``K_crop``."""
    d = reference_depth(human[0], human[1], object_[0], object_[1])
    rel = []
    for v, f in (human, object_):
        front, back, cover = depth_layers(v, f, K_crop, (size, size))
        rel += [np.where(cover, front / d - 1, np.nan), np.where(cover, back / d - 1, np.nan)]
    return np.stack(rel).astype(np.float32), d


def _sequence_arrays(path: Path, image_size: int, frame_stride: int) -> dict[str, np.ndarray]:
    seq = read_sequence(path, validate=False)
    gh, go = seq.gt_human(), seq.gt_object()
    if gh is None or go is None:
        raise FormatError(f"{path}: training the depth-map model needs gt/human.npz and gt/object.npz")
    ov = go.vertices_cam()
    cols: dict[str, list] = {k: [] for k in ("image", "masks_bits", "K", "rel", "depth", "frame")}
    for i in range(0, len(seq), frame_stride):
        v = read_frame_views(seq, i, image_size)
        if v is None:
            continue
        rel, d = frame_targets((gh.vertices[i], gh.faces), (ov[i], go.faces), v.K[0], image_size)
        if d <= 0.05:
            raise FormatError(f"{path}: frame {i}'s GT lies at or behind the camera; its GT is not in camera space")
        cols["image"].append(v.image[0])
        cols["masks_bits"].append(np.packbits(v.masks[0].reshape(2, -1) > 0, axis=-1))
        cols["K"].append(v.K[0])
        cols["rel"].append(rel.astype(np.float16))
        cols["depth"].append(np.float32(d))
        cols["frame"].append(i)
    s = image_size
    empty = {"image": (0, s, s, 3), "masks_bits": (0, 2, s * s // 8), "K": (0, 3, 3), "rel": (0, 4, s, s), "depth": (0,), "frame": (0,)}
    return {k: np.stack(v) if v else np.zeros(empty[k], np.float32) for k, v in cols.items()}


def build_cache(dataset, split: str, out: str | os.PathLike, *, image_size: int = 112, frame_stride: int = 1,
                progress: bool = True) -> list[Path]:  # fmt: skip
    """Cache every ``frame_stride``-th frame of every finished sequence of ``dataset/split`` (one or
    several datasets), one ``.npz`` per sequence in the folder ``out``: the union crop (image, mask
    bits, K), the targets of :func:`frame_targets` and ``d``. A sequence's file is made once per
    settings (a dataset that grows costs only its new sequences); returns the files in order."""
    from tqdm import tqdm

    settings = {"kind": "depthmaps", "version": CACHE_VERSION, "image_size": image_size, "stride": frame_stride}
    seqs = find_sequences(dataset, split)
    if not seqs:
        raise FileNotFoundError(f"{', '.join(map(str, datasets(dataset)))} ({split} split): no finished sequences")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    names = collections.Counter(s.name for s in seqs)
    for s in tqdm(seqs, desc=f"depthmaps cache {split}", disable=not progress, unit="seq"):
        key = hashlib.sha1(json.dumps({"sequence": str(s.resolve()), **settings}, sort_keys=True).encode()).hexdigest()[:12]
        # a name two datasets share gets the key too: one file would hold each of them in turn
        f = out / (f"{s.name}.npz" if names[s.name] == 1 else f"{s.name}-{key}.npz")
        if f.is_file():
            with np.load(f) as z:
                if "key" in z.files and str(z["key"]) == key:
                    files.append(f)
                    continue
        arrays = _sequence_arrays(s, image_size, frame_stride)
        with atomic_path(f) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, key=np.array(key), name=np.array(s.name), image_size=np.int64(image_size), **arrays)
        files.append(f)
    return files


class DepthMapCache:
    """A cache from :func:`build_cache` in memory; :meth:`batch` makes the network's input and targets."""

    def __init__(self, files: list[Path]):
        if not files:
            raise ValueError("no cache files")
        cols: dict[str, list] = {k: [] for k in ("image", "masks_bits", "K", "rel", "depth", "frame", "seq")}
        self.names, sizes = [], set()
        for si, f in enumerate(files):
            with np.load(f) as z:
                for k in ("image", "masks_bits", "K", "rel", "depth", "frame"):
                    cols[k].append(z[k])
                cols["seq"].append(np.full(len(z["frame"]), si))
                self.names.append(str(z["name"]))
                sizes.add(int(z["image_size"]))
        if len(sizes) != 1:
            raise ValueError(f"cache files of several crop sizes: {sorted(sizes)}")
        self.image_size = sizes.pop()
        cat = {k: np.concatenate(v) for k, v in cols.items()}
        self.image, self.bits, self.K, self.rel, self.depth = (cat[k] for k in ("image", "masks_bits", "K", "rel", "depth"))
        self.frame, self.seq = cat["frame"], cat["seq"]

    def __len__(self) -> int:
        return len(self.seq)

    def masks(self, idx: np.ndarray) -> np.ndarray:
        s = self.image_size
        return np.unpackbits(self.bits[idx], axis=-1, count=s * s).reshape(len(idx), 2, s, s)

    def batch(self, idx: np.ndarray, augment=None, flip: np.ndarray | None = None) -> tuple[View, np.ndarray, np.ndarray]:
        """``(view, rel (B, 4, S, S) float32, d (B,))`` of frames ``idx``; ``augment``: the masks'
        augmentation (see :func:`intertrack.recon.hdm_data.masks_to_view`; targets keep the GT);
        ``flip`` (B,) bool: mirror those crops left-right (image, masks, targets and principal point)."""
        idx = np.asarray(idx)
        image, masks, K = self.image[idx], self.masks(idx), self.K[idx].copy()
        rel = self.rel[idx].astype(np.float32)
        if flip is not None and flip.any():
            s = self.image_size
            image[flip], masks[flip], rel[flip] = image[flip, :, ::-1], masks[flip, ..., ::-1], rel[flip, ..., ::-1]
            # the mirrored crop is the mirrored scene (x -> -x, depths kept) seen by the camera whose
            # principal point is mirrored too: u' = S - 1 - u = fx (-x) / z + (S - 1 - cx)
            K[flip, 0, 2] = s - 1 - K[flip, 0, 2]
        view = masks_to_view(np.ascontiguousarray(image), np.ascontiguousarray(masks), K, augment)
        return view, rel, self.depth[idx]


def sequence_rel_targets(seq: IntertrackSequence, i: int, image_size: int = 112):
    """The union crop and targets of frame ``i`` of ``seq`` (for tests and inspection): ``(FrameViews, rel, d)``."""
    v = read_frame_views(seq, i, image_size)
    gh, go = seq.gt_human(), seq.gt_object()
    if v is None or gh is None or go is None:
        raise FormatError(f"{seq.root}: frame {i} has no mask pixels or the sequence has no GT")
    rel, d = frame_targets((gh.vertices[i], gh.faces), (go.vertices_cam()[i], go.faces), v.K[0], image_size)
    return v, rel, d
