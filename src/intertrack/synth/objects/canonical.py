"""The canonical object frame shared by every instance of a category.

Y up, +Z the object's front (a chair's front faces +Z: one sits on it facing +Z; a monitor's screen
faces +Z), +X completes a right-handed frame; metres; the bounding-box centre at the origin. With
every instance in this frame, a rotation means the same for all instances of a category, which is
what a category-level pose estimator (TOPNet) learns.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh

__all__ = ["CATEGORIES", "ObjectInstance", "canonicalize"]

CATEGORIES = ("chair", "table", "monitor", "stool", "box", "backpack", "suitcase", "trashbin", "ball", "toolbox")
"""The categories ProciGen-Video generates (the paper's ten)."""


@dataclass
class ObjectInstance:
    """One object shape. ``mesh`` is canonical (see module doc) and carries vertex colours;
    ``licence`` travels with it into every sequence that uses it."""

    instance_id: str
    category: str
    mesh: trimesh.Trimesh
    source: str
    licence: str
    attribution: str = ""
    meta: dict = field(default_factory=dict)
    textures: tuple = ()
    """the textures of its textured parts (:class:`~intertrack.synth.shading.SurfaceTexture`, each on
    the faces it covers); the vertex colours carry them baked, for what draws no textures."""

    @property
    def extents(self) -> np.ndarray:
        return self.mesh.bounding_box.extents


def canonicalize(mesh: trimesh.Trimesh, *, size_m: tuple[float, float, float] | None = None,
                 rotation: np.ndarray | None = None) -> trimesh.Trimesh:  # fmt: skip
    """Rotate (``rotation`` 3x3 applied to the vertices), scale the bounding box to ``size_m``
    (x, y, z extents in metres) when given, and centre the bounding box on the origin."""
    m = mesh.copy()
    if rotation is not None:
        T = np.eye(4)
        T[:3, :3] = rotation
        m.apply_transform(T)
    if size_m is not None:
        ext = m.bounding_box.extents
        if np.any(ext <= 0):
            raise ValueError("mesh is flat along an axis; cannot scale it to a size")
        m.apply_transform(np.diag([*(np.asarray(size_m, dtype=float) / ext), 1.0]))
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2)
    return m


def canonicalize_textured(mesh: trimesh.Trimesh, textures: tuple = (), **kw) -> tuple[trimesh.Trimesh, tuple]:
    """:func:`canonicalize` for a mesh with part textures (``SurfaceTexture`` with ``faces``): a
    rotation or scale that mirrors the mesh makes trimesh reverse every face's corners, so each
    texture's corner coordinates are reordered to follow their vertices."""
    out = canonicalize(mesh, **kw)
    old_f, new_f = np.asarray(mesh.faces), np.asarray(out.faces)
    if not textures or np.array_equal(old_f, new_f):
        return out, tuple(textures)
    fixed = []
    for t in textures:
        old, new = old_f[t.faces], new_f[t.faces]
        corner = np.argmax(new[:, :, None] == old[:, None, :], axis=2)  # new corner j = old corner corner[j]
        fixed.append(dataclasses.replace(t, uv=np.take_along_axis(t.uv, corner[..., None], axis=1)))
    return out, tuple(fixed)
