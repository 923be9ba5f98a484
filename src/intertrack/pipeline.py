"""``intertrack track``: the tracker's stages over a run folder, each cached and resumable.

    RUN/config.yaml          resolved settings
    RUN/recon/points.npz     per-frame human/object points (PointsSeq) + recon/stage.json
    RUN/human/track.npz      body params, tracking-mesh vertices, timings + human/stage.json
    RUN/result.npz           human_vertices (T, V, 3) (full mesh), human_faces, body params (param_*)
    RUN/metrics.json         when the sequence has GT: human F-scores / Chamfer of the track and of its input

A stage is skipped when its output exists and was made with the same settings and the same input
(``stage.json`` holds a fingerprint of both); otherwise it is recomputed, and so is every later one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from intertrack.data.files import write_json_atomic, write_npz_atomic
from intertrack.data.sequence import IntertrackSequence, read_sequence
from intertrack.human.optimize import HumanOptConfig
from intertrack.recon.noisy_gt import NoisyGTConfig, noisy_gt_points
from intertrack.recon.points import PointsSeq
from intertrack.structures.body import BodyParams

__all__ = ["STAGES", "TrackConfig", "evaluate_human", "run_track"]

log = logging.getLogger(__name__)

STAGES = ("recon", "human")
HumanMethod = Literal["corrae", "nicp", "latent"]


@dataclass
class TrackConfig:
    """Settings of ``intertrack track``."""

    stages: tuple[str, ...] = ("recon", "human")
    """stages to run, in order (recon, human)."""
    recon: Literal["noisy-gt"] = "noisy-gt"
    """per-frame reconstruction source (noisy-gt: a benchmark source from the sequence's GT)."""
    noisy: NoisyGTConfig = field(default_factory=NoisyGTConfig)
    """noisy-gt settings."""
    human_method: HumanMethod = "corrae"
    """corrae (ours), nicp (fit to points without correspondence, then our optimisation) or latent
    (optimise CorrAE's latent codes): the paper's ablation."""
    human: HumanOptConfig = field(default_factory=HumanOptConfig)
    """temporal human optimisation."""
    corrae_weights: Path | None = None
    """CorrAE weights (default: the packaged corrae_anny)."""
    redo: bool = False
    """recompute the listed stages even if cached."""


def _fingerprint(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _weights_id(path: Path | None) -> str:
    """Path, size and mtime of the CorrAE weights: retrained weights invalidate the human stage."""
    from intertrack.models.weights import packaged_weights

    p = Path(path) if path else packaged_weights("corrae_anny")
    if not p.is_file():
        raise FileNotFoundError(f"CorrAE weights {p} not found")
    st = p.stat()
    return f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}"


def _cached(stage_dir: Path, fp: str, redo: bool) -> bool:
    meta = stage_dir / "stage.json"
    if redo or not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("fingerprint") == fp
    except json.JSONDecodeError:
        return False


def _run_human(cfg: TrackConfig, points: PointsSeq) -> dict[str, np.ndarray]:
    from intertrack.body import load_body_model
    from intertrack.human.optimize import optimize_human
    from intertrack.human.prior import GaussianPosePrior
    from intertrack.human.track import nicp_fit, optimize_latent, track_human
    from intertrack.models.corrae import load_corrae

    body = load_body_model("anny", topology="tracking")
    hp = torch.as_tensor(points.human_points)
    prior = GaussianPosePrior.fit(body)
    t0 = time.time()
    out: dict[str, np.ndarray] = {}
    if cfg.human_method == "corrae":
        res = track_human(body, load_corrae(cfg.corrae_weights), hp, opt=cfg.human, prior=prior, progress=True)
        params, verts, timings = res.params, res.vertices, res.timings
        timings["correspondence"] = timings["corrae"] + timings["fit"]
    elif cfg.human_method == "nicp":
        init = nicp_fit(body, hp, prior=prior)
        timings = {"correspondence": time.time() - t0}
        params, hist = optimize_human(body, hp, init, cfg.human, prior=prior, progress=True)
        timings["optimise"] = hist["seconds"]
        with torch.no_grad():
            verts = body(params).vertices
    else:
        verts, encode_s = optimize_latent(load_corrae(cfg.corrae_weights), hp)
        params, timings = None, {"correspondence": encode_s, "optimise": time.time() - t0 - encode_s}
    timings["total"] = time.time() - t0
    out["vertices_tracking"] = verts.detach().float().numpy()
    out["faces_tracking"] = body.faces.numpy()
    if params is not None:
        out.update(params.to_numpy("param_"))
    out["timings"] = np.array(json.dumps(timings))
    return out


def _full_mesh(human: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Full-topology vertices from the tracked params (or the tracking mesh when there are none)."""
    if "param_body_pose" not in human:
        return human["vertices_tracking"], human["faces_tracking"]
    from intertrack.body import load_body_model

    full = load_body_model("anny")
    params = BodyParams.from_numpy(human, "param_")
    with torch.no_grad():
        v = torch.cat([full(params[i : i + 64]).vertices for i in range(0, params.batch_size, 64)])
    return v.float().numpy(), full.faces.numpy()


def evaluate_human(seq: IntertrackSequence, human_vertices: np.ndarray, human_faces: np.ndarray | None,
                   points: PointsSeq) -> dict:  # fmt: skip
    """Human F-scores and Chamfer (normalized protocol, plus metric Chamfer in cm) of the tracked
    human and of the per-frame input points, against the GT."""
    from intertrack.eval.protocols import Part, evaluate_sequence

    gh, go = seq.gt_human(), seq.gt_object()
    gt_h = Part(gh.vertices, gh.faces)
    gt_o = Part(go.vertices_cam(), go.faces)
    pred_o = Part(points.object_points)
    out = {}
    for name, part in [("tracked", Part(human_vertices, human_faces)), ("input_points", Part(points.human_points))]:
        row = {}
        for protocol in ("normalized", "metric"):
            s = evaluate_sequence(part, pred_o, gt_h, gt_o, protocol=protocol).mean["human"]
            row[protocol] = s
        out[name] = row
    return out


def run_track(sequence: str | Path, out: str | Path, cfg: TrackConfig | None = None) -> dict:
    """Run the configured stages on ``sequence`` into the run folder ``out``; returns the metrics
    (empty without GT)."""
    cfg = cfg or TrackConfig()
    bad = [s for s in cfg.stages if s not in STAGES]
    if bad:
        raise ValueError(f"unknown stage(s) {', '.join(bad)}; available: {', '.join(STAGES)}")
    seq = read_sequence(sequence)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recon_dir, human_dir = out / "recon", out / "human"
    fp_recon = _fingerprint(str(Path(sequence).resolve()), cfg.recon, dataclasses.asdict(cfg.noisy))
    redo_rest = False
    if "recon" in cfg.stages:
        if _cached(recon_dir, fp_recon, cfg.redo):
            log.info("recon: cached (%s)", recon_dir / "points.npz")
        else:
            points = noisy_gt_points(seq, cfg.noisy, progress=True)
            points.save(recon_dir / "points.npz")
            write_json_atomic(recon_dir / "stage.json", {"fingerprint": fp_recon, "source": cfg.recon})
            redo_rest = True
    if not (recon_dir / "points.npz").is_file():
        raise FileNotFoundError(f"{recon_dir / 'points.npz'} missing: run the recon stage first")
    points = PointsSeq.load(recon_dir / "points.npz")
    if len(points) != len(seq):
        raise ValueError(f"{recon_dir / 'points.npz'} has {len(points)} frames, the sequence {len(seq)}")
    weights = _weights_id(cfg.corrae_weights) if cfg.human_method != "nicp" else None
    fp_human = _fingerprint(fp_recon, cfg.human_method, dataclasses.asdict(cfg.human), weights)
    if "human" in cfg.stages:
        if _cached(human_dir, fp_human, cfg.redo or redo_rest):
            log.info("human: cached (%s)", human_dir / "track.npz")
        else:
            human = _run_human(cfg, points)
            write_npz_atomic(human_dir / "track.npz", **human)
            write_json_atomic(human_dir / "stage.json", {"fingerprint": fp_human, "method": cfg.human_method})
    if not (human_dir / "track.npz").is_file():
        return {}
    with np.load(human_dir / "track.npz") as d:
        human = {k: d[k] for k in d}
    verts, faces = _full_mesh(human)
    params = {k: v for k, v in human.items() if k.startswith("param_")}
    write_npz_atomic(out / "result.npz", human_vertices=verts, human_faces=faces, **params)
    metrics = {}
    if seq.has_gt:
        metrics = {"sequence": str(sequence), "human_method": cfg.human_method,
                   "timings_s": json.loads(str(human["timings"])), "num_frames": len(seq),
                   **evaluate_human(seq, verts, faces, points)}  # fmt: skip
        write_json_atomic(out / "metrics.json", metrics)
    return metrics
