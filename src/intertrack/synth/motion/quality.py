"""How natural a generated motion is: accelerations of the object and the wrists, how deep the body
sinks into the object, and whether the hands stay on it while they hold it; with the bounds a
ProciGen-Video sequence is expected to keep (:data:`BOUNDS`).

Accelerations are second differences of world positions: per frame, the largest over the object's
vertices (so that a turn counts as well as a translation) or over the two wrists. They are reported
per frame at the sequence's frame rate (cm/frame^2) and in m/s^2; the bounds are physical
(m/s^2), quoted at 15 fps in cm/frame^2 (1 cm/frame^2 at 15 fps is 2.25 m/s^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BOUNDS", "MotionBounds", "acceleration_stats", "check_motion", "motion_quality", "point_accelerations",
           "world_motion_quality"]


@dataclass(frozen=True)
class MotionBounds:
    """The limits a sequence's motion keeps (accelerations in m/s^2, depths in metres)."""

    object_median: float = 0.01 * 15**2
    """median object acceleration (1 cm/frame^2 at 15 fps)."""
    object_max: float = 0.045 * 15**2
    """peak object acceleration (4.5 cm/frame^2 at 15 fps)."""
    wrist_max: float = 0.06 * 15**2
    """peak wrist acceleration (6 cm/frame^2 at 15 fps)."""
    penetration_soft: float = 0.01
    """depth the body may exceed in at most :attr:`penetration_soft_share` of the frames."""
    penetration_soft_share: float = 0.05
    penetration_max: float = 0.02
    """depth no frame exceeds."""
    hand_gap: float = 0.02
    """a hand touches the object when one of its vertices is this close."""
    hand_contact_share: float = 0.95
    """share of the scripted hand-contact frames in which the hand touches the object."""


BOUNDS = MotionBounds()


def point_accelerations(points: np.ndarray) -> np.ndarray:
    """(T - 2,) the largest second difference (metres per frame^2) over the points of ``points``
    (T, N, 3) at each inner frame; empty for fewer than three frames."""
    x = np.asarray(points, dtype=np.float64)
    if len(x) < 3:
        return np.zeros(0)
    return np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).max(-1)


def acceleration_stats(points: np.ndarray, fps: float) -> dict[str, float]:
    """Median and peak over the frames of :func:`point_accelerations`, in cm/frame^2 and m/s^2."""
    a = point_accelerations(points)
    med, peak = (float(np.median(a)), float(a.max())) if len(a) else (0.0, 0.0)
    return {"median_cm_per_frame2": 100 * med, "max_cm_per_frame2": 100 * peak,
            "median_m_s2": med * fps**2, "max_m_s2": peak * fps**2}  # fmt: skip


def motion_quality(object_points: np.ndarray, wrists: np.ndarray, depth: np.ndarray, fps: float, *,
                   hand_gaps: np.ndarray | None = None, contact_frames: int | None = None,
                   bounds: MotionBounds = BOUNDS) -> dict:  # fmt: skip
    """The motion statistics of one sequence (world frame): ``object_points`` (T, N, 3) the posed
    object's vertices, ``wrists`` (T, 2, 3), ``depth`` (T,) the body's deepest point inside the object
    per frame (metres, 0 outside), ``hand_gaps`` the nearest hand vertex's distance to the object in
    each scripted hand-contact frame (one entry per hand and frame), ``contact_frames`` how many
    frames have a body-object contact. Adds ``flags``: what lies outside ``bounds``
    (:func:`check_motion`)."""
    depth = np.asarray(depth, dtype=np.float64)
    T = len(depth)
    q = {"fps": float(fps), "frames": T,
         "object_acceleration": acceleration_stats(object_points, fps),
         "wrist_acceleration": acceleration_stats(wrists, fps),
         "max_penetration_cm": 100 * float(depth.max()) if T else 0.0,
         "penetration_over_1cm_share": float((depth > bounds.penetration_soft).mean()) if T else 0.0,
         "penetration_over_2cm_frames": int((depth > bounds.penetration_max).sum())}  # fmt: skip
    if contact_frames is not None:
        q["contact_share"] = contact_frames / T if T else 0.0
    if hand_gaps is not None and len(hand_gaps):
        g = np.asarray(hand_gaps, dtype=np.float64)
        q["hand_contact_held_share"] = float((g < bounds.hand_gap).mean())
        q["max_hand_gap_cm"] = 100 * float(g.max())
    q["flags"] = check_motion(q, bounds)
    return q


def check_motion(q: dict, bounds: MotionBounds = BOUNDS) -> list[str]:
    """What in the statistics ``q`` (:func:`motion_quality`) lies outside ``bounds``, in words."""
    flags = []
    o, w = q["object_acceleration"], q["wrist_acceleration"]
    cm = 100 / q["fps"] ** 2  # m/s^2 -> cm/frame^2 at this frame rate
    for label, stats, stat, bound in (("object acceleration median", o, "median", bounds.object_median),
                                      ("object acceleration max", o, "max", bounds.object_max),
                                      ("wrist acceleration max", w, "max", bounds.wrist_max)):  # fmt: skip
        if stats[f"{stat}_m_s2"] > bound:
            flags.append(f"{label} {stats[f'{stat}_m_s2']:.2f} m/s^2 > {bound:.2f} ({bound * cm:.2f} cm/frame^2)")
    if q["penetration_over_1cm_share"] > bounds.penetration_soft_share:
        flags.append(f"body over {100 * bounds.penetration_soft:.0f} cm inside the object in "
                     f"{100 * q['penetration_over_1cm_share']:.0f}% of frames > {100 * bounds.penetration_soft_share:.0f}%")  # fmt: skip
    if q["max_penetration_cm"] > 100 * bounds.penetration_max:
        flags.append(f"max penetration {q['max_penetration_cm']:.1f} cm > {100 * bounds.penetration_max:.0f} cm")
    held = q.get("hand_contact_held_share")
    if held is not None and held < bounds.hand_contact_share:
        flags.append(f"hands on the object in {100 * held:.0f}% of their contact frames < {100 * bounds.hand_contact_share:.0f}%")
    return flags


def world_motion_quality(body_vertices: np.ndarray, joints: np.ndarray, object_mesh, R_obj: np.ndarray,
                         t_obj: np.ndarray, fps: float, *, hand_frames: dict[str, np.ndarray] | None = None,
                         hand_vertices: dict[str, np.ndarray] | None = None, contact_frames: int | None = None,
                         joint_names: tuple[str, ...] | list[str] | None = None, bounds: MotionBounds = BOUNDS) -> dict:  # fmt: skip
    """:func:`motion_quality` from a motion in the world frame: the rendered body's vertices
    (T, V, 3) and joints (T, J, 3, named ``joint_names``, the shared 25 by default), the object's
    mesh (canonical) posed by ``R_obj`` (T, 3, 3), ``t_obj`` (T, 3); ``hand_frames`` (side ->
    scripted contact frames) and ``hand_vertices`` (side -> the hand's vertex ids), sides "left" and
    "right". Depths and gaps from an :class:`~intertrack.synth.motion.sdf.ObjectSDF` of 100,000
    samples (seed 1), as the dataset summary measures them."""
    import torch

    from intertrack.body.joints import JOINT_NAMES
    from intertrack.synth.motion.sdf import ObjectSDF
    from intertrack.synth.motion.solve import signed_distance

    names = list(joint_names or JOINT_NAMES)
    canon = np.asarray(object_mesh.vertices, dtype=np.float64)
    sdf = ObjectSDF(object_mesh, num_samples=100_000, seed=1)
    d, sd, _ = signed_distance(torch.tensor(body_vertices, dtype=torch.float32), torch.tensor(R_obj, dtype=torch.float32),
                               torch.tensor(t_obj, dtype=torch.float32), sdf,
                               radius=float(np.linalg.norm(np.ptp(canon, 0))))  # fmt: skip
    depth = (-sd).clamp_min(0).amax(-1).numpy()
    gaps = None
    if hand_frames is not None and hand_vertices is not None:
        g = [d[fr][:, hand_vertices[side]].min(-1).values.numpy() for side, fr in hand_frames.items() if len(fr)]
        gaps = np.concatenate(g) if g else None
    obj = np.einsum("nj,tij->tni", canon, np.asarray(R_obj, np.float64)) + np.asarray(t_obj, np.float64)[:, None]
    wrists = np.asarray(joints, np.float64)[:, [names.index("left_wrist"), names.index("right_wrist")]]
    return motion_quality(obj, wrists, depth, fps, hand_gaps=gaps, contact_frames=contact_frames, bounds=bounds)
