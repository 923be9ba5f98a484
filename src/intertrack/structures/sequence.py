"""Frames and ground truth of an interaction sequence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Frame", "HumanGT", "ObjectGT"]


@dataclass
class Frame:
    """One frame: ``rgb`` (H, W, 3) uint8; masks (H, W) bool of the *visible* parts;
    ``object_full_mask`` (unoccluded object) and ``depth`` (H, W) float32 metres (0 = none) exist
    for synthetic data only."""

    rgb: np.ndarray
    human_mask: np.ndarray
    object_mask: np.ndarray
    object_full_mask: np.ndarray | None = None
    depth: np.ndarray | None = None


@dataclass
class HumanGT:
    """Per-frame body: ``vertices`` (T, V, 3) camera space, ``faces`` (F, 3), ``joints`` (T, 25, 3),
    and the body-model parameters that produced them (``params``: flat arrays, see BodyParams)."""

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    body_model: str
    params: dict[str, np.ndarray]


@dataclass
class ObjectGT:
    """``vertices_cam[i] = scale[i] * canonical_vertices @ R[i].T + t[i]``."""

    canonical_vertices: np.ndarray
    faces: np.ndarray
    R: np.ndarray
    t: np.ndarray
    scale: np.ndarray

    def vertices_cam(self, i: int | slice | None = None) -> np.ndarray:
        sl = slice(None) if i is None else i
        R, t, s = self.R[sl], self.t[sl], self.scale[sl]
        v = np.einsum("...ij,vj->...vi", R, self.canonical_vertices)
        return np.asarray(s)[..., None, None] * v + np.asarray(t)[..., None, :]
