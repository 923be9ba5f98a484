"""Contacts from the per-frame reconstruction (InterTrack Sec. 3.4), transferred to the tracked
body and the canonical object.

Per frame: the human points within ``threshold`` (normalised units: the frame's human+object
points centred on their mean and divided by twice their max radius, HDM's space; paper and
release: 0.02) of an object point are in contact, with that nearest object point. Each contact
human point is transferred to the nearest vertex of the tracked body, each contact object point to
the nearest point of the tracked object in that frame (an index into its canonical points). Frames
with fewer than ``min_pairs`` distinct pairs have none (release: 5).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from intertrack.ops.knn import nearest

__all__ = ["Contacts", "find_contacts"]


class Contacts(NamedTuple):
    """Contact pairs: ``frame`` (P,), ``human_vertex`` (P,) into the tracked body's vertices,
    ``object_point`` (P,) into the canonical object points; ``distance`` (P,) metres in the
    per-frame reconstruction."""

    frame: np.ndarray
    human_vertex: np.ndarray
    object_point: np.ndarray
    distance: np.ndarray

    def frames_with_contact(self, num_frames: int) -> np.ndarray:
        out = np.zeros(num_frames, dtype=bool)
        out[self.frame] = True
        return out


def _nn(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = nearest(torch.as_tensor(x, dtype=torch.float64)[None], torch.as_tensor(y, dtype=torch.float64)[None])
    return r.dists[0].numpy(), r.idx[0].numpy()


def find_contacts(
    human_points: np.ndarray,
    object_points: np.ndarray,
    body_vertices: np.ndarray,
    object_live: np.ndarray,
    *,
    threshold: float = 0.02,
    min_pairs: int = 5,
) -> Contacts:
    """``human_points`` (T, N, 3), ``object_points`` (T, M, 3): the per-frame reconstruction;
    ``body_vertices`` (T, V, 3): the tracked body; ``object_live`` (T, K, 3): the tracked object's
    canonical points in each frame (same order in every frame). Camera space, metres."""
    t = human_points.shape[0]
    for name, a in [("object_points", object_points), ("body_vertices", body_vertices), ("object_live", object_live)]:
        if a.shape[0] != t or a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"{name} must be ({t}, *, 3), got {a.shape}")
    from scipy.spatial import cKDTree

    rows = []
    for i in range(t):
        allp = np.concatenate([human_points[i], object_points[i]])
        size = 2 * np.linalg.norm(allp - allp.mean(0), axis=1).max()
        # only human points within the threshold matter: a bounded search prunes the rest
        d, k = cKDTree(object_points[i]).query(human_points[i], k=1, distance_upper_bound=threshold * size)
        sel = np.nonzero(np.isfinite(d))[0]
        if len(sel) < min_pairs:
            continue
        _, hv = _nn(human_points[i][sel], body_vertices[i])
        _, op = _nn(object_points[i][k[sel]], object_live[i])
        pairs, first = np.unique(np.stack([hv, op], 1), axis=0, return_index=True)
        if len(pairs) < min_pairs:
            continue
        rows.append((np.full(len(pairs), i), pairs[:, 0], pairs[:, 1], d[sel][first]))
    if not rows:
        e = np.zeros(0, dtype=np.int64)
        return Contacts(e, e, e, np.zeros(0))
    f, h, o, d = (np.concatenate(c) for c in zip(*rows, strict=True))
    return Contacts(f.astype(np.int64), h.astype(np.int64), o.astype(np.int64), d.astype(np.float64))
