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
from torch import Tensor

from intertrack.ops.knn import nearest

__all__ = ["ObjectSDF"]


class ObjectSDF:
    """Signed distance (negative inside) to a canonical object mesh."""

    def __init__(self, mesh: trimesh.Trimesh, *, resolution: int = 96, num_samples: int = 60_000, seed: int = 0):
        pts, fi = trimesh.sample.sample_surface(mesh, num_samples, seed=seed)
        self.samples = torch.tensor(pts, dtype=torch.float32)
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

    def __call__(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(dist, signed dist, outward normal of the nearest sample) for canonical points (..., 3)."""
        flat = points.reshape(-1, 3)
        nn = nearest(flat[None], self.samples.to(flat)[None])
        d = nn.dists[0]
        s, n = self.samples.to(flat)[nn.idx[0]], self.normals.to(flat)[nn.idx[0]]
        ijk = torch.floor((flat.detach() - torch.as_tensor(self.origin, dtype=flat.dtype)) / self.voxel).long()
        in_grid = ((ijk >= 0) & (ijk < torch.as_tensor(self.shape))).all(-1)
        ijk = ijk.clamp(min=torch.zeros(3, dtype=torch.long), max=torch.as_tensor(self.shape) - 1)
        inside = self.inside[ijk[:, 0], ijk[:, 1], ijk[:, 2]] & in_grid
        on_surface = self.surface[ijk[:, 0], ijk[:, 1], ijk[:, 2]] & in_grid
        normal_sign = torch.where(((flat - s) * n).sum(-1) < 0, -1.0, 1.0).to(flat)
        sign = torch.where(inside, -1.0, torch.where(on_surface, normal_sign, 1.0)).to(flat)
        shp = points.shape[:-1]
        return d.reshape(shp), (sign * d).reshape(shp), n.reshape(*shp, 3)
