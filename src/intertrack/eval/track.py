"""Scores of a tracking run against a sequence's GT: human / object / combined F-scores and
Chamfer under every protocol, for the track and for its per-frame input points, and the object
rotation error (cm: the paper's Chamfer form and vertex to vertex; degrees)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.eval.metrics import rotation_error
from intertrack.eval.protocols import PROTOCOLS, Part, evaluate_protocols
from intertrack.ops.rotations import geodesic_distance

__all__ = ["evaluate_track", "rotation_errors"]


def rotation_errors(R_pred: np.ndarray, R_gt: np.ndarray, canonical_vertices: np.ndarray) -> dict[str, float]:
    """Mean over frames of the object rotation error: ``chamfer_cm`` (paper Tables 3-4: Chamfer
    between the GT vertices under the predicted and the GT rotation; blind to symmetries),
    ``v2v_cm`` and ``degrees`` (geodesic)."""
    Rp, Rg = (torch.as_tensor(np.asarray(a), dtype=torch.float64) for a in (R_pred, R_gt))
    v = torch.as_tensor(np.asarray(canonical_vertices), dtype=torch.float64)
    v = v - v.mean(0)
    return {"chamfer_cm": float(rotation_error(Rp, Rg, v, kind="chamfer").mean()),
            "v2v_cm": float(rotation_error(Rp, Rg, v, kind="v2v").mean()),
            "degrees": float(torch.rad2deg(geodesic_distance(Rp, Rg)).mean())}  # fmt: skip


def evaluate_track(
    seq: IntertrackSequence,
    human: Part,
    obj: Part | None,
    *,
    input_human: np.ndarray | None = None,
    input_object: np.ndarray | None = None,
    rotations: dict[str, np.ndarray] | None = None,
    protocols: Sequence[str] = PROTOCOLS,
    num_samples: int | None = None,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """``human`` / ``obj``: the tracked parts (camera space; ``obj`` None for a human-only run:
    object and combined scores then use the input object points). ``input_*`` (T, N, 3): the
    per-frame points the track started from. ``rotations``: named (T, 3, 3) rotation tracks
    (e.g. ``{"tracked": R, "topnet": R_init}``) scored against the GT rotations; ``num_samples``
    per part (default: each protocol's); ``progress``: a bar over the scored point sets."""
    from tqdm import tqdm

    gh, go = seq.gt_human(), seq.gt_object()
    if gh is None or go is None:
        raise UserError(f"{seq.root}: no gt/human.npz and gt/object.npz to evaluate against")
    gt_h, gt_o = Part(gh.vertices, gh.faces), Part(go.vertices_cam(), go.faces)
    runs = {}
    if obj is not None or input_object is not None:
        runs["tracked"] = (human, obj if obj is not None else Part(input_object))
    if input_human is not None and input_object is not None:
        runs["input_points"] = (Part(input_human), Part(input_object))
    out: dict = {}
    for name, (ph, po) in tqdm(runs.items(), desc="evaluation", unit="set", disable=not progress):
        scores = evaluate_protocols(ph, po, gt_h, gt_o, protocols=protocols, num_samples=num_samples, seed=seed)
        out[name] = {protocol: sc.mean for protocol, sc in scores.items()}
    if rotations:
        out["rotation"] = {k: rotation_errors(R, go.R, go.canonical_vertices) for k, R in rotations.items()}
    return out
