"""Training pairs for CorrAE: corrupted surface samples of a body -> its tracking-mesh vertices.

Bodies come from the body model's plausible random poses and shapes, optionally mixed with the GT
bodies of ProciGen-Video training sequences (interaction poses: carrying, sitting, pushing). Every
training input is re-oriented at random (the paper's key to handling any orientation) with
:func:`view_rotations`: most as a camera sees a person (upright in OpenCV camera space, any
heading, camera pitch and roll), the rest uniformly over SO(3). Training on uniform rotations only
was tried first: in 400 steps the network did not leave the mean body (26 cm v2v), since most
of its capacity goes to orientations a camera never shows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from intertrack.body import BodyParams, load_body_model
from intertrack.data.sequence import find_sequences
from intertrack.ops.mesh import sample_surface
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle, random_rotations
from intertrack.recon.corruption import PointCorruption, corrupt_points

__all__ = ["BodyPointSampler", "load_procigen_bodies", "view_rotations"]

# OpenCV camera (Y down, Z forward) from the canonical frame (Y up, Z towards the camera)
_FLIP = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))


def view_rotations(
    n: int, generator: torch.Generator, *, any_fraction: float = 0.2, max_pitch_deg: float = 35.0, roll_sd_deg: float = 10.0
) -> Tensor:
    """(n, 3, 3) rotations taking an upright body (canonical frame, Y up) into camera space:
    heading uniform, camera pitch uniform in +-``max_pitch_deg``, roll normal(0, ``roll_sd_deg``);
    a share ``any_fraction`` is uniform over SO(3) instead."""
    f64 = torch.float64
    u = torch.rand(n, 3, generator=generator, dtype=f64)
    yaw = (2 * u[:, 0] - 1) * torch.pi
    pitch = (2 * u[:, 1] - 1) * torch.pi * max_pitch_deg / 180
    roll = torch.randn(n, generator=generator, dtype=f64) * torch.pi * roll_sd_deg / 180
    zeros = torch.zeros(n, dtype=f64)
    R = (_FLIP @ axis_angle_to_matrix(torch.stack([pitch, zeros, zeros], -1))
         @ axis_angle_to_matrix(torch.stack([zeros, zeros, roll], -1)) @ axis_angle_to_matrix(torch.stack([zeros, yaw, zeros], -1)))  # fmt: skip
    uniform = random_rotations(n, generator=generator, dtype=f64)
    pick = torch.rand(n, generator=generator, dtype=f64) < any_fraction
    return torch.where(pick[:, None, None], uniform, R)

# HDM-like corruption used for training (noise 0-2% of the radius, up to two holes)
TRAIN_CORRUPTION = PointCorruption(noise=0.0, noise_max=0.02, holes=2, hole_prob=0.4, hole_radius=(0.08, 0.25),
                                   outliers=0.0)  # fmt: skip


def load_procigen_bodies(dataset: str | Path, split: str = "train", body_model: str = "anny") -> BodyParams:
    """GT body parameters of every frame of the finished sequences of a ProciGen-Video dataset split
    (:func:`intertrack.data.sequence.find_sequences`)."""
    root = Path(dataset)
    items = []
    for seq in find_sequences(root, split):
        meta = json.loads((seq / "sequence.json").read_text())
        if meta.get("body_model") != body_model:
            continue
        with np.load(seq / "gt" / "human.npz") as d:
            items.append(BodyParams.from_numpy(d, "param_"))
    if not items:
        raise ValueError(f"{root}: no {split} sequences with body model {body_model!r}")
    return BodyParams.cat(items)


class BodyPointSampler:
    """Training pairs for CorrAE.

    ``bank(n, generator)`` draws ``n`` upright bodies once (clean surface samples (n, 2 x num_points, 3)
    of the full mesh and tracking-mesh vertices (n, V, 3)); ``from_bank(...)`` then makes each
    training batch from the bank with a fresh random view rotation, a fresh subset of the
    samples and fresh corruption, so every step sees new inputs at the cost of a few tensor ops
    instead of a body-model forward pass (``from_bank_seeded``: the same with each sample's randomness
from its own seed, as training draws them). ``sample(batch, generator)`` does both for one batch.
    """

    def __init__(
        self,
        *,
        body_model: str = "anny",
        num_points: int = 1024,
        corruption: PointCorruption = TRAIN_CORRUPTION,
        procigen: BodyParams | None = None,
        procigen_fraction: float = 0.3,
    ):
        self.full = load_body_model(body_model)
        self.tracking = load_body_model(body_model, topology="tracking") if body_model == "anny" else self.full
        self.num_points = num_points
        self.corruption = corruption
        self.procigen = procigen
        self.procigen_fraction = procigen_fraction if procigen is not None else 0.0

    def _params(self, batch: int, g: torch.Generator) -> BodyParams:
        """Upright bodies (canonical frame, Y up, any heading)."""
        params = self.full.random_params(batch, generator=g, orientation="upright")
        k = round(self.procigen_fraction * batch)
        if k > 0 and self.procigen is not None:
            idx = torch.randint(0, self.procigen.batch_size, (k,), generator=g)
            pg = self.procigen[idx].to(dtype=self.full.dtype)
            # camera space (Y down) -> upright
            pg.global_orient = matrix_to_axis_angle(_FLIP.to(pg.global_orient.dtype) @ axis_angle_to_matrix(pg.global_orient))
            pg.transl = torch.zeros_like(pg.transl)
            pg.scale = torch.ones_like(pg.scale)
            params = BodyParams.cat([params[: batch - k], pg])
        return params

    @torch.no_grad()
    def bank(self, n: int, generator: torch.Generator, *, chunk: int = 64, progress: bool = False) -> tuple[Tensor, Tensor]:
        """Clean pairs: surface samples (n, 2 x num_points, 3) and tracking vertices (n, V, 3)."""
        from tqdm import tqdm

        pts, tgt = [], []
        for i in tqdm(range(0, n, chunk), desc="corrae bodies", disable=not progress, unit="chunk"):
            params = self._params(min(chunk, n - i), generator)
            full_v = self.full(params).vertices
            pts.append(sample_surface(full_v, self.full.faces, 2 * self.num_points, generator=generator).points.float())
            tgt.append((self.tracking(params).vertices if self.tracking is not self.full else full_v).float())
        return torch.cat(pts), torch.cat(tgt)

    @torch.no_grad()
    def from_bank(self, points: Tensor, targets: Tensor, batch: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """A corrupted batch seen from a random view (:func:`view_rotations`): points (B, num_points, 3),
        vertices (B, V, 3)."""
        idx = torch.randint(0, points.shape[0], (batch,), generator=generator)
        pts, tgt = points[idx], targets[idx]
        R = view_rotations(batch, generator).to(pts.dtype)
        pts, tgt = pts @ R.transpose(1, 2), tgt @ R.transpose(1, 2)
        sub = torch.argsort(torch.rand(batch, pts.shape[1], generator=generator), dim=1)[:, : self.num_points]
        pts = torch.gather(pts, 1, sub[..., None].expand(-1, -1, 3))
        return corrupt_points(pts, self.corruption, generator=generator), tgt

    @torch.no_grad()
    def from_bank_seeded(self, points: Tensor, targets: Tensor, indices: np.ndarray, seeds: np.ndarray) -> tuple[Tensor, Tensor]:
        """As :meth:`from_bank` for the bank entries ``indices``, each sample's view, subset and
        corruption drawn from its own seed (so a batch is the same however it is split)."""
        pts, tgt = [], []
        for i, seed in zip(indices, seeds, strict=True):
            g = torch.Generator().manual_seed(int(seed))
            R = view_rotations(1, g).to(points.dtype)
            p, t = points[int(i)][None] @ R.transpose(1, 2), targets[int(i)][None] @ R.transpose(1, 2)
            sub = torch.argsort(torch.rand(1, p.shape[1], generator=g), dim=1)[:, : self.num_points]
            p = torch.gather(p, 1, sub[..., None].expand(-1, -1, 3))
            pts.append(corrupt_points(p, self.corruption, generator=g))
            tgt.append(t)
        return torch.cat(pts), torch.cat(tgt)

    def sample(self, batch: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        return self.from_bank(*self.bank(batch, generator), batch, generator)
