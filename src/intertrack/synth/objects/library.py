"""All object instances per category, with an instance-level train/val/test split."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import trimesh

from intertrack.synth.objects.canonical import CATEGORIES, ObjectInstance, canonicalize_textured
from intertrack.synth.objects.procedural import procedural_instance
from intertrack.synth.objects.sweethome3d import (
    SH3D_DIR,
    CatalogEntry,
    load_entry,
    read_catalogs,
    to_textured_mesh,
)

__all__ = ["ObjectLibrary", "assign_splits", "axis_frame", "load_user_mesh"]

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")


def _rank_key(instance_id: str) -> str:
    return hashlib.sha256(instance_id.encode()).hexdigest()


def assign_splits(ids: list[str], fractions: tuple[float, float] = (0.1, 0.1)) -> dict[str, str]:
    """Instance-level split of one category: instances ordered by a hash of their id, the first
    ``fractions[1]`` (at least one when there are 3 or more) go to test, the next ``fractions[0]``
    to val, the rest to train. An instance is in exactly one split."""
    order = sorted(ids, key=_rank_key)
    n = len(order)
    n_test = max(1, round(fractions[1] * n)) if n >= 3 else 0
    n_val = max(1, round(fractions[0] * n)) if n >= 3 else 0
    out = {i: "test" for i in order[:n_test]}
    out.update({i: "val" for i in order[n_test : n_test + n_val]})
    out.update({i: "train" for i in order[n_test + n_val :]})
    return out


_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


def axis_frame(up: str, front: str) -> np.ndarray:
    """Rotation taking a mesh whose up / front axes are ``up`` / ``front`` (e.g. "+z", "-y") to
    the canonical frame (up +Y, front +Z)."""
    if up not in _AXES or front not in _AXES:
        raise ValueError(f"axes must be one of {', '.join(_AXES)}; got up={up!r} front={front!r}")
    u, f = np.array(_AXES[up], float), np.array(_AXES[front], float)
    if abs(u @ f) > 0:
        raise ValueError(f"up {up} and front {front} must be perpendicular")
    src = np.stack([np.cross(u, f), u, f])  # rows: the mesh's x', y', z' in its own coordinates
    return src  # maps mesh coordinates to canonical: v_canon = src @ v


def load_user_mesh(path: str | Path, category: str, *, up: str = "+y", front: str = "+z",
                   size_m: float | None = None) -> ObjectInstance:  # fmt: skip
    """A user's mesh (OBJ/PLY/GLB/...) as an instance of ``category``. ``size_m``: the largest
    extent in metres (for unit-normalised sets such as ShapeNet); default: keep the file's units."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    mesh, textures = to_textured_mesh(trimesh.load(path, process=False))
    mesh, textures = canonicalize_textured(mesh, textures, rotation=axis_frame(up, front))
    if size_m is not None:
        mesh.apply_scale(size_m / float(mesh.bounding_box.extents.max()))
    ext = mesh.bounding_box.extents
    if ext.max() > 3.0 or ext.max() < 0.02:
        log.warning("%s: extents %s m look wrong for a handled object; pass --object-size", path, np.round(ext, 3))
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:10]
    return ObjectInstance(f"user-{category}-{path.stem}-{digest}", category, mesh, source=f"user:{path}",
                          licence="user-supplied", attribution=str(path), textures=textures)  # fmt: skip


class ObjectLibrary:
    """Instances of each category: the SweetHome3D meshes (when the Debian package is installed),
    ``procedural_per_category`` procedural shapes, and any user meshes added."""

    def __init__(self, *, procedural_per_category: int = 24, use_sweethome3d: bool = True, sh3d_dir: Path = SH3D_DIR):
        self.sh3d_dir = sh3d_dir
        self.entries: dict[str, CatalogEntry] = {}
        if use_sweethome3d:
            if not sh3d_dir.is_dir():
                log.warning("%s not found (apt install sweethome3d-furniture): procedural shapes only", sh3d_dir)
            self.entries = {e.instance_id: e for e in read_catalogs(sh3d_dir)}
        self.procedural_per_category = procedural_per_category
        self.user: dict[str, ObjectInstance] = {}
        self._cache: dict[str, ObjectInstance] = {}

    def add_user_mesh(self, inst: ObjectInstance) -> None:
        self.user[inst.instance_id] = inst

    def instance_ids(self, category: str, split: str | None = None) -> list[str]:
        if category not in CATEGORIES and not any(u.category == category for u in self.user.values()):
            raise ValueError(f"unknown category {category!r}; choose from {', '.join(CATEGORIES)} or add a user mesh")
        ids = [i for i, e in self.entries.items() if e.category == category]
        if category in CATEGORIES:
            ids += [f"proc-{category}-{k}" for k in range(self.procedural_per_category)]
        if split is not None:
            if split not in SPLITS:
                raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
            splits = assign_splits(ids)
            ids = [i for i in ids if splits[i] == split]
        # user meshes are in every split: the user chose them for this dataset
        ids += [i for i, u in self.user.items() if u.category == category]
        return sorted(ids)

    def split(self, category: str) -> dict[str, str]:
        """instance id -> split for every non-user instance of ``category``."""
        return assign_splits([i for i in self.instance_ids(category) if not i.startswith("user-")])

    def get(self, instance_id: str) -> ObjectInstance:
        if instance_id in self._cache:
            return self._cache[instance_id]
        if instance_id in self.user:
            inst = self.user[instance_id]
        elif instance_id in self.entries:
            inst = load_entry(self.entries[instance_id], self.sh3d_dir)
        elif instance_id.startswith("proc-"):
            _, cat, seed = instance_id.split("-")
            inst = procedural_instance(cat, int(seed))
        else:
            raise KeyError(f"unknown object instance {instance_id!r}")
        self._cache[instance_id] = inst
        return inst
