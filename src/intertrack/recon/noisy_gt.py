"""``noisy-gt``: a benchmark reconstruction source made from a sequence's ground truth.

It produces, per frame, unordered human and object points shaped like HDM's output, so the
tracking stages can be benchmarked before (and independently of) HDM:

- random surface samples with no correspondence across frames (``num_points`` per part);
- Gaussian noise and occasional holes (:class:`~intertrack.recon.corruption.PointCorruption`);
- a per-frame error of HDM's normalised space: both parts scaled by ``1 + N(0, scale_jitter)``
  about the frame's GT centre and shifted by ``N(0, translation_jitter)`` x the frame's radius
  (HDM maps its output back with an estimated centre and radius, so this error is shared by the
  human and the object);
- where the object is hidden by the person (its pixel is in ``object_full_mask`` but not in
  ``object_mask``), the hidden part is missing (probability ``occluded_missing``) or wrongly
  completed (``occluded_wrong``: shifted by ``wrong_offset`` x the object radius in a random
  direction), as HDM guesses unseen parts from its category prior.

``severity`` scales every noise, jitter and probability (1 = the documented defaults; 0 = exact
samples). The defaults were calibrated so that the per-frame points score about as HDM does on
BEHAVE (F@1cm, normalized protocol, human / object / combined: HDM 0.39 / 0.51 / 0.46; noisy-gt on
the ProciGen-Video test sequence ``00004_box_hold``: 0.47 / 0.43 / 0.49). It is a benchmark tool, named as such in every output (``source = "noisy-gt"``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from intertrack.data.sequence import IntertrackSequence
from intertrack.ops.mesh import sample_surface
from intertrack.recon.corruption import PointCorruption, corrupt_points
from intertrack.recon.points import PointsSeq

__all__ = ["NoisyGTConfig", "noisy_gt_points"]


@dataclass(frozen=True)
class NoisyGTConfig:
    """Settings of the ``noisy-gt`` source (defaults: severity 1)."""

    num_points: int = 8192
    """points per part per frame (HDM: 8,192 human + 8,192 object)."""
    severity: float = 1.0
    """multiplies every noise, jitter and probability below (0 = exact samples)."""
    noise: float = 0.015
    """Gaussian noise std, fraction of each part's radius (~1.3 cm on a body)."""
    holes: int = 1
    """most holes per part per frame."""
    hole_prob: float = 0.3
    """probability of each hole."""
    hole_radius: tuple[float, float] = (0.08, 0.2)
    """hole radius range, fraction of the part's radius."""
    scale_jitter: float = 0.04
    """std of the per-frame scale error of the normalised space."""
    translation_jitter: float = 0.04
    """std of the per-frame translation error, fraction of the frame's radius (both parts)."""
    occluded_missing: float = 0.5
    """probability that the person-occluded part of the object is missing in a frame."""
    occluded_wrong: float = 0.3
    """probability that it is wrongly completed instead."""
    wrong_offset: float = 0.15
    """shift of a wrong completion, fraction of the object radius."""
    seed: int = 0
    """random seed (same seed, same points)."""

    def __post_init__(self) -> None:
        if self.num_points < 16:
            raise ValueError(f"num_points must be >= 16, got {self.num_points}")
        if self.severity < 0:
            raise ValueError(f"severity must be >= 0, got {self.severity}")
        if self.occluded_missing + self.occluded_wrong > 1 + 1e-9:
            raise ValueError("occluded_missing + occluded_wrong must be <= 1")

    def corruption(self) -> PointCorruption:
        s = self.severity
        return PointCorruption(noise=self.noise * s, holes=self.holes, hole_prob=min(1.0, self.hole_prob * s),
                               hole_radius=self.hole_radius)  # fmt: skip


def _occluded(points_cam: np.ndarray, K: np.ndarray, full: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(N,) True where a point projects into the object's full mask but not its visible mask."""
    z = np.clip(points_cam[:, 2], 1e-6, None)
    u = np.rint(K[0, 0] * points_cam[:, 0] / z + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * points_cam[:, 1] / z + K[1, 2]).astype(int)
    h, w = full.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    occ = np.zeros(len(points_cam), dtype=bool)
    ui, vi = u[inside], v[inside]
    occ[inside] = full[vi, ui] & ~visible[vi, ui]
    return occ


def noisy_gt_points(seq: IntertrackSequence, cfg: NoisyGTConfig | None = None, *, progress: bool = False) -> PointsSeq:
    """Per-frame HDM-like points from the GT of ``seq`` (needs ``gt/``; object occlusion needs
    ``object_full_mask.png``, else the object is treated as fully visible)."""
    from tqdm import tqdm

    cfg = cfg or NoisyGTConfig()
    hum, obj = seq.gt_human(), seq.gt_object()
    if hum is None or obj is None:
        raise FileNotFoundError(f"{seq.root}: noisy-gt needs gt/human.npz and gt/object.npz")
    g = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    s = cfg.severity
    n = cfg.num_points
    K = seq.camera.K
    hv = torch.as_tensor(hum.vertices, dtype=torch.float64)
    ov = torch.as_tensor(obj.vertices_cam(), dtype=torch.float64)
    hs = sample_surface(hv, torch.as_tensor(hum.faces, dtype=torch.long), n, generator=g).points
    os_ = sample_surface(ov, torch.as_tensor(obj.faces, dtype=torch.long), n, generator=g).points
    corr = cfg.corruption()
    human_out, object_out = [], []
    n_missing = n_wrong = 0
    for i in tqdm(range(len(seq)), desc="noisy-gt", disable=not progress, unit="frame"):
        o = os_[i].numpy()
        frame = seq.frame(i)
        if frame.object_full_mask is not None:
            occ = _occluded(o, K, frame.object_full_mask, frame.object_mask)
            if occ.any() and not occ.all():
                u = rng.random()
                if u < cfg.occluded_missing * s:
                    o = o[~occ]
                    n_missing += 1
                elif u < (cfg.occluded_missing + cfg.occluded_wrong) * s:
                    radius = np.linalg.norm(o - o.mean(0), axis=1).max()
                    d = rng.normal(size=3)
                    o = o.copy()
                    o[occ] += cfg.wrong_offset * radius * d / np.linalg.norm(d)
                    n_wrong += 1
        # back to N points: repeat random kept points (a reconstruction always outputs N)
        o = o[rng.integers(0, len(o), n)] if len(o) != n else o
        h = corrupt_points(hs[i : i + 1], corr, generator=g)[0].numpy()
        o = corrupt_points(torch.as_tensor(o)[None], corr, generator=g)[0].numpy()
        allp = np.concatenate([h, o])
        c = allp.mean(0)
        r = np.linalg.norm(allp - c, axis=1).max()
        ds = rng.normal() * cfg.scale_jitter * s
        dt = rng.normal(size=3) * cfg.translation_jitter * s * r
        human_out.append(c + (1 + ds) * (h - c) + dt)
        object_out.append(c + (1 + ds) * (o - c) + dt)
    info = {"config": asdict(cfg), "frames_object_part_missing": n_missing, "frames_object_part_wrong": n_wrong}
    return PointsSeq(np.stack(human_out), np.stack(object_out), "noisy-gt", info)


def exact_config(cfg: NoisyGTConfig | None = None) -> NoisyGTConfig:
    """The same sampling with every corruption off (severity 0)."""
    return replace(cfg or NoisyGTConfig(), severity=0.0)
