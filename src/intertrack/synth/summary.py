"""Statistics of a generated dataset, including the physical checks of its ground truth: per
sequence the motion statistics of :mod:`intertrack.synth.motion.quality` (object and wrist
accelerations, penetration, contact) and the sequences outside its bounds."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import torch
import trimesh

from intertrack.data.sequence import read_sequence

__all__ = ["summarize_dataset"]


def _sequence_stats(path: Path) -> dict:
    from intertrack.body.joints import JOINT_NAMES
    from intertrack.object.visibility import visibility_from_masks
    from intertrack.synth.motion.quality import motion_quality
    from intertrack.synth.motion.sdf import ObjectSDF
    from intertrack.synth.motion.solve import signed_distance

    s = read_sequence(path, validate=False)
    vis, contact_frames = [], 0
    c = s.gt_contacts() or {}
    for t in range(len(s)):
        f = s.frame(t)
        if f.object_full_mask.any():  # the mean over the frames with the object in view
            vis.append(visibility_from_masks(f.object_mask, f.object_full_mask))
    if "human" in c:
        contact = np.unpackbits(c["human"], axis=1)[:, : int(c["num_vertices"])].astype(bool)
        contact_frames = int(contact.any(1).sum())
    h, o = s.gt_human(), s.gt_object()
    sdf = ObjectSDF(trimesh.Trimesh(o.canonical_vertices, o.faces, process=False), num_samples=100_000, seed=1)
    v = torch.tensor(h.vertices)
    d, sd, _ = signed_distance(v, torch.tensor(o.R), torch.tensor(o.t), sdf, radius=float(np.linalg.norm(np.ptp(o.canonical_vertices, 0))))
    pen = (-sd).clamp_min(0).amax(-1).numpy()
    gaps = []
    for side in ("left", "right"):
        fr = c.get(f"{side}_hand_frames")
        if fr is not None and len(fr):
            gaps.append(d[fr][:, c[f"hand_vertices_{side}"]].min(-1).values.numpy())
    gap = np.concatenate(gaps) if gaps else np.zeros(0)
    # accelerations in the world (a handheld camera moves): x_world = R^T x_cam + centre
    cam = s.gt_camera()
    R_cw, eye = cam if cam is not None else (np.broadcast_to(np.eye(3), (len(s), 3, 3)), np.zeros((len(s), 3)))

    def world(x: np.ndarray) -> np.ndarray:
        return np.einsum("tji,tnj->tni", R_cw, x) + eye[:, None]

    wrists = world(np.asarray(h.joints, np.float64)[:, [JOINT_NAMES.index("left_wrist"), JOINT_NAMES.index("right_wrist")]])
    quality = motion_quality(world(o.vertices_cam().astype(np.float64)), wrists, pen, s.meta.fps,
                             hand_gaps=gap if "left_hand_frames" in c or "right_hand_frames" in c else None,
                             contact_frames=contact_frames)  # fmt: skip
    return {"category": s.meta.category, "family": s.meta.extra.get("family"),
            "object_id": s.meta.object_id, "generator": s.meta.extra.get("generator"),
            "frames": len(s), "visibility": float(np.mean(vis)) if vis else 0.0, "contact_frames": contact_frames,
            "max_penetration_m": float(pen.max()), "frames_penetration_over_1cm": int((pen > 0.01).sum()),
            "max_hand_gap_m": float(gap.max()) if len(gap) else None, "motion": quality}  # fmt: skip


def summarize_dataset(root: str | Path) -> dict:
    """Per-category counts, distinct instances, mean object visibility
    (:func:`intertrack.object.visibility.visibility_from_masks` over the frames with the object in view),
    share of frames with contact, and GT checks (penetration depth, hand-object gap); per sequence
    (``per_sequence``, each with its ``path`` under ``root``) its motion statistics (``motion``:
    :func:`~intertrack.synth.motion.quality.motion_quality`), and ``flagged``: the sequences
    outside :data:`~intertrack.synth.motion.quality.BOUNDS` with what is wrong. Writes
    ``root/summary.json``."""
    root = Path(root)
    rows = [{"path": str(p.parent.relative_to(root)), **_sequence_stats(p.parent)}
            for p in sorted(root.glob("*/*/sequence.json"))]
    if not rows:
        raise FileNotFoundError(f"{root}: no finished sequences (*/*/sequence.json)")
    by_cat = defaultdict(list)
    for r in rows:
        by_cat[r["category"]].append(r)
    cats = {}
    for cat, rs in sorted(by_cat.items()):
        frames = sum(r["frames"] for r in rs)
        gaps = [r["max_hand_gap_m"] for r in rs if r["max_hand_gap_m"] is not None]
        cats[cat] = {"sequences": len(rs), "instances": len({r["object_id"] for r in rs}),
                     "families": dict(Counter(r["family"] for r in rs)),
                     "mean_visibility": float(np.mean([r["visibility"] for r in rs])),
                     "contact_frame_share": sum(r["contact_frames"] for r in rs) / frames,
                     "max_penetration_cm": 100 * max(r["max_penetration_m"] for r in rs),
                     "frames_penetration_over_1cm_share": sum(r["frames_penetration_over_1cm"] for r in rs) / frames,
                     "max_hand_gap_cm": 100 * max(gaps) if gaps else None}  # fmt: skip
    summary = {"sequences": len(rows), "categories": cats, "motion": _motion_totals(rows), "per_sequence": rows,
               "flagged": {r["path"]: r["motion"]["flags"] for r in rows if r["motion"]["flags"]}}
    (root / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _motion_totals(rows: list[dict]) -> dict:
    """The dataset's motion statistics over all sequences: the median of the per-sequence median
    accelerations, the largest peaks, the frame shares (each frame counted once)."""
    m = [r["motion"] for r in rows]
    frames = sum(q["frames"] for q in m)
    out = {}
    for key in ("object_acceleration", "wrist_acceleration"):
        out[key] = {"median_cm_per_frame2": float(np.median([q[key]["median_cm_per_frame2"] for q in m])),
                    "max_cm_per_frame2": max(q[key]["max_cm_per_frame2"] for q in m),
                    "median_m_s2": float(np.median([q[key]["median_m_s2"] for q in m])),
                    "max_m_s2": max(q[key]["max_m_s2"] for q in m)}  # fmt: skip
    out["max_penetration_cm"] = max(q["max_penetration_cm"] for q in m)
    out["penetration_over_1cm_share"] = sum(q["penetration_over_1cm_share"] * q["frames"] for q in m) / frames
    out["contact_share"] = sum(q.get("contact_share", 0.0) * q["frames"] for q in m) / frames
    held = [q["hand_contact_held_share"] for q in m if "hand_contact_held_share" in q]
    out["hand_contact_held_share_min"] = min(held) if held else None
    out["sequences_flagged"] = sum(bool(q["flags"]) for q in m)
    return out
