"""The human stage of ``intertrack track``: per-frame human points -> tracked body (arrays out)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.npz_stream import WindowStore
from intertrack.data.sequence import IntertrackSequence
from intertrack.errors import UserError
from intertrack.human.optimize import HumanOptConfig
from intertrack.ops.crop import mask_box
from intertrack.ops.windows import WindowConfig, head_rows, stitch
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["HumanMethod", "HumanStageConfig", "anny_height", "corrae_weights_id", "full_mesh", "image_size_ratio",
           "rescale_to_height", "run_human_stage", "run_human_windows", "sequence_shape", "tracked_height"]

HumanMethod = Literal["corrae", "nicp", "latent"]


@dataclass(frozen=True)
class HumanStageConfig:
    """Settings of the human stage."""

    method: HumanMethod = "corrae"
    """corrae (ours), nicp (fit to points without correspondence, then our optimisation) or latent
    (optimise CorrAE's latent codes): the paper's ablation."""
    opt: HumanOptConfig = field(default_factory=HumanOptConfig)
    """temporal human optimisation."""
    corrae_weights: Path | None = None
    """CorrAE weights (default: the packaged corrae_anny)."""
    heading: Literal["mediapipe", "off"] = "off"
    """mediapipe: a heading cue from the image (:mod:`intertrack.human.heading`), MediaPipe's torso
    direction (from the sequence's pose/mediapipe.npz, or MediaPipe run on its frames; needs the tool
    environment of `intertrack prepare --setup`), turns bodies that face the wrong way and keeps them
    turned (``opt.heading_weight``); off (the default, docs/tracking.md says why): the points alone decide."""
    heading_threshold_deg: float = 45.0
    """a fitted body facing more than this many degrees away from the cue is turned to face it."""
    landmarks: Literal["mediapipe", "off"] = "mediapipe"
    """mediapipe: the image's body landmarks (RUN/pose/, from the sequence's pose/mediapipe.npz or
    MediaPipe run on its frames; :mod:`intertrack.human.landmarks`) start every detected frame's body
    and hold it in the optimisation (2-D reprojection, the world landmarks' skeleton), the per-frame
    cloud a trimmed Chamfer term beside them; off: the points alone (the paper's human stage)."""
    min_visibility: float = 0.5
    """MediaPipe visibility below which a landmark is not used."""
    mask_margin: float = 0.03
    """a landmark farther than this fraction of the person's extent outside the person mask is not used
    (MediaPipe guesses the joints an object hides and reports them visible)."""
    population: Literal["adult", "any"] = "adult"
    """the body shapes the sequence's shape is fitted among: adult (Anny's ages 18 to 65, the people
    of BEHAVE and of ProciGen-Video; a cloud that shows only part of the body, a person behind a
    counter, otherwise fits a small child) or any (children too)."""

    @property
    def uses_landmarks(self) -> bool:
        """Whether the stage needs MediaPipe's landmarks (the body landmarks or the heading cue; the
        latent baseline has no body to place or turn)."""
        return self.method != "latent" and "mediapipe" in (self.landmarks, self.heading)


def corrae_weights_id(path: Path | None) -> str:
    """Path, size and mtime of the CorrAE weights: retrained weights invalidate the human stage."""
    from intertrack.models.weights import weights_id

    return weights_id(path, "corrae_anny", "CorrAE")


def run_human_stage(cfg: HumanStageConfig, points: PointsSeq, *, seq: IntertrackSequence | None = None,
                    landmarks: dict[str, np.ndarray] | None = None, progress: bool = True,
                    window: WindowConfig | None = None, cache: Path | None = None, key: str = "") -> dict[str, np.ndarray]:  # fmt: skip
    """Tracked body: ``vertices_tracking`` (T, V, 3), ``faces_tracking``, ``param_*`` (tracking
    topology, camera space), ``heading_cue`` (T, 3; NaN rows where MediaPipe gave none; with
    ``cfg.heading``), with ``cfg.landmarks`` the evidence ``lm_*`` (:class:`~intertrack.human.landmarks.LandmarkEvidence`'s
    fields, for the joint stage), per frame ``confidence_landmarks`` (T,) (the mean confidence of the
    mapped landmarks, 0 without a detection) and ``confidence_mask`` (T,) (IoU of the body's silhouette
    with the person mask, object pixels left out; 0 where both are empty), ``timings`` and ``log``
    (JSON). ``seq`` gives the masks of the silhouette term (``cfg.opt.silhouette_weight``) and the
    frames of the image cues; ``landmarks``: MediaPipe's arrays (the pipeline's RUN/pose/; None: read
    or computed from ``seq``). A sequence longer than ``window`` runs window by window
    (:func:`run_human_windows`; finished windows kept in ``cache`` under ``key``); a shorter one
    exactly as without windows."""
    if window is not None and window.applies(len(points)):
        return run_human_windows(cfg, points, window, seq=seq, landmarks=landmarks, cache=cache, key=key, progress=progress)
    from intertrack.body import load_body_model
    from intertrack.human.prior import GaussianPosePrior
    from intertrack.human.track import nicp_fit, optimize_latent, refine_fit, track_human
    from intertrack.models.corrae import load_corrae

    body = load_body_model("anny", topology="tracking")
    hp = torch.as_tensor(np.array(points.human_points))  # a copy: the cached points may be a read-only memmap
    prior = GaussianPosePrior.fit(body)
    t0 = time.time()
    out: dict[str, np.ndarray] = {}
    crops = None  # the human crops of the person masks: the silhouette term, the mask gate, the confidence
    if seq is not None:
        from intertrack.human.optimize import human_mask_crops

        m_obj, m_hum, _ = seq.masks()
        crops = human_mask_crops(m_hum, m_obj, seq.camera.K, cfg.opt.silhouette_size)
    masks = None
    if cfg.opt.silhouette_weight > 0 and cfg.method != "latent":  # the latent baseline has no body to splat
        if seq is None:
            raise ValueError("--human.silhouette-weight > 0 needs the sequence's masks (pass seq)")
        masks = crops
    cue, log = None, {}
    image_cues = cfg.method != "latent"  # the latent baseline has no body to turn or place
    if cfg.uses_landmarks and landmarks is None:
        if seq is None:
            raise ValueError("--heading / --landmarks mediapipe need the sequence's frames (pass seq), or set them off")
        from intertrack.human.landmarks import sequence_landmarks

        t1 = time.time()
        landmarks = sequence_landmarks(seq, progress=progress)
        log["landmarks_s"] = time.time() - t1
    if image_cues and cfg.heading == "mediapipe":
        from intertrack.human.heading import landmark_forward

        cue = landmark_forward(landmarks)
        out["heading_cue"] = cue.astype(np.float32)
    terms = None
    if image_cues and cfg.landmarks == "mediapipe":
        if seq is None:
            raise ValueError("--landmarks mediapipe needs the sequence's intrinsics (pass seq)")
        from intertrack.body.landmarks import landmark_map
        from intertrack.human.landmarks import landmark_evidence
        from intertrack.human.optimize import LandmarkTerms

        lmap = landmark_map(body)
        ev = landmark_evidence(landmarks, lmap, min_visibility=cfg.min_visibility, human_masks=m_hum,
                               mask_margin=cfg.mask_margin)  # fmt: skip
        terms = LandmarkTerms(lmap, ev, seq.camera.K, cfg.opt.reprojection_sigma, body.dtype)
        out.update({f"lm_{k}": np.asarray(getattr(ev, k)) for k in ("uv", "conf", "world_cam", "size_px", "reliable", "t_hips_cam")})
        out["confidence_landmarks"] = ev.conf.mean(1).astype(np.float32)
        log["landmark_map"] = dict(zip(lmap.names, lmap.kinds, strict=True))
    if cfg.method == "corrae":
        res = track_human(body, load_corrae(cfg.corrae_weights), hp, opt=cfg.opt, prior=prior, masks=masks,
                          heading_cue=cue, heading_threshold_deg=cfg.heading_threshold_deg, landmarks=terms,
                          progress=progress)  # fmt: skip
        params, verts, timings = res.params, res.vertices, res.timings
        timings["correspondence"] = timings["corrae"] + timings["fit"]
        log.update(res.log)
    elif cfg.method == "nicp":
        init = nicp_fit(body, hp, prior=prior)
        timings = {"correspondence": time.time() - t0}
        res = refine_fit(body, hp, init, opt=cfg.opt, prior=prior, masks=masks, heading_cue=cue,
                         heading_threshold_deg=cfg.heading_threshold_deg, landmarks=terms, progress=progress)  # fmt: skip
        params, verts = res.params, res.vertices
        timings.update(res.timings)
        log.update(res.log)
    else:
        verts, encode_s = optimize_latent(load_corrae(cfg.corrae_weights), hp)
        params, timings = None, {"correspondence": encode_s, "optimise": time.time() - t0 - encode_s}
    if params is not None and crops is not None:
        from intertrack.human.optimize import silhouette_iou

        out["confidence_mask"] = np.nan_to_num(silhouette_iou(body, verts, crops, cfg.opt)).astype(np.float32)
    timings["total"] = time.time() - t0
    out["vertices_tracking"] = verts.detach().float().numpy()
    out["faces_tracking"] = body.faces.numpy()
    if params is not None:
        out.update(params.to_numpy("param_"))
    out["timings"] = np.array(json.dumps(timings))
    out["log"] = np.array(json.dumps(log, default=float))
    return out


def sequence_shape(body, model, points, frames: int = 8, population: str = "adult") -> torch.Tensor:
    """The body shape (S,) of a whole sequence: CorrAE on ``frames`` frames spread evenly over it,
    the body fitted to each (unknown shape), the shapes averaged (what :func:`~intertrack.human.track.track_human`
    does on the frames of one piece). ``points`` (T, N, 3), read only at those frames."""
    from intertrack.body.fitting import fit_to_vertices
    from intertrack.human.track import corrae_vertices

    pick = np.unique(np.linspace(0, len(points) - 1, min(frames, len(points))).round().astype(int))
    corr = corrae_vertices(model, torch.as_tensor(np.asarray(points[pick])))
    return fit_to_vertices(body, corr, bounds=body.fit_bounds(population)).params.shape.mean(0)


_PER_FRAME_LANDMARKS = ("image", "world", "found", "R_world_to_cam", "t_hips_cam")


def run_human_windows(cfg: HumanStageConfig, points: PointsSeq, window: WindowConfig, *,
                      seq: IntertrackSequence | None = None, landmarks: dict[str, np.ndarray] | None = None,
                      cache: Path | None = None, key: str = "", progress: bool = True) -> dict[str, np.ndarray]:  # fmt: skip
    """:func:`run_human_stage` of a long sequence in the overlapping windows of ``window``
    (:mod:`intertrack.ops.windows`): one body shape for the whole sequence (:func:`sequence_shape`),
    then per window the per-frame fits and the temporal optimisation of its frames, its first two
    frames the previous window's results held fixed so that the acceleration term runs across the
    seam, the rest of the overlap optimised again and taken from this window. Only one window's
    points, masks and optimisation are in memory at a time;
    each finished window is kept in ``cache`` (:class:`~intertrack.data.npz_stream.WindowStore`) and
    a rerun under the same ``key`` starts after the last one kept. Same arrays as
    :func:`run_human_stage`; ``log`` holds each window's."""
    from intertrack.body import load_body_model
    from intertrack.human.prior import GaussianPosePrior
    from intertrack.models.corrae import load_corrae

    if cfg.method == "latent":
        raise UserError("--human.method latent has no windowed mode (CorrAE's codes have no seam to hold); "
                        "track the whole sequence at once with --window.size 0")  # fmt: skip
    t0 = time.time()
    t_frames = len(points)
    wins = window.windows(t_frames)
    store = WindowStore(cache, key)
    body = load_body_model("anny", topology="tracking")
    prior = GaussianPosePrior.fit(body)
    log: dict = {"windows": [list(w) for w in wins], "overlap": window.overlap}
    if cfg.uses_landmarks and landmarks is None:
        if seq is None:
            raise ValueError("--heading / --landmarks mediapipe need the sequence's frames (pass seq), or set them off")
        from intertrack.human.landmarks import sequence_landmarks

        landmarks = sequence_landmarks(seq, progress=progress)
    cue = None
    if cfg.heading == "mediapipe":
        from intertrack.human.heading import landmark_forward

        cue = landmark_forward(landmarks).astype(np.float32)
    lmap = None
    if cfg.landmarks == "mediapipe":
        if seq is None:
            raise ValueError("--landmarks mediapipe needs the sequence's intrinsics (pass seq)")
        from intertrack.body.landmarks import landmark_map

        lmap = landmark_map(body)
        log["landmark_map"] = dict(zip(lmap.names, lmap.kinds, strict=True))
    if (cfg.opt.silhouette_weight > 0 or lmap is not None) and seq is None:
        raise ValueError("--human.silhouette-weight > 0 needs the sequence's masks (pass seq)")
    model = load_corrae(cfg.corrae_weights) if cfg.method == "corrae" else None
    shape = None
    if model is not None:
        kept = store.load(0, "shape")
        if kept is None:
            shape = sequence_shape(body, model, points.human_points, population=cfg.population)
            store.save(0, {"shape": shape.numpy()}, "shape")
        else:
            shape = torch.as_tensor(kept["shape"], dtype=body.dtype)
    pieces, head = [], None
    for k, (a, b) in enumerate(wins):
        arrays = store.load(k)
        if arrays is None or not np.array_equal(arrays["window"], [a, b]):
            arrays = _human_window(cfg, body, prior, model, points, seq, landmarks, lmap, cue, a, b, shape, head, progress)
            store.save(k, arrays)
        pieces.append(arrays)
        if k + 1 < len(wins):
            head = BodyParams.from_numpy(arrays, "param_", dtype=body.dtype)[head_rows(wins, k)]
    out = stitch(pieces, wins, [name for name in pieces[0] if name not in ("window", "log", "timings")])
    out["faces_tracking"] = body.faces.numpy()
    if cue is not None:
        out["heading_cue"] = cue
    timings: dict[str, float] = {}
    for p in pieces:
        for name, v in json.loads(str(p["timings"])).items():
            timings[name] = timings.get(name, 0.0) + v
    timings["total"] = time.time() - t0
    log["window_logs"] = [json.loads(str(p["log"])) for p in pieces]
    out["timings"] = np.array(json.dumps(timings))
    out["log"] = np.array(json.dumps(log, default=float))
    return out


def _human_window(cfg: HumanStageConfig, body, prior, model, points: PointsSeq, seq, landmarks, lmap, cue, a: int, b: int,
                  shape, head: BodyParams | None, progress: bool) -> dict[str, np.ndarray]:  # fmt: skip
    """One window ``[a, b)`` of :func:`run_human_windows`: the arrays of its free frames (those after ``head``)."""
    from intertrack.human.optimize import human_mask_crops, silhouette_iou
    from intertrack.human.track import nicp_fit, refine_fit, track_human

    t0 = time.time()
    hp = torch.as_tensor(np.array(points.human_points[a:b]))
    out: dict[str, np.ndarray] = {}
    crops = m_hum = None
    if seq is not None:
        m_obj, m_hum, _ = seq.masks(range(a, b))
        crops = human_mask_crops(m_hum, m_obj, seq.camera.K, cfg.opt.silhouette_size)
        del m_obj
    masks = crops if cfg.opt.silhouette_weight > 0 else None
    terms = None
    if lmap is not None:
        from intertrack.human.landmarks import landmark_evidence
        from intertrack.human.optimize import LandmarkTerms

        lm = {name: np.asarray(landmarks[name])[a:b] for name in _PER_FRAME_LANDMARKS}
        ev = landmark_evidence(lm, lmap, min_visibility=cfg.min_visibility, human_masks=m_hum, mask_margin=cfg.mask_margin)
        terms = LandmarkTerms(lmap, ev, seq.camera.K, cfg.opt.reprojection_sigma, body.dtype)
        out.update({f"lm_{k}": np.asarray(getattr(ev, k)) for k in ("uv", "conf", "world_cam", "size_px", "reliable", "t_hips_cam")})
        out["confidence_landmarks"] = ev.conf.mean(1).astype(np.float32)
    del m_hum
    kw = {"opt": cfg.opt, "prior": prior, "masks": masks, "heading_cue": None if cue is None else cue[a:b],
          "heading_threshold_deg": cfg.heading_threshold_deg, "landmarks": terms, "progress": progress, "head": head}  # fmt: skip
    if model is not None:
        res = track_human(body, model, hp, shape=shape, population=cfg.population, **kw)
        res.timings["correspondence"] = res.timings["corrae"] + res.timings["fit"]
    else:
        t1 = time.time()
        res = refine_fit(body, hp, nicp_fit(body, hp, prior=prior), **kw)
        res.timings["correspondence"] = time.time() - t1
    if crops is not None:
        out["confidence_mask"] = np.nan_to_num(silhouette_iou(body, res.vertices, crops, cfg.opt)).astype(np.float32)
    out["vertices_tracking"] = res.vertices.detach().float().numpy()
    out.update(res.params.to_numpy("param_"))
    h = 0 if head is None else head.batch_size
    out = {name: v[h:] for name, v in out.items()}
    res.timings["total"] = time.time() - t0
    out["window"] = np.array([a, b])
    out["timings"] = np.array(json.dumps(res.timings))
    out["log"] = np.array(json.dumps({"window": [a, b], "held": h, **res.log}, default=float))
    return out


def full_mesh(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Full-topology vertices from tracked params ``param_*`` (or the tracking mesh when there are none)."""
    if "param_body_pose" not in arrays:
        return arrays["vertices_tracking"], arrays["faces_tracking"]
    from intertrack.body import load_body_model

    full = load_body_model("anny")
    params = BodyParams.from_numpy(arrays, "param_")
    with torch.no_grad():
        v = torch.cat([full(params[i : i + 64]).vertices for i in range(0, params.batch_size, 64)])
    return v.float().numpy(), full.faces.numpy()


def anny_height(shape: np.ndarray, scale: np.ndarray) -> float:
    """The standing height (metres) of an Anny body with per-frame ``shape`` (T, S; one shape, the
    first row is used) and ``scale`` (T,): the zero-pose height (full topology) times the mean scale."""
    from intertrack.body import load_body_model

    s = torch.as_tensor(np.asarray(shape, np.float32).reshape(-1, np.shape(shape)[-1])[:1])
    return float(load_body_model("anny").standing_height(s)[0]) * float(np.mean(scale))


def tracked_height(arrays: dict[str, np.ndarray]) -> float:
    """The tracked person's standing height (metres, :func:`anny_height` of the human stage's result)."""
    if "param_shape" not in arrays:
        raise UserError("the human stage's result has no body parameters (--human.method latent): no height to set")
    return anny_height(arrays["param_shape"], arrays["param_scale"])


def image_size_ratio(vertices: np.ndarray, K: np.ndarray, human_masks: np.ndarray, min_pixels: int = 50) -> float:
    """How large the tracked body looks against the person mask: the median over frames (those with
    at least ``min_pixels`` mask pixels) of sqrt(area of the bounding box of the projected
    ``vertices`` (T, V, 3) / area of the mask's bounding box); 1 where none has enough pixels."""
    ratios = _size_ratios(vertices, K, human_masks, min_pixels)
    return float(np.median(ratios)) if ratios else 1.0


def _size_ratios(vertices: np.ndarray, K: np.ndarray, human_masks: np.ndarray, min_pixels: int = 50) -> list[float]:
    """The per-frame ratios of :func:`image_size_ratio` (frames without enough mask pixels left out)."""
    K = np.asarray(K, np.float64)
    ratios = []
    for v, m in zip(np.asarray(vertices, np.float64), human_masks, strict=True):
        box = mask_box(m, min_pixels=min_pixels)
        if box is None or (v[:, 2] <= 1e-6).any():
            continue
        uv = (v @ K.T)[:, :2] / v[:, 2:]
        body = np.ptp(uv[:, 0]) * np.ptp(uv[:, 1])
        ratios.append(np.sqrt(body / ((box[2] - box[0]) * (box[3] - box[1]))))
    return ratios


def rescale_to_height(arrays: dict[str, np.ndarray], person_height: float, *, K: np.ndarray | None = None,
                      human_masks: np.ndarray | Callable[[range], np.ndarray] | None = None,
                      weight: float = 1.0) -> tuple[dict[str, np.ndarray], float]:  # fmt: skip
    """The human stage's ``arrays`` with the scene scaled by k about the camera centre (vertices,
    translations and per-frame scales times k: every projection unchanged), to the depth at which a
    person ``person_height`` metres tall, in the tracked pose, looks as large as the person mask:
    k = ``person_height`` / :func:`tracked_height` x :func:`image_size_ratio` of the full body against
    ``human_masks`` (T, H, W) through ``K`` (left out without them: the body then stands exactly that
    tall). The body keeps its shape's proportions, so it stands ratio x ``person_height`` tall. A known
    height replaces the size prior that fixes the depth of a reconstruction from one image (docs/tracking.md,
    "A known height"). ``human_masks`` may be a function of a range of frames returning their masks:
    the body and the masks are then taken 64 frames at a time (a long sequence). ``weight`` in (0, 1]
    moves the scene only part of the way, k ** ``weight`` (a height prior combined with the depth the
    scene has: their weighted geometric mean). Returns (arrays with ``scene_scale``, ``person_height``,
    ``height_weight`` and ``image_size_ratio`` added, k)."""
    if not 0.3 < person_height < 3.0:
        raise UserError(f"person height must be in metres, between 0.3 and 3, got {person_height}")
    if not 0.0 < weight <= 1.0:
        raise UserError(f"the height's weight must be in (0, 1], got {weight}")
    k = person_height / tracked_height(arrays)
    ratio = 1.0
    if human_masks is not None:
        if K is None:
            raise ValueError("rescale_to_height: human_masks need K")
        if callable(human_masks):
            t_frames, ratios = len(arrays["vertices_tracking"]), []
            for a in range(0, t_frames, 64):
                part = {name: v[a : a + 64] for name, v in arrays.items() if name.startswith("param_")}
                ratios += _size_ratios(full_mesh(part)[0], K, human_masks(range(a, min(a + 64, t_frames))))
            ratio = float(np.median(ratios)) if ratios else 1.0
        else:
            ratio = image_size_ratio(full_mesh(arrays)[0], K, human_masks)
    k = (k * ratio) ** weight
    out = dict(arrays)
    for key in ("vertices_tracking", "param_transl", "param_scale"):
        out[key] = (np.asarray(arrays[key]) * k).astype(np.asarray(arrays[key]).dtype)
    out["scene_scale"], out["person_height"], out["image_size_ratio"] = np.array(k), np.array(float(person_height)), np.array(ratio)
    out["height_weight"] = np.array(float(weight))
    return out, k
