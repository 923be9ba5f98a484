"""The four evaluation protocols of DESIGN.md, each scoring a whole sequence for the human, the
object and both combined.

- ``normalized`` (official HDM/InterTrack code): per frame, the GT human and object samples are
  centred on their joint mean and divided by twice their max radius; the prediction is mapped with
  the same GT centre and scale. F-scores at 0.005/0.01/0.02/0.05 of that size; Chamfer in those units.
- ``procrustes-frame`` (CHORE): one similarity per frame aligning the combined prediction to the
  combined GT; F-scores in metres; Chamfer in cm.
- ``procrustes-window`` (VisTracker): one similarity per window of 300 frames over all of its frames'
  combined points; 10,000 samples per part; Chamfer in cm.
- ``metric``: no alignment; F-scores in metres, Chamfer in cm.

Every protocol reports, per part and threshold, ``fscore@t`` with its ``precision@t`` (share of the
prediction within t of the GT) and ``recall@t`` (share of the GT within t of the prediction): a
clean surface in the wrong place loses both; a noisy cloud gains recall by its spread.

Alignment uses known correspondence (Umeyama on vertices) when the prediction and the GT share a
topology (``corresponding=True``), else similarity ICP on the sampled points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from intertrack.eval.metrics import fscore_from_distances
from intertrack.ops.align import Similarity, apply_similarity, icp_similarity, similarity_align
from intertrack.ops.knn import distances_at, kd_trees, nearest_indices_pair
from intertrack.ops.mesh import sample_surface

__all__ = ["PROTOCOLS", "Part", "SequenceScores", "align_windows", "evaluate_protocols", "evaluate_sequence", "frame_scores", "part_distances"]

PROTOCOLS = ("normalized", "procrustes-frame", "procrustes-window", "metric")
PARTS = ("human", "object", "combined")
DEFAULT_THRESHOLDS = {
    "normalized": (0.005, 0.01, 0.02, 0.05),
    "procrustes-frame": (0.005, 0.01, 0.02, 0.05),
    "procrustes-window": (0.005, 0.01, 0.02, 0.05),
    "metric": (0.005, 0.01, 0.02, 0.05),
}


@dataclass
class Part:
    """One part of a sequence: per-frame ``vertices`` (T, V, 3) in camera space and, for a mesh,
    its ``faces`` (F, 3); ``faces=None`` means the vertices are a point cloud."""

    vertices: Tensor
    faces: Tensor | None = None

    def __post_init__(self) -> None:
        v = self.vertices
        if isinstance(v, np.ndarray) and not v.flags.writeable:  # e.g. read-only views of loaded arrays
            v = v.copy()
        self.vertices = torch.as_tensor(v, dtype=torch.float64)
        if self.vertices.ndim != 3 or self.vertices.shape[-1] != 3:
            raise ValueError(f"Part.vertices must be (T, V, 3), got {tuple(self.vertices.shape)}")
        if not torch.isfinite(self.vertices).all():
            raise ValueError("Part.vertices contain NaN or inf")
        if self.faces is not None:
            self.faces = torch.as_tensor(self.faces, dtype=torch.long)

    def samples(self, n: int, generator: torch.Generator) -> Tensor:
        """(T, n, 3) surface samples for a mesh; for points, a random subset of n (drawn with
        replacement when there are fewer, so that every part weighs n points in the combined
        scores and in the Procrustes alignments)."""
        if self.faces is not None:
            return sample_surface(self.vertices, self.faces, n, generator=generator).points
        t, v, _ = self.vertices.shape
        if v == n:
            return self.vertices
        if v < n:
            idx = torch.randint(0, v, (t, n), generator=generator)
        else:
            idx = torch.stack([torch.randperm(v, generator=generator)[:n] for _ in range(t)])
        return torch.gather(self.vertices, 1, idx[..., None].expand(-1, -1, 3))


@dataclass
class SequenceScores:
    """Per-frame scores (``per_frame[part][metric]``: (T,) arrays) and their means (``mean``)."""

    protocol: str
    thresholds: tuple[float, ...]
    units: str
    per_frame: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def mean(self) -> dict[str, dict[str, float]]:
        return {p: {k: float(np.mean(v)) for k, v in m.items()} for p, m in self.per_frame.items()}

    def to_json(self) -> dict:
        return {"protocol": self.protocol, "thresholds": list(self.thresholds), "units": self.units, "mean": self.mean,
                "num_frames": len(next(iter(self.per_frame["human"].values())))}


def _normalize_frames(gt_h: Tensor, gt_o: Tensor) -> tuple[Tensor, Tensor]:
    allp = torch.cat([gt_h, gt_o], dim=1)
    c = allp.mean(1, keepdim=True)
    r = (allp - c).norm(dim=-1).amax(1)
    return c, 2 * r


def part_distances(ph: Tensor, po: Tensor, gh: Tensor, go: Tensor) -> dict[str, tuple[Tensor, Tensor]]:
    """Nearest-neighbour distances prediction -> GT and GT -> prediction, (T, N) each, of the human
    (``ph`` to ``gh``), the object and both combined (the points of both parts against both parts',
    in the order human then object): the same as searching each pair of sets, but the combined
    distances come from the parts' trees with :func:`~intertrack.ops.knn.nearest_indices_pair` (the
    other part is searched only where it could be nearer), not from two searches of twice the size."""
    trees = {"ph": kd_trees(ph), "po": kd_trees(po), "gh": kd_trees(gh), "go": kd_trees(go)}
    sets = {"ph": ph, "po": po, "gh": gh, "go": go}

    def pair(x: Tensor, own: str, other: str) -> tuple[Tensor, Tensor]:
        return nearest_indices_pair(x, sets[own], sets[other], trees1=trees[own], trees2=trees[other])

    def swap(idx: Tensor, n_own: int, n_other: int) -> Tensor:
        """An index into cat([own, other]) as an index into cat([other, own])."""
        return torch.where(idx < n_own, idx + n_other, idx - n_own)

    (ph_g, ph_all), (po_g, po_all) = pair(ph, "gh", "go"), pair(po, "go", "gh")
    (gh_p, gh_all), (go_p, go_all) = pair(gh, "ph", "po"), pair(go, "po", "ph")
    gt_c, pred_c = torch.cat([gh, go], 1), torch.cat([ph, po], 1)
    return {
        "human": (distances_at(ph, gh, ph_g), distances_at(gh, ph, gh_p)),
        "object": (distances_at(po, go, po_g), distances_at(go, po, go_p)),
        "combined": (torch.cat([distances_at(ph, gt_c, ph_all), distances_at(po, gt_c, swap(po_all, go.shape[1], gh.shape[1]))], 1),
                     torch.cat([distances_at(gh, pred_c, gh_all), distances_at(go, pred_c, swap(go_all, po.shape[1], ph.shape[1]))], 1)),
    }  # fmt: skip


ICP_POINTS = 2048  # ICP estimates the similarity on a random subset of at most this many points per side (the scores use all samples)


def _align(pred: Tensor, gt: Tensor, corr: tuple[Tensor, Tensor] | None, g: torch.Generator) -> Similarity:
    if corr is not None:
        return similarity_align(*corr)
    if pred.shape[0] > ICP_POINTS:
        pred = pred[torch.randperm(pred.shape[0], generator=g)[:ICP_POINTS]]
    if gt.shape[0] > ICP_POINTS:
        gt = gt[torch.randperm(gt.shape[0], generator=g)[:ICP_POINTS]]
    return icp_similarity(pred, gt)


def align_windows(ph: Tensor, po: Tensor, gh: Tensor, go: Tensor, window: int, generator: torch.Generator,
                  corresponding: tuple | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """The predicted samples ``ph``, ``po`` (T, N, 3) moved by one similarity per ``window`` frames,
    fitted on the combined prediction against the combined GT (``gh``, ``go``): Umeyama on
    ``corresponding`` ((pred human, pred object), (GT human, GT object)) vertices (T, V, 3) when
    given, else ICP on the samples (``generator`` draws its subsets)."""
    ph, po = ph.clone(), po.clone()
    for s0 in range(0, ph.shape[0], window):
        sl = slice(s0, min(s0 + window, ph.shape[0]))
        pred_c = torch.cat([ph[sl], po[sl]], dim=1).reshape(-1, 3)
        gt_c = torch.cat([gh[sl], go[sl]], dim=1).reshape(-1, 3)
        corr = None
        if corresponding is not None:
            corr = tuple(torch.cat([h[sl], o[sl]], 1).reshape(-1, 3) for h, o in corresponding)
        sim = _align(pred_c, gt_c, corr, generator)
        ph[sl], po[sl] = apply_similarity(sim, ph[sl]), apply_similarity(sim, po[sl])
    return ph, po


def evaluate_sequence(
    pred_human: Part,
    pred_object: Part,
    gt_human: Part,
    gt_object: Part,
    *,
    protocol: str = "normalized",
    thresholds: Sequence[float] | None = None,
    num_samples: int | None = None,
    window: int = 300,
    corresponding: bool = False,
    seed: int = 0,
) -> SequenceScores:
    """Score a predicted sequence against its GT with one of :data:`PROTOCOLS`.

    ``corresponding=True`` says the predicted vertices correspond one to one with the GT vertices
    of each part (same topology), so Procrustes can use them directly.
    """
    return evaluate_protocols(pred_human, pred_object, gt_human, gt_object, protocols=(protocol,),
                              thresholds=None if thresholds is None else {protocol: thresholds},
                              num_samples=num_samples, window=window, corresponding=corresponding, seed=seed)[protocol]  # fmt: skip


def evaluate_protocols(
    pred_human: Part,
    pred_object: Part,
    gt_human: Part,
    gt_object: Part,
    *,
    protocols: Sequence[str] = PROTOCOLS,
    thresholds: dict[str, Sequence[float]] | None = None,
    num_samples: int | None = None,
    window: int = 300,
    corresponding: bool = False,
    seed: int = 0,
) -> dict[str, SequenceScores]:
    """:func:`evaluate_sequence` under several ``protocols`` at once, each scored exactly as on its
    own (the same samples and seeds), with the shared work done once: the samples of the protocols
    that draw as many points, and the nearest-neighbour search of ``metric`` and ``normalized``
    (one similarity of the whole frame apart: the same neighbours, distances divided by the frame's
    scale). ``thresholds``: per protocol (default :data:`DEFAULT_THRESHOLDS`)."""
    for protocol in protocols:
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    t = gt_human.vertices.shape[0]
    for name, part in [("pred_human", pred_human), ("pred_object", pred_object), ("gt_object", gt_object)]:
        if part.vertices.shape[0] != t:
            raise ValueError(f"{name} has {part.vertices.shape[0]} frames, gt_human has {t}")
    if corresponding and (
        pred_human.vertices.shape != gt_human.vertices.shape or pred_object.vertices.shape != gt_object.vertices.shape
    ):
        raise ValueError("corresponding=True needs predicted and GT vertices of the same shapes")
    samples: dict[int, tuple] = {}  # n -> (gh, go, ph, po, generator state after drawing them)
    unaligned: dict[int, dict] = {}  # n -> part distances of the untransformed samples (metric, normalized)
    out = {}
    for protocol in protocols:
        thr = tuple((thresholds or {}).get(protocol, DEFAULT_THRESHOLDS[protocol]))
        n = num_samples or (10_000 if protocol == "procrustes-window" else 8192)
        if n not in samples:
            g = torch.Generator().manual_seed(seed)
            drawn = tuple(p.samples(n, g) for p in (gt_human, gt_object, pred_human, pred_object))
            samples[n] = (*drawn, g.get_state())
        gh, go, ph, po, state = samples[n]
        g = torch.Generator()
        g.set_state(state)
        chamfer_scale = 100.0  # metres -> cm
        units = "metres (F-score thresholds), cm (Chamfer)"
        if protocol in ("normalized", "metric"):
            if n not in unaligned:
                unaligned[n] = part_distances(ph, po, gh, go)
            dists = unaligned[n]
            if protocol == "normalized":
                _, scale = _normalize_frames(gh, go)
                dists = {k: (a / scale[:, None], b / scale[:, None]) for k, (a, b) in dists.items()}
                chamfer_scale, units = 1.0, "normalised: per-frame GT centre, 2x GT max radius"
        else:
            corr = ((pred_human.vertices, pred_object.vertices), (gt_human.vertices, gt_object.vertices)) if corresponding else None
            step = 1 if protocol == "procrustes-frame" else window
            dists = part_distances(*align_windows(ph, po, gh, go, step, g, corr), gh, go)
        scores = SequenceScores(protocol, thr, units)
        scores.per_frame = {part: frame_scores(d_pg, d_gp, thr, chamfer_scale) for part, (d_pg, d_gp) in dists.items()}
        out[protocol] = scores
    return out


def frame_scores(d_pg: Tensor, d_gp: Tensor, thresholds: Sequence[float], chamfer_scale: float = 1.0) -> dict[str, np.ndarray]:
    """Per-frame ``fscore@t`` / ``precision@t`` / ``recall@t`` and ``chamfer`` (x ``chamfer_scale``)
    from the nearest-neighbour distances prediction -> GT ``d_pg`` (T, N) and GT -> prediction ``d_gp``."""
    fs = fscore_from_distances(d_pg, d_gp, tuple(thresholds))  # (T, K) each
    m = {f"{name}@{x:g}": getattr(fs, name)[:, k].numpy() for name in ("fscore", "precision", "recall")
         for k, x in enumerate(thresholds)}  # fmt: skip
    m["chamfer"] = (chamfer_scale * (d_pg.mean(-1) + d_gp.mean(-1))).numpy()
    return m
