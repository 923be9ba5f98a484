"""Real motion capture for ProciGen-Video: BVH files (Debian's ``assimp-testmodels``: CMU clips 01_01
and 01_03, and Boxing_Toes under BSD-3-Clause) read, resampled and retargeted to any :class:`~intertrack.body.base.BodyModel`.

Retargeting matches bone *directions* (scale-free, so any skeleton proportions work): per frame, the
body's root orientation and the pose joints that the anatomical table drives are optimised (batched
Adam) so that each mapped bone of the body (hip -> knee, knee -> ankle, shoulder -> elbow, pelvis ->
neck, ...) points where the mocap bone does, plus the hip and shoulder lines that fix the twists.

The synthesis uses the retargeted motion as a layer (:func:`mocap_layer`): the mocap's deviation
from its own mean pose over a calm window (no jumps, little travel) is composed onto the scripted
reference pose of the joints the interaction leaves free (neck and spine always; the legs where the
person stands still), so that heads turn, weight shifts and trunks sway as in real motion.
"""

from __future__ import annotations

import hashlib
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import roma
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.ops.rotations import axis_angle_to_matrix, chordal_mean, matrix_to_axis_angle
from intertrack.structures.body import BodyParams

__all__ = [
    "ASSIMP_CREDIT",
    "BVH_DIR",
    "CMU_CREDIT",
    "BVHClip",
    "RetargetedClip",
    "bvh_joint_positions",
    "calm_windows",
    "clip_credit",
    "find_bvh_files",
    "load_library",
    "load_mocap_library",
    "mocap_layer",
    "read_bvh",
    "retarget",
    "save_library",
]  # fmt: skip

log = logging.getLogger(__name__)

BVH_DIR = Path("/usr/share/assimp/models/BVH")
"""Where Debian's ``assimp-testmodels`` installs its BVH clips (CMU 01_01, 01_03; Boxing_Toes)."""

CMU_CREDIT = ("The data used in this project was obtained from mocap.cs.cmu.edu. The database was created with "
              "funding from NSF EIA-0196217. (BVH conversion by B. Hahne, cgspeed.com.)")  # fmt: skip
"""The acknowledgement CMU asks for; no restriction on use."""

ASSIMP_CREDIT = "Boxing_Toes.bvh from the Open Asset Import Library's test models, BSD-3-Clause, (c) ASSIMP Development Team."
"""Debian's copyright file puts the package's models (non-BSD ones excluded) under BSD-3-Clause."""


def clip_credit(name: str) -> str:
    """The credit a sequence made from clip ``name`` carries."""
    return CMU_CREDIT if re.fullmatch(r"\d\d_\d\d", name) else ASSIMP_CREDIT

# shared joint name -> BVH joint name, for the two naming schemes of the packaged files
_CMU = {"pelvis": "Hips", "spine3": "Spine1", "neck": "Neck1", "head": "Head",
        "left_shoulder": "LeftArm", "left_elbow": "LeftForeArm", "left_wrist": "LeftHand", "left_hand": "LeftFingerBase",
        "left_hip": "LeftUpLeg", "left_knee": "LeftLeg", "left_ankle": "LeftFoot", "left_foot": "LeftToeBase"}  # fmt: skip
_MB = {"pelvis": "Hips", "spine3": "Chest", "neck": "Neck", "head": "Head",
       "left_shoulder": "LeftShoulder", "left_elbow": "LeftElbow", "left_wrist": "LeftWrist",
       "left_hip": "LeftHip", "left_knee": "LeftKnee", "left_ankle": "LeftAnkle", "left_foot": "LeftToes"}  # fmt: skip
_BONES = [("left_hip", "left_knee"), ("left_knee", "left_ankle"), ("left_ankle", "left_foot"),
          ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("right_ankle", "right_foot"),
          ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("left_wrist", "left_hand"),
          ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"), ("right_wrist", "right_hand"),
          ("pelvis", "spine3"), ("spine3", "neck"), ("neck", "head"),
          ("right_hip", "left_hip"), ("right_shoulder", "left_shoulder")]  # fmt: skip
"""Directions matched by the retargeting (the last two fix the pelvis and chest twists)."""


def _mirror(m: dict[str, str]) -> dict[str, str]:
    out = dict(m)
    for k, v in m.items():
        if k.startswith("left_"):
            out["right_" + k[5:]] = "Right" + v[4:] if v.startswith("Left") else v
    return out


_SCHEMES = (_mirror(_CMU), _mirror(_MB))


@dataclass
class BVHClip:
    """A parsed BVH file: the skeleton (``names``, ``parents`` (-1 for the root), ``offsets`` (J, 3),
    each joint's ``channels``) and ``motion`` (F, C) at ``frame_time`` seconds per frame."""

    name: str
    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[list[str]]
    motion: np.ndarray
    frame_time: float

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time


def read_bvh(path: str | Path) -> BVHClip:
    """Parse a BVH file (hierarchy + motion); clear errors on a malformed file."""
    path = Path(path)
    tokens = path.read_text(errors="replace").split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise ValueError(f"{path}: not a BVH file (no HIERARCHY)")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i = 1
    try:
        while tokens[i] != "MOTION":
            tok = tokens[i]
            if tok in ("ROOT", "JOINT", "End"):
                names.append(tokens[i + 1] if tok != "End" else f"{names[stack[-1]]}_end")
                parents.append(stack[-1] if stack else -1)
                channels.append([])
                i += 2
            elif tok == "{":
                stack.append(len(names) - 1)
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                offsets.append([float(x) for x in tokens[i + 1 : i + 4]])
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[-1] = tokens[i + 2 : i + 2 + n]
                i += 2 + n
            else:
                raise ValueError(f"unexpected token {tok!r}")
        frames = int(tokens[i + 2])
        frame_time = float(tokens[i + 5])
        values = np.asarray(tokens[i + 6 :], dtype=np.float64)
    except (IndexError, ValueError) as e:
        raise ValueError(f"{path}: malformed BVH ({e})") from None
    n_ch = sum(len(c) for c in channels)
    if len(offsets) != len(names) or n_ch == 0 or len(values) < frames * n_ch or frame_time <= 0:
        raise ValueError(f"{path}: malformed BVH (joints/offsets/channels/frames do not agree)")
    motion = values[: frames * n_ch].reshape(frames, n_ch)  # some exporters append a stray frame
    return BVHClip(path.stem, names, parents, np.asarray(offsets), channels, motion, frame_time)


def _axis_rotation(axis: str, deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    R[..., i, i] = 1
    R[..., j, j], R[..., j, k], R[..., k, j], R[..., k, k] = c, -s, s, c
    return R


def bvh_joint_positions(clip: BVHClip, frames: np.ndarray | None = None) -> np.ndarray:
    """World positions (F, J, 3) of every joint (forward kinematics; rotations compose in channel
    order, as the format defines)."""
    motion = clip.motion if frames is None else clip.motion[frames]
    F, J = len(motion), len(clip.names)
    pos = np.zeros((F, J, 3))
    rot = np.zeros((F, J, 3, 3))
    col = 0
    for j in range(J):
        R = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        t = np.zeros((F, 3))
        for ch in clip.channels[j]:
            v = motion[:, col]
            col += 1
            if ch.endswith("position"):
                t[:, "XYZ".index(ch[0])] = v
            elif ch.endswith("rotation"):
                R = R @ _axis_rotation(ch[0], v)
            else:
                raise ValueError(f"{clip.name}: unknown channel {ch!r}")
        p = clip.parents[j]
        if p < 0:
            pos[:, j] = clip.offsets[j] + t
            rot[:, j] = R
        else:
            pos[:, j] = pos[:, p] + np.einsum("fij,j->fi", rot[:, p], clip.offsets[j]) + t
            rot[:, j] = rot[:, p] @ R
    return pos


def _scheme(clip: BVHClip) -> dict[str, str]:
    for scheme in _SCHEMES:
        if all(v in clip.names for v in scheme.values() if not v.endswith("FingerBase")):
            return {k: v for k, v in scheme.items() if v in clip.names}
    raise ValueError(f"{clip.name}: unknown BVH skeleton (joints {', '.join(clip.names[:8])}, ...)")


@dataclass
class RetargetedClip:
    """A mocap clip on a body model: per frame ``global_orient`` (F, 3), ``body_pose`` (F, P, 3),
    the pelvis trajectory ``transl`` (F, 3) (metres, scaled to the body's legs) and how well the
    bone directions matched (``direction_error_deg``, mean angle)."""

    name: str
    fps: float
    global_orient: Tensor
    body_pose: Tensor
    transl: Tensor
    direction_error_deg: float


def retarget(model: BodyModel, clip: BVHClip, *, fps: float = 15.0, steps: int = 300, lr: float = 0.05,
             progress: bool = False) -> RetargetedClip:  # fmt: skip
    """Retarget ``clip`` (resampled to ``fps``) to ``model`` by bone-direction matching."""
    from tqdm import tqdm

    scheme = _scheme(clip)
    step = max(1, round(clip.fps / fps))
    frames = np.arange(0, len(clip.motion), step)
    world = bvh_joint_positions(clip, frames)
    J = {k: world[:, clip.names.index(v)] for k, v in scheme.items()}
    # (a bone of zero length, such as CMU's hand -> finger base, has no direction)
    bones = [(a, b) for a, b in _BONES if a in J and b in J and np.linalg.norm(J[b] - J[a], axis=-1).min() > 1e-6]
    target = np.stack([J[b] - J[a] for a, b in bones], 1)
    target = torch.tensor(target / np.linalg.norm(target, axis=-1, keepdims=True).clip(1e-9), dtype=model.dtype)
    names = model.joint_names
    ia = torch.tensor([names.index(a) for a, _ in bones])
    ib = torch.tensor([names.index(b) for _, b in bones])
    # the pose joints the anatomical table drives (the others, e.g. Anny's twist bones, stay at rest)
    driven = torch.zeros(model.num_pose_joints, 1, dtype=model.dtype)
    for ids in model._pose_targets().values():
        driven[ids] = 1.0
    F = len(frames)
    with torch.no_grad():
        rest = model(model.rest_params(1)).joints[0]
    # start: the root orientation that best aligns the rest skeleton's bones with the frame's
    rest_dirs = torch.nn.functional.normalize(rest[ib] - rest[ia], dim=-1)
    R0 = roma.special_procrustes(torch.einsum("fbi,bj->fij", target.double(), rest_dirs.double()))  # R rest ~ target
    go = matrix_to_axis_angle(R0).to(model.dtype).requires_grad_(True)
    pose = torch.zeros(F, model.num_pose_joints, 3, dtype=model.dtype, requires_grad=True)
    shape = model.mean_shape(F).to(model.dtype)
    zeros, ones = torch.zeros(F, 3, dtype=model.dtype), torch.ones(F, dtype=model.dtype)
    opt = torch.optim.Adam([go, pose], lr=lr)
    for _ in tqdm(range(steps), desc=f"retarget {clip.name}", disable=not progress, leave=False):
        opt.zero_grad()
        j = model(BodyParams(go, pose * driven, shape, zeros, ones)).joints
        dirs = torch.nn.functional.normalize(j[:, ib] - j[:, ia], dim=-1)
        loss = (dirs - target).square().sum(-1).mean() + 1e-3 * (pose * driven).square().sum((-1, -2)).mean()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pose = pose * driven
        j = model(BodyParams(go, pose, shape, zeros, ones)).joints
        cos = (torch.nn.functional.normalize(j[:, ib] - j[:, ia], dim=-1) * target).sum(-1).clamp(-1, 1)
        err = float(torch.rad2deg(torch.acos(cos)).mean())
        # pelvis trajectory in metres: the mocap's hips scaled by the ratio of leg lengths
        leg_body = float((rest[names.index("left_hip")] - rest[names.index("left_ankle")]).norm())
        leg_mocap = np.linalg.norm(J["left_hip"] - J["left_knee"], axis=-1).mean() + np.linalg.norm(
            J["left_knee"] - J["left_ankle"], axis=-1).mean()  # fmt: skip
        transl = torch.tensor(J["pelvis"] * leg_body / leg_mocap, dtype=model.dtype)
    return RetargetedClip(clip.name, fps, go.detach(), pose.detach(), transl, err)


def find_bvh_files(folder: str | Path = BVH_DIR) -> list[Path]:
    files = sorted(Path(folder).glob("*.bvh"))
    if not files:
        raise FileNotFoundError(f"no BVH files in {folder}: install Debian's assimp-testmodels (make setup does)")
    return files


PACKAGED = Path(__file__).with_name("data") / "mocap_anny.npz"
"""The packaged clips retargeted to Anny (``intertrack synth-mocap`` rebuilds them)."""


def save_library(clips: list[RetargetedClip], path: str | Path) -> Path:
    """Write retargeted clips to one ``.npz`` (poses as float16: 1e-3 rad; pelvis paths float32)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"names": np.array([c.name for c in clips])}
    for i, c in enumerate(clips):
        arrays[f"{i}_global_orient"] = c.global_orient.numpy().astype(np.float16)
        arrays[f"{i}_body_pose"] = c.body_pose.numpy().astype(np.float16)
        arrays[f"{i}_transl"] = c.transl.numpy().astype(np.float32)
        arrays[f"{i}_meta"] = np.array([c.fps, c.direction_error_deg])
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path


def load_library(path: str | Path, dtype: torch.dtype = torch.float32) -> list[RetargetedClip]:
    with np.load(path) as z:
        return [RetargetedClip(str(n), float(z[f"{i}_meta"][0]), torch.tensor(z[f"{i}_global_orient"], dtype=dtype),
                               torch.tensor(z[f"{i}_body_pose"], dtype=dtype), torch.tensor(z[f"{i}_transl"], dtype=dtype),
                               float(z[f"{i}_meta"][1])) for i, n in enumerate(z["names"])]  # fmt: skip


def load_mocap_library(model: BodyModel, folder: str | Path = BVH_DIR, *, fps: float = 15.0,
                       cache_dir: str | Path | None = None) -> list[RetargetedClip]:  # fmt: skip
    """The mocap clips on ``model`` at ``fps``: Anny's are packaged (made by ``intertrack synth-mocap``
    from the Debian files); other models are retargeted from ``folder`` once and cached on disk
    (keyed by the file's bytes, the model and the settings; a minute or two per clip on a CPU)."""
    from intertrack.body.cache import user_cache_dir

    if model.name == "anny" and fps == 15.0 and Path(folder) == BVH_DIR and PACKAGED.is_file():
        return load_library(PACKAGED, model.dtype)
    cache = Path(cache_dir) if cache_dir is not None else user_cache_dir() / "mocap"
    cache.mkdir(parents=True, exist_ok=True)
    out = []
    for f in find_bvh_files(folder):
        key = hashlib.sha1(f.read_bytes() + f"{model.name}/{model.topology}/{fps}/v1".encode()).hexdigest()[:16]
        path = cache / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', f.stem)}-{key}.npz"
        if not path.is_file():
            log.info("retargeting %s to %s (cached afterwards in %s)", f.name, model.name, cache)
            save_library([retarget(model, read_bvh(f), fps=fps, progress=True)], path)
        out.extend(load_library(path, model.dtype))
    return out


CALM_RADIUS = 0.3  # m: in a calm window the pelvis stays within this of its mean ground position
CALM_RISE = 0.08  # m: and within this of the clip's median height (no jumps, no climbing)


def calm_windows(clip: RetargetedClip, length: int) -> np.ndarray:
    """Start frames of the windows of ``length`` frames in which the person stays roughly in place."""
    t = clip.transl.double().numpy()
    if len(t) < length:
        return np.zeros(0, dtype=int)
    level = np.abs(t[:, 1] - np.median(t[:, 1])) < CALM_RISE
    starts = []
    for s in range(len(t) - length + 1):
        w = t[s : s + length]
        if level[s : s + length].all() and np.linalg.norm(w[:, [0, 2]] - w[:, [0, 2]].mean(0), axis=1).max() < CALM_RADIUS:
            starts.append(s)
    return np.asarray(starts, dtype=int)


def mocap_layer(model: BodyModel, library: list[RetargetedClip], num_frames: int, rng: np.random.Generator,
                joints: list[str], *, gain: float = 1.0, smooth_s: float = 0.0) -> tuple[Tensor, dict]:  # fmt: skip
    """(T, P, 3, 3) local rotations to compose onto a scripted pose (identity outside ``joints``,
    keys of the anatomical table such as "neck", "spine", "left_hip"), from a random calm window of
    a random clip: each frame's rotation relative to the window's mean, times ``gain``, low-passed
    in time by a Gaussian of ``smooth_s`` seconds (the rotation vectors; 0: as captured: the
    retargeting's per-frame fits and the capture's own tremor jerk the wrists); and a record of
    where it came from (clip, start frame) for the sequence's metadata. The draws do not depend on
    ``smooth_s``."""
    T, P = num_frames, model.num_pose_joints
    layer = torch.eye(3, dtype=model.dtype).repeat(T, P, 1, 1)
    choices = [(c, s) for c in library for s in calm_windows(c, T)]
    if not choices:
        return layer, {}
    clip, start = choices[int(rng.integers(len(choices)))]
    targets = model._pose_targets()
    ids = sorted({i for k in joints for i in targets.get(k, [])})
    if not ids:
        return layer, {}
    aa = clip.body_pose[start : start + T, ids].double()
    R = axis_angle_to_matrix(aa)
    # the window's mean rotation per joint (chordal: project the mean matrix to SO(3))
    M = chordal_mean(R, dim=0)
    rel = matrix_to_axis_angle(R @ M.transpose(-1, -2)[None]) * gain
    if smooth_s > 0 and smooth_s * clip.fps >= 0.3 and T > 1:
        from scipy.ndimage import gaussian_filter1d

        rel = torch.from_numpy(gaussian_filter1d(rel.numpy(), smooth_s * clip.fps, axis=0, mode="nearest"))
    layer[:, ids] = axis_angle_to_matrix(rel).to(model.dtype)
    return layer, {"clip": clip.name, "start_frame": int(start), "fps": clip.fps, "joints": list(joints),
                   "smooth_s": float(smooth_s), "credit": clip_credit(clip.name)}  # fmt: skip
