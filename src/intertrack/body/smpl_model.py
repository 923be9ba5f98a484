"""SMPL and SMPL-H (through smplx) from model files the user supplies.

The files are licensed by the Max Planck Institute and are never downloaded or shipped. They are
looked up in this order: the ``model_path`` argument (a file or a folder), the
``INTERTRACK_BODY_MODELS`` environment variable (a folder), then ``<user cache>/body_models``.
In a folder the names tried are ``SMPL_{GENDER}.pkl|npz`` / ``SMPLH_{GENDER}.pkl|npz``, also
inside a ``smpl``/``smplh`` subfolder. Official pickles that hold chumpy arrays load without chumpy.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from intertrack.body.base import BodyModel
from intertrack.body.cache import user_cache_dir

__all__ = ["BodyModelFileNotFound", "SmplBody", "find_model_file", "load_model_file"]

LICENCE_PAGES = {"smpl": "https://smpl.is.tue.mpg.de", "smplh": "https://mano.is.tue.mpg.de"}

SMPL_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hand", "right_hand",
)  # fmt: skip
_HAND = ("index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1", "pinky2", "pinky3",
         "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3")  # fmt: skip
SMPLH_JOINTS = (*SMPL_JOINTS[:22], *[f"left_{h}" for h in _HAND], *[f"right_{h}" for h in _HAND])
NOSE_VERTEX = 332  # the nose tip on the SMPL / SMPL-H template

_SMPL_TARGETS = {
    "spine": ["spine1", "spine2", "spine3"],
    "neck": ["neck", "head"],
    **{f"{s}_{j}": [f"{s}_{j}"] for s in ("left", "right")
       for j in ("collar", "shoulder", "elbow", "wrist", "hip", "knee", "ankle")},
}  # fmt: skip


class BodyModelFileNotFound(FileNotFoundError):
    pass


def _search_dirs(model_path: str | os.PathLike | None) -> list[tuple[str, Path]]:
    dirs = []
    if model_path is not None:
        dirs.append(("the model_path argument", Path(model_path).expanduser()))
    if os.environ.get("INTERTRACK_BODY_MODELS"):
        dirs.append(("$INTERTRACK_BODY_MODELS", Path(os.environ["INTERTRACK_BODY_MODELS"]).expanduser()))
    dirs.append(("the user cache", user_cache_dir() / "body_models"))
    return dirs


def find_model_file(kind: str, gender: str = "neutral", model_path: str | os.PathLike | None = None) -> Path:
    """The model file of ``kind`` (``smpl``/``smplh``) or a :class:`BodyModelFileNotFound` that lists
    every place looked at and where to get the files."""
    prefix = {"smpl": "SMPL", "smplh": "SMPLH"}[kind]
    names = [f"{prefix}_{gender.upper()}.{ext}" for ext in ("pkl", "npz")]
    tried = []
    for label, d in _search_dirs(model_path):
        if d.is_file():
            return d
        for sub in ("", kind, kind.upper()):
            for n in names:
                p = d / sub / n if sub else d / n
                tried.append(str(p))
                if p.is_file():
                    return p
        tried[-1] += f"   ({label})"
    raise BodyModelFileNotFound(
        f"No {prefix} model file ({' or '.join(names)}) found. Looked in, in order:\n  1. the model_path "
        "argument / --body-model-path\n  2. the folder in $INTERTRACK_BODY_MODELS\n"
        f"  3. {user_cache_dir() / 'body_models'}\nTried: {', '.join(tried)}.\n"
        f"{prefix} is licensed by the Max Planck Institute: register and download it from "
        f"{LICENCE_PAGES[kind]}, then put the file in one of those places. "
        "(The default body model 'anny' needs no files.)"
    )


class _ChumpyStub:
    """Stands in for chumpy arrays while unpickling; keeps the array in state['x']."""

    def __init__(self, *args, **kwargs):
        self.x = None

    def __setstate__(self, state):
        self.x = state.get("x") if isinstance(state, dict) else None


class _TolerantUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.split(".")[0] == "chumpy":
            return _ChumpyStub
        return super().find_class(module, name)


def _plain(v):
    if isinstance(v, _ChumpyStub):
        return np.asarray(v.x)
    if hasattr(v, "todense") and "scipy.sparse" in type(v).__module__:
        return np.asarray(v.todense())
    return v


def load_model_file(path: str | os.PathLike) -> dict:
    """The arrays of an SMPL-format model file (.pkl, with or without chumpy, or .npz)."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=True) as z:
            data = {k: z[k] for k in z.files}
    else:
        with open(path, "rb") as f:
            data = _TolerantUnpickler(f, encoding="latin1").load()
    data = {k: _plain(v) for k, v in dict(data).items()}
    need = ["v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f"]
    missing = [k for k in need if k not in data]
    if missing:
        raise ValueError(f"{path}: not an SMPL-format model file (missing {', '.join(missing)})")
    return data


class SmplBody(BodyModel):
    """SMPL (23 pose joints) or SMPL-H (51: body and both hands), canonical frame Y up, +Z front."""

    def __init__(
        self,
        kind: str = "smpl",
        *,
        gender: str = "neutral",
        model_path: str | os.PathLike | None = None,
        num_betas: int = 10,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        import smplx
        from smplx.utils import Struct

        if kind not in ("smpl", "smplh"):
            raise ValueError(f"kind must be 'smpl' or 'smplh', got {kind!r}")
        self.name = kind
        self.topology = "full"
        self.model_file = find_model_file(kind, gender, model_path)
        data = load_model_file(self.model_file)
        if kind == "smplh":
            for k in ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr"):
                data.setdefault(k, np.zeros((45, 45)) if "comp" in k else np.zeros(45))
        layer = smplx.SMPLHLayer if kind == "smplh" else smplx.SMPLLayer
        num_betas = min(num_betas, int(data["shapedirs"].shape[-1]))
        extra = {"use_pca": False} if kind == "smplh" else {}
        self.smpl = layer(model_path=str(self.model_file), data_struct=Struct(**data), num_betas=num_betas, dtype=dtype, **extra)
        names = SMPLH_JOINTS if kind == "smplh" else SMPL_JOINTS
        self.pose_joint_names = names[1:]
        self.shape_names = tuple(f"beta{i}" for i in range(num_betas))
        self.register_buffer("faces", torch.as_tensor(np.asarray(data["f"], dtype=np.int64)), persistent=False)
        self._num_vertices = int(np.asarray(data["v_template"]).shape[0])
        if self._num_vertices <= NOSE_VERTEX:
            raise ValueError(f"{self.model_file}: {self._num_vertices} vertices is not an SMPL topology")
        hand = {"left_hand": "left_middle1", "right_hand": "right_middle1"} if kind == "smplh" else {}
        from intertrack.body.joints import JOINT_NAMES

        self._joint_idx = [names.index(hand.get(n, n)) for n in JOINT_NAMES[:-1]]
        self._targets = {k: [self.pose_joint_names.index(b) for b in v] for k, v in _SMPL_TARGETS.items()}
        self._anchor = self._anchor.to(dtype)

    def _canonical(self, root_R: Tensor, pose_R: Tensor, shape: Tensor) -> tuple[Tensor, Tensor]:
        b = max(root_R.shape[0], pose_R.shape[0], shape.shape[0])
        kw = {"betas": shape.expand(b, -1), "global_orient": root_R.expand(b, 3, 3)}
        if self.name == "smplh":
            out = self.smpl(body_pose=pose_R[:, :21], left_hand_pose=pose_R[:, 21:36], right_hand_pose=pose_R[:, 36:51], **kw)
        else:
            out = self.smpl(body_pose=pose_R, **kw)
        v = out.vertices
        j = torch.cat([out.joints[:, self._joint_idx], v[:, NOSE_VERTEX : NOSE_VERTEX + 1]], dim=1)
        return v, j

    def skinning_groups(self) -> tuple[Tensor, list[int]]:
        """SMPL's skinning weights: joint 0 is the root, joints 1.. are the pose joints."""
        parents = [int(p) for p in self.smpl.parents[1:]]
        return self.smpl.lbs_weights.detach().to(self.dtype), parents

    def mean_shape(self, batch_size: int) -> Tensor:
        return torch.zeros(batch_size, len(self.shape_names), dtype=self.dtype, device=self.device)

    def random_shape(self, batch_size: int, *, generator: torch.Generator | None) -> Tensor:
        """Betas from the model's (whitened) shape space: standard normal, clipped to +-2.5."""
        return torch.randn(batch_size, len(self.shape_names), generator=generator).clamp(-2.5, 2.5).to(self.dtype)

    def _pose_targets(self) -> dict[str, list[int]]:
        return self._targets
