"""The joint stage of ``intertrack track``: contacts from the per-frame reconstruction ->
contact-aware refinement of the body pose and the object rotation (arrays out)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from intertrack.data.npz_stream import WindowStore
from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.human.optimize import HumanOptConfig
from intertrack.joint.contacts import find_contacts
from intertrack.joint.optimize import JointOptConfig, optimize_joint
from intertrack.object.optimize import (
    ObjectOptConfig,
    ObjectTrack,
    crop_masks,
    normalising_frame_chunked,
)
from intertrack.object.stage import object_track_from_arrays
from intertrack.ops.windows import WindowConfig, contributed, head_rows, held, stitch
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["run_joint_stage", "run_joint_windows"]


def _contact_distances(object_live: np.ndarray, body_vertices: np.ndarray, contacts) -> np.ndarray:
    """(P,) metres between each contact pair's object point and body vertex."""
    return np.linalg.norm(object_live[contacts.frame, contacts.object_point]
                          - body_vertices[contacts.frame, contacts.human_vertex], axis=-1)  # fmt: skip


def landmark_terms(human: dict[str, np.ndarray], body, seq, cfg: HumanOptConfig | None):
    """The human stage's image-landmark terms again (from its ``lm_*`` arrays), or None without them."""
    if "lm_uv" not in human or cfg is None:
        return None
    from intertrack.body.landmarks import landmark_map
    from intertrack.human.landmarks import LandmarkEvidence
    from intertrack.human.optimize import LandmarkTerms

    ev = LandmarkEvidence(*(np.asarray(human[f"lm_{k}"]) for k in ("uv", "conf", "world_cam", "size_px", "reliable", "t_hips_cam")))
    return LandmarkTerms(landmark_map(body), ev, seq.camera.K, cfg.reprojection_sigma, body.dtype)


def run_joint_stage(cfg: JointOptConfig, seq: IntertrackSequence, points: PointsSeq, human: dict[str, np.ndarray],
                    obj: dict[str, np.ndarray], *, human_cfg: HumanOptConfig, object_cfg: ObjectOptConfig,
                    progress: bool = True, window: WindowConfig | None = None, cache: Path | None = None,
                    key: str = "") -> dict[str, np.ndarray]:  # fmt: skip
    """Refined ``param_*`` and ``vertices_tracking`` of the body, refined object ``R``, the
    contact pairs (``contact_frame``, ``contact_human_vertex``, ``contact_object_point``), ``log``.
    A sequence longer than ``window`` runs window by window (:func:`run_joint_windows`); a shorter
    one exactly as without windows."""
    from intertrack.body import load_body_model
    from intertrack.human.prior import GaussianPosePrior

    if "param_body_pose" not in human:
        raise UserError("the joint stage needs body parameters from the human stage (--human-method corrae or nicp)")
    if window is not None and window.applies(len(seq)):
        return run_joint_windows(cfg, seq, points, human, obj, window, human_cfg=human_cfg, object_cfg=object_cfg,
                                 cache=cache, key=key, progress=progress)  # fmt: skip
    t0 = time.time()
    body = load_body_model("anny", topology="tracking")
    track = object_track_from_arrays(obj)
    live = track.points_cam()
    contacts = find_contacts(points.human_points, points.object_points, human["vertices_tracking"], live,
                             threshold=cfg.contact_threshold, min_pairs=cfg.min_pairs)  # fmt: skip
    m_obj, m_hum, _ = seq.masks()
    masks = crop_masks(m_obj, m_hum, seq.camera.K, object_cfg.render_size)
    human_masks = None
    if human_cfg is not None and human_cfg.silhouette_weight > 0:
        from intertrack.human.optimize import human_mask_crops

        human_masks = human_mask_crops(m_hum, m_obj, seq.camera.K, human_cfg.silhouette_size)
    contact_s = time.time() - t0
    res = optimize_joint(body, BodyParams.from_numpy(human, "param_", dtype=body.dtype), points.human_points,
                         points.object_points, track, obj["visibility"], masks, contacts, cfg, human_cfg=human_cfg,
                         object_cfg=object_cfg, prior=GaussianPosePrior.fit(body), human_masks=human_masks,
                         heading_cue=human.get("heading_cue"), landmarks=landmark_terms(human, body, seq, human_cfg),
                         progress=progress)  # fmt: skip
    before = _contact_distances(live, human["vertices_tracking"], contacts)
    after = _contact_distances(res.object.points_cam(), res.vertices, contacts)
    log = {**res.log, "contact_search_s": contact_s,
           "contact_distance_cm_before": float(before.mean() * 100) if len(before) else None,
           "contact_distance_cm_after": float(after.mean() * 100) if len(after) else None}  # fmt: skip
    out = {**res.params.to_numpy("param_"), "vertices_tracking": res.vertices, "faces_tracking": human["faces_tracking"],
           "R": res.object.R, "contact_frame": contacts.frame, "contact_human_vertex": contacts.human_vertex,
           "contact_object_point": contacts.object_point, "log": np.array(json.dumps(log)),
           "timings": np.array(json.dumps({"total": time.time() - t0}))}  # fmt: skip
    return out


_PER_FRAME_HUMAN = ("heading_cue", "lm_uv", "lm_conf", "lm_world_cam", "lm_size_px", "lm_reliable", "lm_t_hips_cam")


def run_joint_windows(cfg: JointOptConfig, seq: IntertrackSequence, points: PointsSeq, human: dict[str, np.ndarray],
                      obj: dict[str, np.ndarray], window: WindowConfig, *, human_cfg: HumanOptConfig,
                      object_cfg: ObjectOptConfig, cache: Path | None = None, key: str = "",
                      progress: bool = True) -> dict[str, np.ndarray]:  # fmt: skip
    """:func:`run_joint_stage` of a long sequence, window by window (:mod:`intertrack.ops.windows`):
    per window its contacts, masks and refinement, in one normalised space and with one visibility
    gate for the whole sequence, its first two frames the previous window's refined body pose and
    object rotation held fixed. Finished windows are kept in ``cache`` under ``key``;
    a rerun continues after the last one kept. Same arrays as :func:`run_joint_stage`."""
    from intertrack.body import load_body_model
    from intertrack.human.optimize import human_mask_crops
    from intertrack.human.prior import GaussianPosePrior

    t0 = time.time()
    t_frames = len(seq)
    wins = window.windows(t_frames)
    store = WindowStore(cache, key)
    body = load_body_model("anny", topology="tracking")
    prior = GaussianPosePrior.fit(body)
    track = object_track_from_arrays(obj)
    hp, op = points.human_points, points.object_points
    norm = normalising_frame_chunked(hp, op, window.size)
    vis = np.asarray(obj["visibility"], np.float64)
    gate = object_cfg.visibility_gate if (vis > object_cfg.visibility_gate).any() else float(vis.max()) - 1e-9
    params_all = BodyParams.from_numpy(human, "param_", dtype=body.dtype)
    pieces, head = [], None
    for k, (a, b) in enumerate(wins):
        arrays = store.load(k)
        if arrays is None or not np.array_equal(arrays["window"], [a, b]):
            sl = slice(a, b)
            h = held(k)
            piece = ObjectTrack(track.canonical, track.R[sl], track.t[sl], track.scale[sl], track.canonical_frame, {})
            live = piece.points_cam()
            hp_w, op_w = np.asarray(hp[sl]), np.asarray(op[sl])
            contacts = find_contacts(hp_w, op_w, human["vertices_tracking"][sl], live, threshold=cfg.contact_threshold,
                                     min_pairs=cfg.min_pairs)  # fmt: skip
            m_obj, m_hum, _ = seq.masks(range(a, b))
            masks = crop_masks(m_obj, m_hum, seq.camera.K, object_cfg.render_size)
            human_masks = None
            if human_cfg is not None and human_cfg.silhouette_weight > 0:
                human_masks = human_mask_crops(m_hum, m_obj, seq.camera.K, human_cfg.silhouette_size)
            del m_obj, m_hum
            part = {name: np.asarray(human[name])[sl] for name in _PER_FRAME_HUMAN if name in human}
            res = optimize_joint(body, params_all[sl], hp_w, op_w, piece, vis[sl], masks, contacts, cfg, human_cfg=human_cfg,
                                 object_cfg=object_cfg, prior=prior, human_masks=human_masks,
                                 heading_cue=part.get("heading_cue"), landmarks=landmark_terms(part, body, seq, human_cfg),
                                 progress=progress, normalisation=norm, gate=gate, head=head)  # fmt: skip
            before = _contact_distances(live, human["vertices_tracking"][sl], contacts)
            after = _contact_distances(res.object.points_cam(), res.vertices, contacts)
            start, stop = contributed(wins, k)
            free = (contacts.frame >= start - a) & (contacts.frame < stop - a)  # the pairs of the frames this window gives
            arrays = {**{n: v[h:] for n, v in res.params.to_numpy("param_").items()}, "vertices_tracking": res.vertices[h:],
                      "R": res.object.R[h:], "contact_frame": contacts.frame[free] + a,
                      "contact_human_vertex": contacts.human_vertex[free], "contact_object_point": contacts.object_point[free],
                      "distance_before": before[free], "distance_after": after[free], "window": np.array([a, b]),
                      "log": np.array(json.dumps({"window": [a, b], "held": h, **res.log}))}  # fmt: skip
            store.save(k, arrays)
        pieces.append(arrays)
        if k + 1 < len(wins):
            head = tuple(arrays[name][head_rows(wins, k)] for name in ("param_global_orient", "param_body_pose", "R"))
    pairs = ("contact_frame", "contact_human_vertex", "contact_object_point", "distance_before", "distance_after")
    cat = stitch(pieces, wins, [name for name in pieces[0] if name not in ("window", "log", *pairs)])
    cat.update({name: np.concatenate([p[name] for p in pieces]) for name in pairs})
    before, after = cat.pop("distance_before"), cat.pop("distance_after")
    logs = [json.loads(str(p["log"])) for p in pieces]
    log = {"windows": [list(w) for w in wins], "overlap": window.overlap, "window_logs": logs,
           "pairs": len(cat["contact_frame"]), "frames_with_contact": len(np.unique(cat["contact_frame"])),
           "contact_distance_cm_before": float(before.mean() * 100) if len(before) else None,
           "contact_distance_cm_after": float(after.mean() * 100) if len(after) else None}  # fmt: skip
    return {**cat, "faces_tracking": human["faces_tracking"], "log": np.array(json.dumps(log)),
            "timings": np.array(json.dumps({"total": time.time() - t0}))}
