"""TOPNet inputs: object crops, human features and visibility of a sequence, and the training cache.

One code path for training and inference: :func:`sequence_inputs` turns a sequence plus camera-space
body parameters and per-frame visibility into :class:`TOPNetInputs`; :func:`render_crops` turns
those into network images (identity at test time; jittered crops, colours and masks in training).

- **Crop** (as the release): the square box of the object mask x 1.5 (:mod:`intertrack.ops.crop`);
  when the object mask has fewer than 30 pixels, the human+object box x 1.0. The crop keeps the
  RGB and the person ∪ object mask separately, ``context`` times larger than the box (training
  caches use 1.3 so that zoom-out and shift jitter see real pixels), and is anti-aliased (drawn at
  4x and box-filtered). The background is zeroed outside the mask in :func:`render_crops`.
- **Human feature** (:func:`human_features`): the 25 shared joints relative to the pelvis in camera
  space and their velocities (central difference x fps over the whole sequence; the first and last
  frame copy their neighbour), ``[x, y, z, vx, vy, vz]`` per joint, then the global orientation
  and the body-pose rotations as 6D.
- **Visibility**: visible / unoccluded object pixels in training (:func:`gt_visibility`, synthetic
  data; the definition of the tracker's ``--visibility masks``); the tracker's estimate at test time.
- **Cache** (:func:`build_cache`): every frame of a dataset split as uint8 crops + masks and float16
  features in one ``.npz``, so that epochs never decode PNGs again.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from intertrack.body import BodyParams, load_body_model
from intertrack.data.files import FormatError, atomic_path, read_mask, read_rgb
from intertrack.data.sequence import (
    IntertrackSequence,
    dataset_cache,
    find_sequences,
    read_sequence,
)
from intertrack.models.topnet import IMAGENET_MEAN, IMAGENET_STD
from intertrack.object.visibility import visibility_from_masks
from intertrack.ops.crop import crop_image, mask_box, square_box
from intertrack.ops.rotations import (
    axis_angle_to_matrix,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)

__all__ = [
    "CROP_SCALE",
    "MIN_OBJECT_PIXELS",
    "CropJitter",
    "TOPNetInputs",
    "TopNetCache",
    "build_cache",
    "crop_box",
    "find_sequences",
    "gt_visibility",
    "human_features",
    "human_features_from_params",
    "render_crops",
    "roll_rotations",
    "rotate_human_features",
    "sequence_inputs",
]

log = logging.getLogger(__name__)

CROP_SCALE = 1.5
"""object-mask box scale of the crop (release)."""
MIN_OBJECT_PIXELS = 30
"""below this many object pixels the crop is the human+object box x 1.0 (release)."""
SUPERSAMPLE = 4
CACHE_VERSION = 2


# --- human features -------------------------------------------------------------------------------
def human_features(
    joints_cam: Float[Tensor, "T J 3"],
    global_orient: Float[Tensor, "T 3"],
    body_pose: Float[Tensor, "T P 3"],
    fps: float,
) -> Float[Tensor, "T D"]:
    """The human feature of each frame, ``D = 6 J + 6 (1 + P)``: per joint ``[x, y, z, vx, vy, vz]``
    with positions relative to joint 0 (the pelvis) in camera space and velocities (m/s) of those
    relative positions, ``(p[t+1] - p[t-1]) * fps / 2`` (frame 0 copies frame 1, the last copies the
    one before; a single frame has zero velocity); then ``global_orient`` (camera space) and every
    ``body_pose`` rotation as 6D (axis-angle in, :func:`~intertrack.ops.rotations.matrix_to_rotation_6d`)."""
    j = joints_cam.float()
    if j.ndim != 3 or j.shape[-1] != 3:
        raise ValueError(f"joints must be (T, J, 3), got {tuple(j.shape)}")
    t = j.shape[0]
    rel = j - j[:, :1]
    vel = torch.zeros_like(rel)
    if t >= 3:
        vel[1:-1] = (rel[2:] - rel[:-2]) * (fps / 2)
        vel[0], vel[-1] = vel[1], vel[-2]
    elif t == 2:
        vel[:] = (rel[1] - rel[0]) * fps
    joint_part = torch.cat([rel, vel], -1).reshape(t, -1)
    rots = torch.cat([global_orient.reshape(t, 1, 3), body_pose.reshape(t, -1, 3)], 1).float()
    rot_part = matrix_to_rotation_6d(axis_angle_to_matrix(rots)).reshape(t, -1)
    return torch.cat([joint_part, rot_part], -1)


def velocity_mask(num_joints: int, dim: int) -> Tensor:
    """Boolean (dim,) mask of the velocity entries of a human feature (they flip sign when time runs backwards)."""
    m = torch.zeros(dim, dtype=torch.bool)
    m[: 6 * num_joints] = torch.tensor([False, False, False, True, True, True]).repeat(num_joints)
    return m


def rotate_human_features(human: Float[Tensor, "... D"], R: Float[Tensor, "... 3 3"], num_joints: int = 25) -> Tensor:
    """The human features of the same body seen by a camera rotated by ``R`` (points ``p -> R p``):
    joint positions and velocities rotate, so does the global orientation (``R @ R_go``); the
    body pose (relative to the parent joints) is unchanged."""
    lead = human.shape[:-1]
    j = 6 * num_joints
    pv = human[..., :j].reshape(*lead, num_joints, 2, 3) @ R.transpose(-1, -2)[..., None, :, :]
    go = rotation_6d_to_matrix(human[..., j : j + 6])
    return torch.cat([pv.reshape(*lead, j), matrix_to_rotation_6d(R @ go), human[..., j + 6 :]], -1)


def roll_rotations(rays: Float[Tensor, "... 3"], angle: Float[Tensor, "..."]) -> Float[Tensor, "... 3 3"]:
    """Camera rotations by ``angle`` (radians) about each viewing ray ``rays`` (camera space): what
    an in-plane rotation of a crop centred on that ray shows (:func:`render_crops` ``roll``)."""
    d = rays / rays.norm(dim=-1, keepdim=True)
    return axis_angle_to_matrix(d * angle[..., None])


_BODY_MODELS: dict[str, torch.nn.Module] = {}


def _tracking_model(name: str):
    if name not in _BODY_MODELS:
        _BODY_MODELS[name] = load_body_model(name, topology="tracking" if name == "anny" else None)
    return _BODY_MODELS[name]


@torch.no_grad()
def human_features_from_params(params: BodyParams, fps: float, *, body_model: str = "anny") -> Tensor:
    """:func:`human_features` of camera-space body parameters (joints from the tracking topology)."""
    model = _tracking_model(body_model)
    joints = model(params.to(dtype=model.dtype)).joints
    return human_features(joints, params.global_orient, params.body_pose, fps)


# --- crops ----------------------------------------------------------------------------------------
def crop_box(object_mask: np.ndarray, human_mask: np.ndarray) -> tuple[float, float, float, float]:
    """The release's TOPNet crop: the object-mask box x 1.5 (square), or with fewer than 30 object
    pixels the human+object box x 1.0."""
    box = mask_box(object_mask, min_pixels=MIN_OBJECT_PIXELS)
    if box is not None:
        return square_box(box, scale=CROP_SCALE)
    union = mask_box(np.asarray(object_mask) | np.asarray(human_mask), min_pixels=1)
    if union is None:
        raise ValueError("a frame has neither object nor human pixels: TOPNet needs at least one of the masks")
    return square_box(union, scale=1.0)


def _crop_aa(image: np.ndarray, box, size: int) -> np.ndarray:
    """Anti-aliased crop: bilinear at 4x then a box filter. float32 (size, size[, C])."""
    big = crop_image(image.astype(np.float32), box, size * SUPERSAMPLE)
    shp = (size, SUPERSAMPLE, size, SUPERSAMPLE, *big.shape[2:])
    return big.reshape(shp).mean(axis=(1, 3))


def _context_box(box, context: float):
    x0, y0, x1, y1 = box
    cx, cy, half = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * context / 2
    return cx - half, cy - half, cx + half, cy + half


@dataclass
class TOPNetInputs:
    """What TOPNet sees of a sequence (T frames).

    - ``rgb`` (T, C, C, 3) uint8: the crops, ``context`` x the crop box, unmasked;
    - ``mask`` (T, C, C) uint8 0-255: person ∪ object (soft at the edges);
    - ``human`` (T, D) float32 human features (:func:`human_features`);
    - ``visibility`` (T,) float32 in [0, 1];
    - ``category``: object category name; ``boxes`` (T, 4): crop boxes in frame pixels.
    """

    rgb: np.ndarray
    mask: np.ndarray
    human: np.ndarray
    visibility: np.ndarray
    category: str
    context: float = 1.0
    boxes: np.ndarray | None = None

    def __len__(self) -> int:
        return self.rgb.shape[0]

    def __getitem__(self, sl: slice) -> TOPNetInputs:
        return replace(self, rgb=self.rgb[sl], mask=self.mask[sl], human=self.human[sl], visibility=self.visibility[sl],
                       boxes=None if self.boxes is None else self.boxes[sl])  # fmt: skip


def _read_frame(seq: IntertrackSequence, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = seq.frame_dir(i)
    return read_rgb(d / "rgb.png"), read_mask(d / "human_mask.png"), read_mask(d / "object_mask.png")


def gt_visibility(seq: IntertrackSequence) -> np.ndarray:
    """(T,) float32 :func:`~intertrack.object.visibility.visibility_from_masks` of every frame's
    ``object_mask.png`` and ``object_full_mask.png`` (synthetic sequences): visible over unoccluded
    object pixels, 0 where the object is outside the frame (the tracker's ``--visibility masks``)."""
    vis = np.zeros(len(seq), dtype=np.float32)
    for i in range(len(seq)):
        d = seq.frame_dir(i)
        full_path = d / "object_full_mask.png"
        if not full_path.is_file():
            raise FormatError(f"{full_path}: missing; GT visibility needs the unoccluded object masks of synthetic "
                              "data; for other sequences pass the estimated visibility")  # fmt: skip
        vis[i] = visibility_from_masks(read_mask(d / "object_mask.png"), read_mask(full_path))
    return vis


def sequence_inputs(
    seq: IntertrackSequence | str | os.PathLike,
    body_params: BodyParams | np.ndarray | Tensor,
    visibility: np.ndarray | Tensor,
    *,
    image_size: int = 64,
    context: float = 1.0,
    body_model: str | None = None,
    progress: bool = False,
) -> TOPNetInputs:
    """TOPNet's inputs for every frame of ``seq``.

    ``body_params``: camera-space :class:`BodyParams` (T frames; GT or tracked), or precomputed
    human features (T, D). ``visibility`` (T,). Crops are ``round(image_size x context)`` px.
    """
    from tqdm import tqdm

    if not isinstance(seq, IntertrackSequence):
        seq = read_sequence(seq, validate=False)
    t = len(seq)
    vis = np.asarray(torch.as_tensor(visibility).detach().cpu().numpy(), dtype=np.float32).reshape(-1)
    if vis.shape != (t,):
        raise ValueError(f"{seq.root}: visibility must have one value per frame ({t}), got {vis.shape}")
    if isinstance(body_params, BodyParams):
        if body_params.batch_size != t:
            raise ValueError(f"{seq.root}: body params have {body_params.batch_size} frames, the sequence {t}")
        human = human_features_from_params(body_params, seq.meta.fps, body_model=body_model or seq.meta.body_model).numpy()
    else:
        human = np.asarray(torch.as_tensor(body_params).detach().cpu().numpy(), dtype=np.float32)
        if human.ndim != 2 or human.shape[0] != t:
            raise ValueError(f"{seq.root}: human features must be (T={t}, D), got {human.shape}")
    size = round(image_size * context)
    context = size / image_size  # exactly what the crop covers
    rgb = np.zeros((t, size, size, 3), np.uint8)
    mask = np.zeros((t, size, size), np.uint8)
    boxes = np.zeros((t, 4), np.float32)
    empty = []

    def crop(i: int, img: np.ndarray, hm: np.ndarray, om: np.ndarray, box) -> None:
        boxes[i] = box
        cbox = _context_box(box, context)
        rgb[i] = np.clip(np.rint(_crop_aa(img, cbox, size)), 0, 255).astype(np.uint8)
        mask[i] = np.clip(np.rint(_crop_aa((hm | om).astype(np.float32) * 255, cbox, size)), 0, 255).astype(np.uint8)

    for i in tqdm(range(t), desc=f"crops {seq.root.name}", disable=not progress, unit="frame"):
        frame = _read_frame(seq, i)
        try:
            box = crop_box(frame[2], frame[1])
        except ValueError as e:
            empty.append((i, e, frame))  # kept (such frames are few) to crop below without reading again
            continue
        crop(i, *frame, box)
    if len(empty) == t:
        raise FormatError(f"{seq.root}: {empty[0][1]} (in every frame)")
    # a frame where furniture hides both (no mask pixel): the box of the nearest frame with one, an empty mask
    valid = np.setdiff1d(np.arange(t), [i for i, _, _ in empty])
    for i, _, frame in empty:
        j = valid[np.abs(valid - i).argmin()]
        crop(i, *frame, tuple(boxes[j]))
    return TOPNetInputs(rgb, mask, human.astype(np.float32), np.clip(vis, 0, 1), seq.meta.category, context, boxes)


# --- images for the network ----------------------------------------------------------------------
@dataclass(frozen=True)
class CropJitter:
    """Training augmentation of the crops (one draw per window, plus per-frame crop noise)."""

    scale: float = 0.1
    """box side x U(1 - s, 1 + s) per window."""
    scale_frame: float = 0.04
    """... and x U(1 - s, 1 + s) per frame."""
    shift: float = 0.08
    """box centre + U(-s, s) x side per window."""
    shift_frame: float = 0.03
    """... and + U(-s, s) x side per frame."""
    brightness: float = 0.3
    contrast: float = 0.3
    channel_gain: float = 0.1
    mask_radius: int = 1
    """mask erode / dilate by up to this many pixels (crop resolution)."""


def render_crops(
    rgb: Tensor,
    mask: Tensor,
    image_size: int,
    context: float,
    *,
    jitter: CropJitter | None = None,
    generator: torch.Generator | None = None,
    roll: Tensor | None = None,
) -> Float[Tensor, "B W 3 S S"]:
    """Network images from cached crops ``rgb`` (B, W, C, C, 3) uint8 and ``mask`` (B, W, C, C) uint8:
    colour jitter (training), background zeroed outside the (eroded / dilated) mask, the crop box
    (jittered in training) resampled to ``image_size``, ImageNet normalisation. Without ``jitter``
    and with ``C = image_size x context`` this is an exact pixel copy of the box. ``roll`` (B, W)
    radians rotates the crop content about its centre as the camera rotation
    :func:`roll_rotations` of the same angle would (a point at crop offset ``u`` moves to
    ``Rot2(roll) u``, x right, y down)."""
    b, w, c = rgb.shape[:3]
    img = rgb.reshape(b * w, c, c, 3).permute(0, 3, 1, 2).float() / 255.0
    m = mask.reshape(b * w, 1, c, c).float() / 255.0
    half = torch.full((b, w), 1.0 / context)
    centre = torch.zeros(b, w, 2)
    if jitter is not None:
        g = generator

        def u(*shape):
            return 2 * torch.rand(*shape, generator=g) - 1

        half = half * (1 + jitter.scale * u(b, 1)) * (1 + jitter.scale_frame * u(b, w))
        centre = 2 * half[..., None] * (jitter.shift * u(b, 1, 2) + jitter.shift_frame * u(b, w, 2))
        gain = ((1 + jitter.brightness * u(b, 1, 1)) * (1 + jitter.channel_gain * u(b, 1, 3)))[:, :, :, None, None]
        contrast = (1 + jitter.contrast * u(b, 1))[:, :, None, None, None]
        x = img.reshape(b, w, 3, c, c)
        mean = (x * m.reshape(b, w, 1, c, c)).sum((2, 3, 4), keepdim=True) / (3 * m.reshape(b, w, 1, c, c).sum((2, 3, 4), keepdim=True) + 1e-6)
        img = ((mean + contrast * (x - mean)) * gain).clamp(0, 1).reshape(b * w, 3, c, c)
        if jitter.mask_radius:
            r = torch.randint(-jitter.mask_radius, jitter.mask_radius + 1, (b,), generator=g)
            out = []
            for i in range(b):
                mi, k = m[i * w : (i + 1) * w], int(r[i])
                if k > 0:
                    mi = F.max_pool2d(mi, 2 * k + 1, 1, k)
                elif k < 0:
                    mi = -F.max_pool2d(-mi, -2 * k + 1, 1, -k)
                out.append(mi)
            m = torch.cat(out)
    img = img * m
    theta = torch.zeros(b * w, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = half.reshape(-1)
    if roll is not None:  # output offset u' samples the input at Rot2(-roll) u'
        cs, sn = roll.reshape(-1).cos(), roll.reshape(-1).sin()
        hv = half.reshape(-1)
        theta[:, 0, 0], theta[:, 0, 1], theta[:, 1, 0], theta[:, 1, 1] = hv * cs, hv * sn, -hv * sn, hv * cs
    theta[:, :, 2] = centre.reshape(-1, 2)
    if jitter is None and roll is None and c == image_size and abs(context - 1.0) < 1e-9:
        out = img
    else:
        grid = F.affine_grid(theta, [b * w, 3, image_size, image_size], align_corners=False)
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    mean = torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    return ((out - mean) / std).reshape(b, w, 3, image_size, image_size)


# --- dataset cache --------------------------------------------------------------------------------
def build_cache(
    dataset: str | os.PathLike,
    split: str,
    out: str | os.PathLike,
    *,
    image_size: int,
    context: float,
    object_points: int = 512,
    progress: bool = True,
) -> Path:
    """Cache every finished sequence of ``dataset/split`` in ``out`` (one uncompressed ``.npz``):
    crops (uint8), masks (uint8), human features and visibility (float16), GT rotations, and per
    the camera-space ray through each crop centre (roll augmentation), per sequence its category, fps and ``object_points`` canonical GT vertices (for the validation
    metrics, with the per-frame GT ``scale``). Rebuilt only when the sequence list or the crop settings change."""
    from tqdm import tqdm

    settings = {"version": CACHE_VERSION, "image_size": image_size, "context": context, "object_points": object_points}
    seqs, digest, fresh = dataset_cache(dataset, split, out, settings)
    out = Path(out)
    if fresh:
        return out
    rgb, mask, human, vis, R, scale, offsets, names, cats, fps, verts, rays = [], [], [], [], [], [], [0], [], [], [], [], []
    for s in tqdm(seqs, desc=f"cache {split}", disable=not progress, unit="seq"):
        seq = read_sequence(s, validate=False)
        gh, go = seq.gt_human(), seq.gt_object()
        if gh is None or go is None:
            raise FormatError(f"{s}: training needs gt/human.npz and gt/object.npz")
        params = BodyParams.from_numpy(gh.params)
        inp = sequence_inputs(seq, params, gt_visibility(seq), image_size=image_size, context=context)
        rgb.append(inp.rgb)
        mask.append(inp.mask)
        human.append(inp.human.astype(np.float16))
        vis.append(inp.visibility.astype(np.float16))
        R.append(go.R.astype(np.float32))
        centres = np.stack([(inp.boxes[:, 0] + inp.boxes[:, 2]) / 2, (inp.boxes[:, 1] + inp.boxes[:, 3]) / 2,
                            np.ones(len(seq))], -1)  # fmt: skip
        r = centres @ np.linalg.inv(np.asarray(seq.meta.K)).T
        rays.append((r / np.linalg.norm(r, axis=-1, keepdims=True)).astype(np.float32))
        scale.append(go.scale.astype(np.float32))
        offsets.append(offsets[-1] + len(seq))
        names.append(s.name)
        cats.append(seq.meta.category)
        fps.append(seq.meta.fps)
        v = go.canonical_vertices.astype(np.float32)
        idx = np.random.default_rng(0).choice(len(v), object_points, replace=len(v) < object_points)
        verts.append(v[idx])
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, key=np.array(digest), rgb=np.concatenate(rgb), mask=np.concatenate(mask),
                     human=np.concatenate(human), visibility=np.concatenate(vis), R=np.concatenate(R),
                     scale=np.concatenate(scale), rays=np.concatenate(rays), offsets=np.array(offsets, np.int64), names=np.array(names),
                     categories=np.array(cats), fps=np.array(fps, np.float32), object_points=np.stack(verts),
                     context=np.float32(context), image_size=np.int64(image_size))  # fmt: skip
    return out


class TopNetCache:
    """A cache written by :func:`build_cache`, in memory. Windows of ``window`` frames never cross
    sequences; ``sequence(i)`` gives one sequence's :class:`TOPNetInputs` (for validation)."""

    def __init__(self, path: str | os.PathLike):
        with np.load(path) as z:
            self.rgb = torch.from_numpy(z["rgb"])
            self.mask = torch.from_numpy(z["mask"])
            self.human = torch.from_numpy(z["human"].astype(np.float32))
            self.visibility = torch.from_numpy(z["visibility"].astype(np.float32))
            self.R = torch.from_numpy(z["R"])
            self.scale = torch.from_numpy(z["scale"])
            self.rays = torch.from_numpy(z["rays"])
            self.offsets = z["offsets"]
            self.names = [str(n) for n in z["names"]]
            self.categories = [str(c) for c in z["categories"]]
            self.fps = z["fps"]
            self.object_points = torch.from_numpy(z["object_points"])
            self.context = float(z["context"])
            self.image_size = int(z["image_size"])
        self.frame_seq = np.repeat(np.arange(len(self.names)), np.diff(self.offsets))

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    def window_starts(self, window: int) -> np.ndarray:
        """Global frame index of every window start (windows inside one sequence)."""
        starts = [np.arange(a, b - window + 1) for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)]
        return np.concatenate(starts) if starts else np.zeros(0, np.int64)

    def sequence(self, i: int) -> TOPNetInputs:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return TOPNetInputs(self.rgb[a:b].numpy(), self.mask[a:b].numpy(), self.human[a:b].numpy(),
                            self.visibility[a:b].numpy(), self.categories[i], self.context)  # fmt: skip
