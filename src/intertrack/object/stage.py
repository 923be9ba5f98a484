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
from intertrack.data.npz_stream import WindowStore
from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.object.optimize import (
    ObjectOptConfig,
    ObjectTrack,
    crop_masks,
    normalising_frame_chunked,
    optimize_object,
)
from intertrack.ops.windows import WindowConfig, head_rows, held, stitch
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["ObjectStageConfig", "load_template", "object_track_from_arrays", "run_object_stage", "run_object_windows",
           "shape_frames", "topnet_weights_id"]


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


def _chosen_visibility(cfg: ObjectStageConfig, seq: IntertrackSequence, vis_pts: np.ndarray,
                       vis_masks: np.ndarray | None) -> np.ndarray:  # fmt: skip
    """The per-frame visibility ``cfg.visibility`` names: from the points, or from the masks (which need
    ``object_full_mask.png`` in every frame)."""
    if cfg.visibility != "masks":
        return vis_pts
    if vis_masks is None:
        raise UserError(f"{seq.root}: --visibility masks needs object_full_mask.png in every frame (synthetic data)")
    return vis_masks


def _initial_rotations(cfg: ObjectStageConfig, seq: IntertrackSequence, human: dict[str, np.ndarray], vis: np.ndarray,
                       progress: bool) -> np.ndarray:  # fmt: skip
    """The object's starting rotations (T, 3, 3): the GT's with ``--rotations gt``, else TOPNet's from the
    frames, the tracked body and the visibility."""
    if cfg.rotations == "gt":
        gt = seq.gt_object()
        if gt is None:
            raise UserError(f"{seq.root}: --rotations gt needs gt/object.npz")
        return gt.R.astype(np.float64)
    from intertrack.object.rotation import estimate_rotations

    return estimate_rotations(seq, BodyParams.from_numpy(human, "param_"), vis, weights=cfg.topnet_weights,
                              window=cfg.topnet_window, progress=progress)  # fmt: skip


def run_object_stage(cfg: ObjectStageConfig, seq: IntertrackSequence, points: PointsSeq, human: dict[str, np.ndarray],
                     *, progress: bool = True, window: WindowConfig | None = None, cache: Path | None = None,
                     key: str = "") -> dict[str, np.ndarray]:  # fmt: skip
    """Object track arrays: ``canonical`` (N, 3) (or the template's vertices + ``template_faces``),
    ``R``, ``t``, ``scale``, ``R_init`` (TOPNet), ``visibility`` (used), ``visibility_masks`` (GT
    masks, when available), ``log`` and ``timings`` (JSON). A sequence longer than ``window`` runs
    window by window (:func:`run_object_windows`); a shorter one exactly as without windows."""
    from intertrack.object.visibility import visibility_from_masks, visibility_sequence

    if window is not None and window.applies(len(seq)):
        return run_object_windows(cfg, seq, points, human, window, cache=cache, key=key, progress=progress)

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
    vis = _chosen_visibility(cfg, seq, vis_pts, vis_masks)
    timings["visibility"] = time.time() - t0
    t0 = time.time()
    R_init = _initial_rotations(cfg, seq, human, vis, progress)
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


def shape_frames(visibility: np.ndarray, gate: float, n: int) -> np.ndarray:
    """At most ``n`` frames spread evenly over those whose visibility is above ``gate`` (sorted):
    where a long sequence's canonical shape is estimated."""
    good = np.flatnonzero(np.asarray(visibility) > gate)
    if len(good) <= n:
        return good
    return good[np.unique(np.linspace(0, len(good) - 1, n).round().astype(int))]


def run_object_windows(cfg: ObjectStageConfig, seq: IntertrackSequence, points: PointsSeq, human: dict[str, np.ndarray],
                       window: WindowConfig, *, cache: Path | None = None, key: str = "",
                       progress: bool = True) -> dict[str, np.ndarray]:  # fmt: skip
    """:func:`run_object_stage` of a long sequence: visibility and masks a window at a time, TOPNet's
    rotations over the whole sequence (its own 64-frame windows), one normalised space and one
    visibility gate for all frames, then the canonical shape once, from ``cfg.opt.window`` frames
    spread over the visible ones (:func:`shape_frames`; their poses free, no temporal terms between
    these far-apart frames), and per window (:mod:`intertrack.ops.windows`) the poses with that shape
    fixed, its first two frames the previous window's results held (the acceleration terms run across
    the seam). Finished windows are kept in ``cache`` under ``key``
    (:class:`~intertrack.data.npz_stream.WindowStore`); a rerun continues after the last one kept.
    Template mode: the template is the shape. Same arrays as :func:`run_object_stage`."""
    import dataclasses

    from intertrack.object.visibility import visibility_from_masks, visibility_sequence

    timings: dict[str, float] = {}
    t0 = time.time()
    t_frames = len(seq)
    wins = window.windows(t_frames)
    store = WindowStore(cache, key)
    hp, op = points.human_points, points.object_points
    if cfg.template is not None:
        tv, tf = load_template(cfg.template)
    vis_pts, vis_masks, any_object = [], [], False
    for a in range(0, t_frames, window.size):
        b = min(a + window.size, t_frames)
        m_obj, _, m_full = seq.masks(range(a, b))
        any_object = any_object or bool(m_obj.any())
        vis_pts.append(visibility_sequence(np.asarray(hp[a:b]), np.asarray(op[a:b]), seq.camera.K,
                                           (seq.meta.width, seq.meta.height)))  # fmt: skip
        if m_full is not None and vis_masks is not None:
            vis_masks.append(np.array([visibility_from_masks(o, f) for o, f in zip(m_obj, m_full, strict=True)], np.float32))
        else:
            vis_masks = None
    if not any_object:
        raise UserError(f"{seq.root}: object_mask.png is empty in every frame; the object stage needs object masks "
                        "(make them with `intertrack prepare`, or run --stages recon,human)")  # fmt: skip
    vis_masks = None if vis_masks is None else np.concatenate(vis_masks)
    vis = _chosen_visibility(cfg, seq, np.concatenate(vis_pts), vis_masks)
    timings["visibility"] = time.time() - t0
    t0 = time.time()
    R_init = _initial_rotations(cfg, seq, human, vis, progress)
    timings["rotations"] = time.time() - t0
    t0 = time.time()
    opt = cfg.opt
    norm = normalising_frame_chunked(hp, op, window.size)
    gate = opt.visibility_gate if (vis > opt.visibility_gate).any() else float(vis.max()) - 1e-9
    log: dict = {"windows": [list(w) for w in wins], "overlap": window.overlap, "gate": float(gate),
                 "normalising_size_m": norm[1]}  # fmt: skip

    def crops(frames) -> object:
        m_obj, m_hum, _ = seq.masks(frames)
        return crop_masks(m_obj, m_hum, seq.camera.K, opt.render_size)

    if cfg.template is not None:
        import torch

        from intertrack.ops.mesh import sample_surface

        g = torch.Generator().manual_seed(opt.seed)
        shape = sample_surface(torch.as_tensor(tv, dtype=torch.float64)[None], torch.as_tensor(tf), cfg.template_points,
                               generator=g).points[0].numpy()  # fmt: skip
        canonical, canonical_frame = tv, int(np.argmax(vis))
    else:
        kept = store.load(0, "shape")
        if kept is None:
            pick = shape_frames(vis, gate, opt.window)
            still = dataclasses.replace(opt, acc_points_weight=0.0, acc_rotation_weight=0.0, acc_translation_weight=0.0,
                                        acc_scale_weight=0.0)  # fmt: skip
            track = optimize_object(np.asarray(op[pick]), np.asarray(hp[pick]), R_init[pick], vis[pick], crops(pick),
                                    still, progress=progress, normalisation=norm, gate=gate)  # fmt: skip
            kept = {"canonical": track.canonical, "shape": track.shape, "frame": np.array(pick[track.canonical_frame]),
                    "frames": pick, "log": np.array(json.dumps(track.log))}  # fmt: skip
            store.save(0, kept, "shape")
        shape, canonical, canonical_frame = kept["shape"], kept["canonical"], int(kept["frame"])
        log["shape"] = {"frames": kept["frames"].tolist(), **json.loads(str(kept["log"]))}
    pieces, head = [], None
    for k, (a, b) in enumerate(wins):
        arrays = store.load(k)
        if arrays is None or not np.array_equal(arrays["window"], [a, b]):
            track = optimize_object(np.asarray(op[a:b]), np.asarray(hp[a:b]), R_init[a:b], vis[a:b], crops(range(a, b)),
                                    opt, template=shape, progress=progress, normalisation=norm, gate=gate, head=head)  # fmt: skip
            h = held(k)
            arrays = {"R": track.R[h:], "t": track.t[h:], "scale": track.scale[h:], "window": np.array([a, b]),
                      "log": np.array(json.dumps({"window": [a, b], "held": h, **track.log}))}  # fmt: skip
            store.save(k, arrays)
        pieces.append(arrays)
        if k + 1 < len(wins):
            head = tuple(arrays[name][head_rows(wins, k)] for name in ("R", "t", "scale"))
    timings["optimise"] = time.time() - t0
    log["window_logs"] = [json.loads(str(p["log"])) for p in pieces]
    out = stitch(pieces, wins, ("R", "t", "scale"))
    out.update({"R_init": R_init.astype(np.float32), "visibility": np.asarray(vis, dtype=np.float32),
                "canonical_frame": np.array(canonical_frame), "canonical": canonical,
                "log": np.array(json.dumps(log)), "timings": np.array(json.dumps(timings))})  # fmt: skip
    if cfg.template is not None:
        out["template_faces"] = tf
    if vis_masks is not None:
        out["visibility_masks"] = vis_masks
    return out


def object_track_from_arrays(d: dict[str, np.ndarray]) -> ObjectTrack:
    return ObjectTrack(d["canonical"], d["R"], d["t"], d["scale"], int(d["canonical_frame"]), json.loads(str(d["log"])))
