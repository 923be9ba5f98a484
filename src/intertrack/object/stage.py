"""The object stage of ``intertrack track``: visibility -> TOPNet rotations -> canonical shape and
per-frame pose (arrays out; ``pipeline.py`` caches them in ``RUN/object/track.npz``)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from intertrack.data.files import FormatError
from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.object.optimize import ObjectOptConfig, ObjectTrack, crop_masks, optimize_object
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["ObjectStageConfig", "load_template", "object_track_from_arrays", "run_object_stage", "topnet_weights_id"]


@dataclass(frozen=True)
class ObjectStageConfig:
    """Settings of the object stage."""

    opt: ObjectOptConfig = field(default_factory=ObjectOptConfig)
    """shape + pose optimisation."""
    rotations: Literal["topnet", "gt"] = "topnet"
    """initial rotations: TOPNet (default) or the GT's (an upper bound for benchmarks; needs GT)."""
    topnet_weights: Path | None = None
    """TOPNet weights (default: the packaged topnet)."""
    topnet_window: int = 64
    """TOPNet test-time window (stride 1; overlapping predictions averaged on SO(3)); 1 = per frame."""
    visibility: Literal["points", "masks"] = "points"
    """visibility ratio: rendered from the per-frame points as the paper does at test time, or from
    the GT masks (synthetic sequences with object_full_mask.png only)."""
    template: Path | None = None
    """template mode: a known object mesh (metres, the category's canonical frame: Y up, +Z front,
    centred); only the per-frame transforms are optimised."""
    template_points: int = 2048
    """surface samples of the template used by the losses."""


def topnet_weights_id(path: Path | None) -> str:
    """Path, size and mtime of the TOPNet weights: retrained weights invalidate the object stage."""
    from intertrack.models.weights import weights_id

    return weights_id(path, "topnet", "TOPNet")


def load_template(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), faces (F, 3)) of a template mesh, or a clear error."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"object template {path}: no such file")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise FormatError(f"object template {path}: cannot be read as a mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FormatError(f"object template {path}: no triangles (give an OBJ/PLY/GLB mesh in metres)")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        raise FormatError(f"object template {path}: vertices contain NaN or inf")
    extent = float(np.ptp(v, axis=0).max())
    if not 0.01 < extent < 10:
        raise FormatError(f"object template {path}: {extent:.3g} units across; the template must be in metres")
    return v.astype(np.float32), np.asarray(mesh.faces, dtype=np.int64)


def run_object_stage(cfg: ObjectStageConfig, seq: IntertrackSequence, points: PointsSeq, human: dict[str, np.ndarray],
                     *, progress: bool = True) -> dict[str, np.ndarray]:  # fmt: skip
    """Object track arrays: ``canonical`` (N, 3) (or the template's vertices + ``template_faces``),
    ``R``, ``t``, ``scale``, ``R_init`` (TOPNet), ``visibility`` (used), ``visibility_masks`` (GT
    masks, when available), ``log`` and ``timings`` (JSON)."""
    from intertrack.object.visibility import visibility_from_masks, visibility_sequence

    timings: dict[str, float] = {}
    t0 = time.time()
    m_obj, m_hum, m_full = seq.masks()
    if not m_obj.any():
        raise UserError(f"{seq.root}: object_mask.png is empty in every frame; the object stage needs object masks "
                        "(make them with `intertrack prepare`, or run --stages recon,human)")  # fmt: skip
    template = None
    if cfg.template is not None:
        tv, tf = load_template(cfg.template)
    vis_pts = visibility_sequence(points.human_points, points.object_points, seq.camera.K,
                                  (seq.meta.width, seq.meta.height), progress=progress)  # fmt: skip
    vis_masks = None
    if m_full is not None:  # the masks are already read: no second pass through the files
        vis_masks = np.array([visibility_from_masks(o, f) for o, f in zip(m_obj, m_full, strict=True)], dtype=np.float32)
    if cfg.visibility == "masks":
        if vis_masks is None:
            raise UserError(f"{seq.root}: --visibility masks needs object_full_mask.png in every frame (synthetic data)")
        vis = vis_masks
    else:
        vis = vis_pts
    timings["visibility"] = time.time() - t0
    t0 = time.time()
    if cfg.rotations == "gt":
        gt = seq.gt_object()
        if gt is None:
            raise UserError(f"{seq.root}: --rotations gt needs gt/object.npz")
        R_init = gt.R.astype(np.float64)
    else:
        from intertrack.object.rotation import estimate_rotations

        body_params = BodyParams.from_numpy(human, "param_")
        R_init = estimate_rotations(seq, body_params, vis, weights=cfg.topnet_weights, window=cfg.topnet_window,
                                    progress=progress)  # fmt: skip
    timings["rotations"] = time.time() - t0
    t0 = time.time()
    masks = crop_masks(m_obj, m_hum, seq.camera.K, cfg.opt.render_size)
    if cfg.template is not None:
        import torch

        from intertrack.ops.mesh import sample_surface

        g = torch.Generator().manual_seed(cfg.opt.seed)
        template = sample_surface(torch.as_tensor(tv, dtype=torch.float64)[None], torch.as_tensor(tf), cfg.template_points,
                                  generator=g).points[0].numpy()  # fmt: skip
    track = optimize_object(points.object_points, points.human_points, R_init, vis, masks, cfg.opt, template=template,
                            progress=progress)  # fmt: skip
    timings["optimise"] = time.time() - t0
    out = {"R": track.R, "t": track.t, "scale": track.scale, "R_init": R_init.astype(np.float32),
           "visibility": np.asarray(vis, dtype=np.float32), "canonical_frame": np.array(track.canonical_frame),
           "log": np.array(json.dumps(track.log)), "timings": np.array(json.dumps(timings))}  # fmt: skip
    if cfg.template is not None:
        out["canonical"], out["template_faces"] = tv, tf
    else:
        out["canonical"] = track.canonical
    if vis_masks is not None:
        out["visibility_masks"] = vis_masks
    return out


def object_track_from_arrays(d: dict[str, np.ndarray]) -> ObjectTrack:
    return ObjectTrack(d["canonical"], d["R"], d["t"], d["scale"], int(d["canonical_frame"]), json.loads(str(d["log"])))
