"""The joint stage of ``intertrack track``: contacts from the per-frame reconstruction ->
contact-aware refinement of the body pose and the object rotation (arrays out)."""

from __future__ import annotations

import json
import time

import numpy as np

from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.human.optimize import HumanOptConfig
from intertrack.joint.contacts import find_contacts
from intertrack.joint.optimize import JointOptConfig, optimize_joint
from intertrack.object.optimize import ObjectOptConfig, crop_masks
from intertrack.object.stage import object_track_from_arrays
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["run_joint_stage"]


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
                    progress: bool = True) -> dict[str, np.ndarray]:  # fmt: skip
    """Refined ``param_*`` and ``vertices_tracking`` of the body, refined object ``R``, the
    contact pairs (``contact_frame``, ``contact_human_vertex``, ``contact_object_point``), ``log``."""
    from intertrack.body import load_body_model
    from intertrack.human.prior import GaussianPosePrior

    if "param_body_pose" not in human:
        raise UserError("the joint stage needs body parameters from the human stage (--human-method corrae or nicp)")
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
