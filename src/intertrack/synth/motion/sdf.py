"""A robust signed distance to an object mesh, for meshes that are not watertight or are unions of
overlapping parts (procedural shapes, furniture models).

Magnitude: the exact distance to the nearest of many surface samples (KD-tree; differentiable in
the query points). Sign: an inside/outside voxel grid made by filling the holes of the voxelised
surface (``scipy.ndimage.binary_fill_holes``); in the voxels the surface itself crosses, the sign
comes from the nearest sample's normal.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree
from torch import Tensor

__all__ = ["ObjectSDF"]


class ObjectSDF:
    """Signed distance (negative inside) to a canonical object mesh."""

    def __init__(self, mesh: trimesh.Trimesh, *, resolution: int = 96, num_samples: int = 60_000, seed: int = 0):
        pts, fi = trimesh.sample.sample_surface(mesh, num_samples, seed=seed)
        self.samples = torch.tensor(pts, dtype=torch.float32)
        self._tree = cKDTree(pts)  # built once: every query of an optimisation reuses it
        self.normals = torch.tensor(mesh.face_normals[fi], dtype=torch.float32)
        lo, hi = mesh.bounds
        self.voxel = float((hi - lo).max()) / resolution
        self.origin = lo - 2 * self.voxel
        shape = np.ceil((hi - lo) / self.voxel).astype(int) + 5
        n_dense = int(min(2_000_000, max(num_samples, 8 * mesh.area / self.voxel**2)))
        dense, _ = trimesh.sample.sample_surface(mesh, n_dense, seed=seed + 1)
        surf = np.zeros(shape, bool)
        ijk = np.floor((dense - self.origin) / self.voxel).astype(int)
        surf[tuple(ijk.T)] = True
        surf = ndimage.binary_dilation(surf)  # closes the gaps a random sampling leaves in the shell
        solid = ndimage.binary_fill_holes(surf)
        self.inside = torch.from_numpy(solid & ~surf)
        self.surface = torch.from_numpy(surf)
        self.shape = shape

    def _voxels(self, flat: Tensor) -> tuple[Tensor, Tensor]:
        """(inside, on_surface) of the voxel of every point (N, 3): False outside the grid."""
        ijk = torch.floor((flat.detach() - torch.as_tensor(self.origin, dtype=flat.dtype)) / self.voxel).long()
        in_grid = ((ijk >= 0) & (ijk < torch.as_tensor(self.shape))).all(-1)
        ijk = ijk.clamp(min=torch.zeros(3, dtype=torch.long), max=torch.as_tensor(self.shape) - 1)
        return (self.inside[ijk[:, 0], ijk[:, 1], ijk[:, 2]] & in_grid,
                self.surface[ijk[:, 0], ijk[:, 1], ijk[:, 2]] & in_grid)  # fmt: skip

    def nearest_index(self, points: Tensor, max_distance: float | None = None) -> Tensor:
        """Index of the nearest surface sample of every point (..., 3) (no gradient). With
        ``max_distance``, points outside the object and farther than that from its surface get -1
        (the search prunes them early: 5-7x faster when most points are far); points inside are
        always searched, however deep."""
        flat = points.detach().reshape(-1, 3).cpu().double().numpy()
        if max_distance is None:
            _, idx = self._tree.query(flat, k=1, workers=-1)
        else:
            d, idx = self._tree.query(flat, k=1, workers=-1, distance_upper_bound=max_distance)
            far = np.flatnonzero(~np.isfinite(d))
            deep = far[self._voxels(torch.from_numpy(flat[far]))[0].numpy()]  # deeper inside than max_distance
            if len(deep):
                idx[deep] = self._tree.query(flat[deep], k=1, workers=-1)[1]
            idx[np.setdiff1d(far, deep, assume_unique=True)] = -1
        return torch.from_numpy(idx).to(device=points.device, dtype=torch.long).reshape(points.shape[:-1])

    def __call__(self, points: Tensor, idx: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """(dist, signed dist, outward normal of the nearest sample) for canonical points (..., 3).
        ``idx``: nearest-sample indices from an earlier :meth:`nearest_index` of nearby points (an
        optimisation re-searches only every few steps); searched here if not given."""
        flat = points.reshape(-1, 3)
        idx = self.nearest_index(flat) if idx is None else idx.reshape(-1)
        s, n = self.samples.to(flat)[idx], self.normals.to(flat)[idx]
        d = (flat - s).square().sum(-1).clamp_min(1e-18).sqrt()  # differentiable in the points
        inside, on_surface = self._voxels(flat)
        normal_sign = torch.where(((flat - s) * n).sum(-1) < 0, -1.0, 1.0).to(flat)
        sign = torch.where(inside, -1.0, torch.where(on_surface, normal_sign, 1.0)).to(flat)
        shp = points.shape[:-1]
        return d.reshape(shp), (sign * d).reshape(shp), n.reshape(*shp, 3)
