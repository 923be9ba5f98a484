"""PVCNN (Liu et al., NeurIPS 2019) in pure PyTorch: point-voxel convolutions for point clouds.

A :class:`PVConv` layer has two branches whose outputs are summed: a *voxel* branch (average the
point features into an R^3 grid, 3D convolutions, trilinear interpolation back to the points)
for neighbourhood context, and a *point* branch (a shared per-point MLP) for fine detail.
Points are expected in a normalised frame, inside the cube [-1, 1]^3 (CorrAE puts its input in the
unit ball); points outside are clamped to the border voxels.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor, nn

from intertrack.ops.pointnet2 import sparse_weighted_sum, use_sparse

__all__ = ["PVCNNEncoder", "PVConv", "devoxelize", "voxelize"]


def _grid_coords(points: Tensor, resolution: int) -> Tensor:
    """(B, N, 3) in [-1, 1] -> continuous voxel coordinates in [0, R-1]."""
    return ((points.clamp(-1, 1) + 1) * 0.5 * (resolution - 1))


def voxelize(
    features: Float[Tensor, "B C N"], points: Float[Tensor, "B N 3"], resolution: int
) -> Float[Tensor, "B C R R R"]:
    """Average of the features of the points that fall in each voxel (nearest voxel centre);
    empty voxels are zero. Grid axes are (x, y, z) -> dims (2, 3, 4)."""
    b, c, n = features.shape
    idx3 = _grid_coords(points, resolution).round().long()
    flat = (idx3[..., 0] * resolution + idx3[..., 1]) * resolution + idx3[..., 2]  # (B, N)
    r3 = resolution**3
    sums = features.new_zeros(b, c, r3).scatter_add_(2, flat[:, None].expand(-1, c, -1), features)
    counts = features.new_zeros(b, 1, r3).scatter_add_(2, flat[:, None], features.new_ones(b, 1, n))
    return (sums / counts.clamp_min(1)).reshape(b, c, resolution, resolution, resolution)


def _corners(points: Tensor, r: int) -> tuple[Tensor, Tensor]:
    """The 8 voxels around each point: flat indices into an R^3 grid (B, N, 8) and their trilinear
    weights (B, N, 8)."""
    g = _grid_coords(points, r)
    lo = g.floor().clamp(0, r - 2)
    frac = g - lo
    lo = lo.long()
    base = (lo[..., 0] * r + lo[..., 1]) * r + lo[..., 2]
    fx, fy, fz = frac.unbind(-1)
    idx, w = [], []
    for dx in (0, 1):
        wx = fx if dx else 1 - fx
        for dy in (0, 1):
            wxy = wx * (fy if dy else 1 - fy)
            for dz in (0, 1):
                idx.append(base + (dx * r + dy) * r + dz)
                w.append(wxy * (fz if dz else 1 - fz))
    return torch.stack(idx, -1), torch.stack(w, -1)


def devoxelize(grid: Float[Tensor, "B C R R R"], points: Float[Tensor, "B N 3"]) -> Float[Tensor, "B C N"]:
    """Trilinear interpolation of the grid at the points (same frame as :func:`voxelize`).

    On a CPU, with points that need no gradient (the networks' inputs): the 8 corner weights as one
    sparse matrix times the channels-last grid (:func:`~intertrack.ops.pointnet2.sparse_weighted_sum`;
    2-8x faster than gathers forward, 2-6x forward + backward at CorrAE's sizes,
    ``benchmarks/bench_pointops.py``). Otherwise a gather of the 8 surrounding voxels (differentiable
    in the points too; cheaper to differentiate on a CPU than grid_sample)."""
    if not use_sparse(grid, points):  # points with a gradient give weights with one
        return _devoxelize_gather(grid, points)
    b, c, r = grid.shape[:3]
    idx, w = _corners(points, r)
    return sparse_weighted_sum(grid.permute(0, 2, 3, 4, 1).reshape(b, r**3, c), idx, w).transpose(1, 2)


def _devoxelize_gather(grid: Tensor, points: Tensor) -> Tensor:
    b, c, r = grid.shape[:3]
    idx, w = _corners(points, r)
    flat_grid = grid.reshape(b, c, -1)
    out = 0
    for k in range(8):
        out = out + torch.gather(flat_grid, 2, idx[:, None, :, k].expand(-1, c, -1)) * w[:, None, :, k]
    return out


def _point_mlp(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, 1), nn.GroupNorm(8, c_out), nn.LeakyReLU(0.1))


class PVConv(nn.Module):
    """Point-voxel convolution: voxel branch (two 3x3x3 convs at ``resolution``) + point MLP."""

    def __init__(self, c_in: int, c_out: int, resolution: int):
        super().__init__()
        self.resolution = resolution
        self.voxel = nn.Sequential(
            nn.Conv3d(c_in, c_out, 3, padding=1), nn.GroupNorm(8, c_out), nn.LeakyReLU(0.1),
            nn.Conv3d(c_out, c_out, 3, padding=1), nn.GroupNorm(8, c_out), nn.LeakyReLU(0.1),
        )  # fmt: skip
        self.point = _point_mlp(c_in, c_out)

    def forward(self, features: Float[Tensor, "B C N"], points: Float[Tensor, "B N 3"]) -> Float[Tensor, "B D N"]:
        v = self.voxel(voxelize(features, points, self.resolution))
        return devoxelize(v, points) + self.point(features)


class PVCNNEncoder(nn.Module):
    """Points (B, N, 3) in [-1, 1]^3 -> a global latent vector (B, latent_dim).

    PVConv layers (channels ``widths`` at ``resolutions``), then two point convolutions on the
    concatenated multi-scale features, a max over the points and a linear layer to ``latent_dim``
    (as CorrAE's encoder in the paper: PVCNN features compressed by two extra point convolutions
    to 1024-d). The grids are small (12/8/4) so that training runs on a CPU.
    """

    def __init__(
        self,
        *,
        widths: tuple[int, ...] = (32, 64, 128),
        resolutions: tuple[int, ...] = (12, 8, 4),
        latent_dim: int = 1024,
        hidden: int = 128,
    ):
        super().__init__()
        if len(widths) != len(resolutions):
            raise ValueError("widths and resolutions must have the same length")
        layers, c = [], 3
        for w, r in zip(widths, resolutions, strict=True):
            layers.append(PVConv(c, w, r))
            c = w
        self.layers = nn.ModuleList(layers)
        self.head = nn.Sequential(_point_mlp(sum(widths), hidden), nn.Conv1d(hidden, hidden * 2, 1))
        self.out = nn.Linear(hidden * 2, latent_dim)
        self.latent_dim = latent_dim

    def forward(self, points: Float[Tensor, "B N 3"]) -> Float[Tensor, "B L"]:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        f = points.transpose(1, 2)
        feats = []
        for layer in self.layers:
            f = layer(f, points)
            feats.append(f)
        pooled = self.head(torch.cat(feats, 1)).max(-1).values
        return self.out(pooled)
