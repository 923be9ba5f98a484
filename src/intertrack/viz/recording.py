"""4D recordings (rerun ``.rrd``) of a tracking result over its sequence.

Camera space is the world (view coordinates RDF = OpenCV). Entities, on the ``frame`` timeline
(sequence index; a ``time`` timeline in seconds is set beside it)::

    camera                    Pinhole with K at the origin (static)
    camera/rgb                the frame (JPEG)
    camera/human_mask         visible human mask (class 1)     camera/object_mask  (class 2)
    track/human               body mesh (faces static, vertices per frame)
    track/object              Transform3D per frame (scale, R, t) + canonical points or template (static)
    track/object_visibility   Scalars (when the result has visibility)
    gt/human  gt/object       faint GT overlays, when the sequence has GT (same layout as track/)

Open with ``rerun RUN/result.rrd``. Nothing is spawned or served; the file is written under a temp
name and renamed when complete.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from intertrack.data.files import atomic_path
from intertrack.data.result import TrackResult
from intertrack.data.sequence import IntertrackSequence
from intertrack.viz.overlay import BODY_COLOR, OBJECT_COLOR

__all__ = ["ENTITIES", "write_recording"]

ENTITIES = {
    "rgb": "camera/rgb",
    "human_mask": "camera/human_mask",
    "object_mask": "camera/object_mask",
    "human": "track/human",
    "object": "track/object",
    "visibility": "track/object_visibility",
    "gt_human": "gt/human",
    "gt_object": "gt/object",
}
_GT_RGBA = (200, 200, 200, 70)  # faint grey, mostly transparent


def _rgb255(c) -> list[int]:
    return [round(255 * x) for x in c]


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) of one mesh (numpy; zero for unused vertices)."""
    v = vertices.astype(np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    n = np.zeros_like(v)
    for k in range(3):
        n += np.stack([np.bincount(faces[:, k], fn[:, j], minlength=len(v)) for j in range(3)], 1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def _subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    if len(points) <= max_points:
        return points
    idx = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
    return points[np.sort(idx)]


def _blueprint():
    try:
        import rerun.blueprint as rrb

        return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(name="3D", origin="/"),
                                            rrb.Spatial2DView(name="camera", origin="/camera")),
                             collapse_panels=False)  # fmt: skip
    except (ImportError, AttributeError, TypeError):  # an SDK without this blueprint API
        return None


def write_recording(seq: IntertrackSequence, result: TrackResult, path: str | os.PathLike, *,
                    max_points: int = 4096, gt: bool = True, jpeg_quality: int = 90,
                    progress: bool = False) -> Path:  # fmt: skip
    """Write the rerun recording of ``result`` over ``seq`` to ``path`` (``.rrd``, atomically).
    At most ``max_points`` canonical object points are kept (a fixed random subset); ``gt``: add the
    sequence's GT body/object as faint overlays when it has them. Size: the body mesh dominates, about
    2 x 12 bytes per vertex per frame (0.33 MB/frame for anny's 13.7k vertices; GT adds half that).
    Returns the path."""
    import rerun as rr

    result.check_frames(len(seq), str(seq.root))
    path = Path(path)
    cam = seq.camera
    body_rgba = [*_rgb255(BODY_COLOR), 255]
    obj_rgb = _rgb255(OBJECT_COLOR)
    gt_h, gt_o = (seq.gt_human(), seq.gt_object()) if gt else (None, None)
    if gt_h is not None and len(gt_h.vertices) != len(seq):
        gt_h = None
    if gt_o is not None and len(gt_o.R) != len(seq):
        gt_o = None

    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("intertrack", recording_id=f"{seq.root.name}", make_default=False)
        if hasattr(rec, "set_log_time_enabled"):  # newer SDKs; the frame/time timelines carry all timing
            rec.set_log_time_enabled(False)
        rec.save(tmp, default_blueprint=_blueprint())
        try:
            rec.log("/", rr.ViewCoordinates.RDF, static=True)
            rec.log("/", rr.AnnotationContext([(0, "background", (0, 0, 0)), (1, "human", tuple(body_rgba[:3])),
                                               (2, "object", tuple(obj_rgb))]), static=True)  # fmt: skip
            rec.log("camera", rr.Pinhole(image_from_camera=cam.K, width=cam.width, height=cam.height,
                                         camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3), static=True)  # fmt: skip
            faces = np.asarray(result.human_faces, np.uint32)
            rec.log(ENTITIES["human"], rr.Mesh3D.from_fields(triangle_indices=faces, albedo_factor=body_rgba), static=True)
            if result.has_object:
                p = np.asarray(result.object_canonical, np.float32)
                if result.is_template:
                    of = np.asarray(result.object_faces, np.uint32)
                    rec.log(ENTITIES["object"], rr.Mesh3D(vertex_positions=p, triangle_indices=of, vertex_normals=_vertex_normals(p, of),
                                                          albedo_factor=[*obj_rgb, 255]), static=True)  # fmt: skip
                else:
                    rec.log(ENTITIES["object"], rr.Points3D(_subsample(p, max_points), colors=obj_rgb, radii=rr.Radius.ui_points(2.5)),
                            static=True)  # fmt: skip
            if gt_h is not None:
                gf = np.asarray(gt_h.faces, np.uint32)
                rec.log(ENTITIES["gt_human"], rr.Mesh3D.from_fields(triangle_indices=gf, albedo_factor=_GT_RGBA), static=True)
            if gt_o is not None:
                gv, gof = np.asarray(gt_o.canonical_vertices, np.float32), np.asarray(gt_o.faces, np.uint32)
                rec.log(ENTITIES["gt_object"], rr.Mesh3D(vertex_positions=gv, triangle_indices=gof, vertex_normals=_vertex_normals(gv, gof),
                                                         albedo_factor=_GT_RGBA), static=True)  # fmt: skip

            for i in tqdm(range(len(seq)), desc="recording", unit="frame", disable=not progress, leave=False):
                rec.set_time("frame", sequence=i)
                rec.set_time("time", duration=i / seq.meta.fps)
                f = seq.frame(i)
                rec.log(ENTITIES["rgb"], rr.Image(f.rgb).compress(jpeg_quality=jpeg_quality))
                rec.log(ENTITIES["human_mask"], rr.SegmentationImage(f.human_mask.astype(np.uint8)))
                rec.log(ENTITIES["object_mask"], rr.SegmentationImage(f.object_mask.astype(np.uint8) * 2))
                v = np.asarray(result.human_vertices[i], np.float32)
                rec.log(ENTITIES["human"], rr.Mesh3D.from_fields(vertex_positions=v, vertex_normals=_vertex_normals(v, faces)))
                if result.has_object:
                    rec.log(ENTITIES["object"], rr.Transform3D(translation=result.t[i], mat3x3=result.R[i],
                                                               scale=float(result.scale[i])))  # fmt: skip
                    if result.visibility is not None:
                        rec.log(ENTITIES["visibility"], rr.Scalars(float(result.visibility[i])))
                if gt_h is not None:
                    gv = np.asarray(gt_h.vertices[i], np.float32)
                    rec.log(ENTITIES["gt_human"], rr.Mesh3D.from_fields(vertex_positions=gv))  # no normals: faint, half the bytes
                if gt_o is not None:
                    rec.log(ENTITIES["gt_object"], rr.Transform3D(translation=gt_o.t[i], mat3x3=gt_o.R[i],
                                                                  scale=float(gt_o.scale[i])))  # fmt: skip
            rec.flush()
        finally:
            rec.disconnect()
    return path
