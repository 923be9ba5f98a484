"""Maps between two meshes of the same body (e.g. Anny's full and tracking topologies)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from intertrack.ops.mesh import interpolate_barycentric

__all__ = ["TopologyMap", "closest_surface_points"]


def closest_surface_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the closest point on the mesh as (face index (N,), barycentrics (N, 3))."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    closest, _, face_idx = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face_idx], closest)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(-1, keepdims=True)
    return face_idx.astype(np.int64), bary


@dataclass
class TopologyMap:
    """``dst_vertices = map(src_vertices)``: every destination vertex is a barycentric combination of
    one source face (its closest surface point at rest). ``faces_src`` (F, 3), ``face_idx`` (Vd,),
    ``bary`` (Vd, 3)."""

    faces_src: Tensor
    face_idx: Tensor
    bary: Tensor

    @classmethod
    def between(cls, src_vertices: Tensor, src_faces: Tensor, dst_vertices: Tensor) -> TopologyMap:
        fi, bary = closest_surface_points(
            dst_vertices.detach().cpu().double().numpy(),
            src_vertices.detach().cpu().double().numpy(),
            src_faces.cpu().numpy(),
        )
        return cls(src_faces.cpu().long(), torch.from_numpy(fi), torch.from_numpy(bary))

    def __call__(self, src_vertices: Tensor) -> Tensor:
        """(..., Vs, 3) -> (..., Vd, 3); differentiable."""
        dev = src_vertices.device
        return interpolate_barycentric(
            src_vertices, self.faces_src.to(dev), self.face_idx.to(dev), self.bary.to(dev, src_vertices.dtype)
        )

    def to_numpy(self) -> dict[str, np.ndarray]:
        return {"faces_src": self.faces_src.numpy(), "face_idx": self.face_idx.numpy(), "bary": self.bary.numpy()}

    @classmethod
    def from_numpy(cls, d) -> TopologyMap:
        return cls(*(torch.as_tensor(np.asarray(d[k])) for k in ("faces_src", "face_idx", "bary")))
