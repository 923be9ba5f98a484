"""The run folder's final outputs, from the stage caches: ``result.npz`` (DESIGN.md), and with GT
``metrics.json``; ``overlay.mp4`` / ``overlay.png`` and ``result.rrd`` when asked for."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from intertrack.data.files import write_json_atomic
from intertrack.data.sequence import IntertrackSequence
from intertrack.eval.protocols import PROTOCOLS
from intertrack.human.stage import full_mesh
from intertrack.recon.points import PointsSeq

__all__ = ["RESULT_CHUNK", "build_result", "write_outputs", "write_result"]

RESULT_CHUNK = 64
"""Frames of ``result.npz``'s per-frame arrays computed and written at a time."""


def build_result(human: dict, obj: dict | None, joint: dict | None):
    """The :class:`~intertrack.data.result.TrackResult` of a run from its stage arrays (the joint
    stage's body and rotations when it ran)."""
    from intertrack.data.result import TrackResult

    body = joint if joint is not None else human
    verts, faces = full_mesh(body)
    params = {k[len("param_"):]: v for k, v in body.items() if k.startswith("param_")}
    kw = {}
    if obj is not None:
        kw = {"R": (joint if joint is not None else obj)["R"], "t": obj["t"], "scale": obj["scale"],
              "visibility": obj["visibility"]}  # fmt: skip
        if "template_faces" in obj:
            kw.update(object_template_vertices=obj["canonical"], object_faces=obj["template_faces"])
        else:
            kw["object_points_canonical"] = obj["canonical"]
    extra = {f"human_{k}": np.asarray(human[k], np.float32) for k in ("confidence_landmarks", "confidence_mask") if k in human}
    return TrackResult(human_vertices=verts, human_faces=faces, params=params, extra=extra, **kw)


def object_mask_agreement(seq: IntertrackSequence, object_points: np.ndarray) -> np.ndarray:
    """(T,) float32: IoU of the tracked object's projection with its mask in each frame (object crop at
    112 px, person pixels left out; :func:`intertrack.object.optimize.object_mask_iou`), 0 where
    neither has pixels."""
    from intertrack.object.optimize import crop_masks, object_mask_iou

    m_obj, m_hum, _ = seq.masks()
    iou = object_mask_iou(object_points, crop_masks(m_obj, m_hum, seq.camera.K, 112))
    return np.nan_to_num(iou, nan=0.0).astype(np.float32)


def write_result(seq: IntertrackSequence, path: Path, human: dict, obj: dict | None, joint: dict | None) -> Path:
    """Write ``result.npz`` (the arrays of :func:`build_result` and ``object_confidence_mask``)
    :data:`RESULT_CHUNK` frames at a time: the full-topology body and the object's projections are
    computed per chunk and streamed into an uncompressed ``.npz``
    (:class:`~intertrack.data.npz_stream.NpzStreamWriter`), so a long sequence's result is never in
    memory whole and :func:`~intertrack.data.npz_stream.open_npz` maps it back."""
    import torch

    from intertrack.data.npz_stream import NpzStreamWriter
    from intertrack.object.optimize import crop_masks, object_mask_iou
    from intertrack.structures.body import BodyParams

    body = joint if joint is not None else human
    t_frames = len(body["vertices_tracking"])
    with NpzStreamWriter(path) as w:
        if "param_body_pose" in body:
            from intertrack.body import load_body_model

            full = load_body_model("anny")
            params = BodyParams.from_numpy(body, "param_")
            rows = w.begin("human_vertices", (t_frames, full.num_vertices, 3), np.float32)
            for a in range(0, t_frames, RESULT_CHUNK):
                with torch.no_grad():
                    rows.write(full(params[a : a + RESULT_CHUNK]).vertices.float().numpy())
            w.end()
            w.add("human_faces", full.faces.numpy().astype(np.int64))
        else:
            w.add("human_vertices", np.asarray(body["vertices_tracking"], np.float32))
            w.add("human_faces", np.asarray(body["faces_tracking"], np.int64))
        for k, v in body.items():
            if k.startswith("param_"):
                w.add(k, np.asarray(v))
        if obj is not None:
            R, t, scale = (joint if joint is not None else obj)["R"], obj["t"], obj["scale"]
            template = "template_faces" in obj
            p = np.asarray(obj["canonical"])
            if template:
                w.add("object_template_vertices", p.astype(np.float32))
                w.add("object_faces", np.asarray(obj["template_faces"], np.int64))
            else:
                w.add("object_points_canonical", p.astype(np.float32))
            for k, v in (("R", R), ("t", t), ("scale", scale), ("visibility", obj["visibility"])):
                w.add(k, np.asarray(v, np.float32))
        for k in ("confidence_landmarks", "confidence_mask"):
            if k in human:
                w.add(f"human_{k}", np.asarray(human[k], np.float32))
        if obj is not None:
            iou = []
            for a in range(0, t_frames, RESULT_CHUNK):
                sl = slice(a, min(a + RESULT_CHUNK, t_frames))
                v = np.einsum("...ij,nj->...ni", R[sl], p.astype(np.float64))
                pts = (np.asarray(scale[sl])[..., None, None] * v + np.asarray(t[sl])[..., None, :]).astype(np.float32)
                m_obj, m_hum, _ = seq.masks(range(sl.start, sl.stop))
                iou.append(object_mask_iou(pts, crop_masks(m_obj, m_hum, seq.camera.K, 112)))
            w.add("object_confidence_mask", np.nan_to_num(np.concatenate(iou), nan=0.0).astype(np.float32))
    return path


def _learned_source_depth(points: PointsSeq) -> str | None:
    """The depth setting (learned / gt) of a learned source's points (HDM, the depth maps); None for noisy-gt."""
    return points.info.get("config", {}).get("depth") if points.source.startswith(("hdm", "depthmaps")) else None


def depth_source(points: PointsSeq, human: dict) -> str:
    """What sets the track's distance from the camera: a known height (``--person-height``), else
    the per-frame points' depth (a learned or the GT depth; noisy-gt's GT-based one), a learned one
    combined with the population height prior (``--height-prior-weight``). The image landmarks, when
    on, fix only where the body is in the image and how it is posed."""
    depth = _learned_source_depth(points)
    own = f"{points.source} points ({depth} depth)" if depth else f"{points.source} points"
    if "scene_scale" in human:
        height = f"person height {float(human['person_height']):.3f} m"
        weight = float(human.get("height_weight", 1.0))
        return height if weight == 1.0 else f"{own} and a {height} prior, weight {weight:g}"
    return own


def object_depth_source(points: PointsSeq, human: dict, joint: dict | None, num_frames: int) -> str:
    """What sets the object's distance from the camera: its per-frame points' depth, which the learned
    sources give relative to the person's (one crop and one reference depth for both), moved with the
    person when a height (known or the prior) rescales the scene, and the joint stage's contacts, which
    pull it onto the body in the frames with a contact."""
    depth = _learned_source_depth(points)
    if depth:
        out = f"{points.source} points at their depth relative to the person's (one crop, one {depth} depth for both)"
    else:
        out = f"{points.source} points"
    if "scene_scale" in human:
        out += f", moved with the person by the scene scale {float(human['scene_scale']):.3f}"
    if joint is not None:
        frames = json.loads(str(joint["log"])).get("frames_with_contact")
        if frames:
            out += f"; contacts with the body in {int(frames)} of {num_frames} frames"
    return out


def _stage_seconds(out: Path) -> dict[str, float]:
    res = {}
    for s in ("recon", "pose", "human", "object", "joint"):
        meta = out / s / "stage.json"
        if meta.is_file():
            sec = json.loads(meta.read_text()).get("seconds")
            if sec is not None:
                res[s] = round(float(sec), 2)
    return res


def write_outputs(seq: IntertrackSequence, out: Path, points: PointsSeq, human: dict, obj: dict | None,
                  joint: dict | None, *, overlay: bool = True, recording: bool = True,
                  eval_samples: int | None = None, protocols: tuple[str, ...] = PROTOCOLS) -> dict:  # fmt: skip
    """Write result.npz (+ metrics.json with GT, overlay, recording); returns the metrics."""
    from intertrack.data.npz_stream import open_npz
    from intertrack.data.result import TrackResult
    from intertrack.eval.protocols import Part
    from intertrack.eval.track import evaluate_track

    path = write_result(seq, out / "result.npz", human, obj, joint)
    result = TrackResult.from_arrays(open_npz(path), str(path))  # a long sequence's per-frame arrays mapped, not read
    metrics: dict = {"sequence": str(seq.root), "num_frames": len(seq), "recon": points.source,
                     "stage_seconds": _stage_seconds(out)}  # fmt: skip
    metrics["depth_source"] = depth_source(points, human)
    if obj is not None:
        metrics["object_depth_source"] = object_depth_source(points, human, joint, len(seq))
    if "scene_scale" in human:
        metrics["person_height"] = {"height_m": float(human["person_height"]), "scene_scale": float(human["scene_scale"]),
                                    "image_size_ratio": float(human["image_size_ratio"]),
                                    "weight": float(human.get("height_weight", 1.0))}  # fmt: skip
    if joint is not None:
        jl = json.loads(str(joint["log"]))
        metrics["contacts"] = {k: jl.get(k) for k in ("pairs", "frames_with_contact", "contact_distance_cm_before",
                                                      "contact_distance_cm_after")}  # fmt: skip
    if seq.has_gt:
        t0 = time.time()
        obj_part = None
        rotations = None
        if result.has_object:
            faces = result.object_faces
            obj_part = Part(result.object_points_cam(), faces)
            rotations = {"tracked": result.R, "topnet": obj["R_init"]}
            if joint is not None:
                rotations["object_stage"] = obj["R"]
        metrics.update(evaluate_track(seq, Part(result.human_vertices, result.human_faces), obj_part,
                                      input_human=points.human_points, input_object=points.object_points,
                                      rotations=rotations, num_samples=eval_samples, protocols=protocols,
                                      progress=True))  # fmt: skip
        metrics["evaluation_seconds"] = round(time.time() - t0, 2)
    write_json_atomic(out / "metrics.json", metrics)
    if overlay:
        from intertrack.viz.overlay import write_overlay, write_overlay_sheet

        write_overlay(seq, result, out / "overlay.mp4", progress=True)
        write_overlay_sheet(seq, result, out / "overlay.png")
    if recording:
        from intertrack.viz.recording import write_recording

        write_recording(seq, result, out / "result.rrd", progress=True)
    return metrics
