"""The human stage of ``intertrack track``: per-frame human points -> tracked body (arrays out)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.sequence import IntertrackSequence
from intertrack.human.optimize import HumanOptConfig
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["HumanMethod", "HumanStageConfig", "corrae_weights_id", "full_mesh", "run_human_stage"]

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
    turned (``opt.heading_weight``); off (the default, see the README for why): the points alone decide."""
    heading_threshold_deg: float = 45.0
    """a fitted body facing more than this many degrees away from the cue is turned to face it."""


def corrae_weights_id(path: Path | None) -> str:
    """Path, size and mtime of the CorrAE weights: retrained weights invalidate the human stage."""
    from intertrack.models.weights import weights_id

    return weights_id(path, "corrae_anny", "CorrAE")


def run_human_stage(cfg: HumanStageConfig, points: PointsSeq, *, seq: IntertrackSequence | None = None,
                    progress: bool = True) -> dict[str, np.ndarray]:  # fmt: skip
    """Tracked body: ``vertices_tracking`` (T, V, 3), ``faces_tracking``, ``param_*`` (tracking
    topology, camera space), ``heading_cue`` (T, 3; NaN rows where MediaPipe gave none; with
    ``cfg.heading``), ``timings`` and ``log`` (JSON). ``seq`` gives the masks of the optional
    silhouette term (``cfg.opt.silhouette_weight``) and the frames of the heading cue."""
    from intertrack.body import load_body_model
    from intertrack.human.prior import GaussianPosePrior
    from intertrack.human.track import nicp_fit, optimize_latent, refine_fit, track_human
    from intertrack.models.corrae import load_corrae

    body = load_body_model("anny", topology="tracking")
    hp = torch.as_tensor(points.human_points)
    prior = GaussianPosePrior.fit(body)
    t0 = time.time()
    out: dict[str, np.ndarray] = {}
    masks = None
    if cfg.opt.silhouette_weight > 0 and cfg.method != "latent":  # the latent baseline has no body to splat
        if seq is None:
            raise ValueError("--human.silhouette-weight > 0 needs the sequence's masks (pass seq)")
        from intertrack.human.optimize import human_mask_crops

        m_obj, m_hum, _ = seq.masks()
        masks = human_mask_crops(m_hum, m_obj, seq.camera.K, cfg.opt.silhouette_size)
    cue, log = None, {}
    if cfg.heading == "mediapipe" and cfg.method != "latent":  # the latent baseline has no body to turn
        if seq is None:
            raise ValueError("--heading mediapipe needs the sequence's frames (pass seq), or --heading off")
        from intertrack.human.heading import landmark_forward, sequence_landmarks

        t1 = time.time()
        cue = landmark_forward(sequence_landmarks(seq, progress=progress))
        out["heading_cue"] = cue.astype(np.float32)
        log["landmarks_s"] = time.time() - t1
    if cfg.method == "corrae":
        res = track_human(body, load_corrae(cfg.corrae_weights), hp, opt=cfg.opt, prior=prior, masks=masks,
                          heading_cue=cue, heading_threshold_deg=cfg.heading_threshold_deg, progress=progress)  # fmt: skip
        params, verts, timings = res.params, res.vertices, res.timings
        timings["correspondence"] = timings["corrae"] + timings["fit"]
        log.update(res.log)
    elif cfg.method == "nicp":
        init = nicp_fit(body, hp, prior=prior)
        timings = {"correspondence": time.time() - t0}
        res = refine_fit(body, hp, init, opt=cfg.opt, prior=prior, masks=masks, heading_cue=cue,
                         heading_threshold_deg=cfg.heading_threshold_deg, progress=progress)  # fmt: skip
        params, verts = res.params, res.vertices
        timings.update(res.timings)
        log.update(res.log)
    else:
        verts, encode_s = optimize_latent(load_corrae(cfg.corrae_weights), hp)
        params, timings = None, {"correspondence": encode_s, "optimise": time.time() - t0 - encode_s}
    timings["total"] = time.time() - t0
    out["vertices_tracking"] = verts.detach().float().numpy()
    out["faces_tracking"] = body.faces.numpy()
    if params is not None:
        out.update(params.to_numpy("param_"))
    out["timings"] = np.array(json.dumps(timings))
    out["log"] = np.array(json.dumps(log, default=float))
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
