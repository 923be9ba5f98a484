"""``intertrack track``: the tracker's stages over a run folder, each cached and resumable.

    RUN/config.yaml           resolved settings
    RUN/recon/points.npz      per-frame human/object points (PointsSeq)
    RUN/pose/landmarks.npz    MediaPipe Pose's body landmarks of every frame (with --landmarks mediapipe or --heading mediapipe)
    RUN/human/track.npz       tracked body (tracking topology): params, vertices, timings
    RUN/object/track.npz      visibility, TOPNet rotations, canonical shape, per-frame R, t, scale
    RUN/joint/track.npz       contact pairs, refined body params and object rotations
    RUN/result.npz            DESIGN.md's result (full-topology body, object, visibility)
    RUN/metrics.json          with GT: every protocol, track vs input points, rotation errors, timings
    RUN/overlay.mp4, RUN/result.rrd   the track drawn over the frames; a rerun recording

Every stage has the same shape: a settings dataclass, inputs read from the run folder, arrays out
(``<stage>/track.npz`` + ``<stage>/stage.json`` holding a fingerprint of the settings and of the
inputs). A cached stage is skipped; a recomputed one invalidates every later stage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from intertrack.data.files import write_json_atomic
from intertrack.data.npz_stream import clear_windows, open_npz, write_npz_stored_atomic
from intertrack.data.sequence import read_sequence
from intertrack.errors import UserError
from intertrack.human.optimize import DEFAULT_STEPS
from intertrack.human.stage import (
    HumanStageConfig,
    anny_height,
    corrae_weights_id,
    rescale_to_height,
    run_human_stage,
)
from intertrack.joint.optimize import JointOptConfig
from intertrack.models.weights import file_id, packaged_weights
from intertrack.object.stage import ObjectStageConfig, run_object_stage, topnet_weights_id
from intertrack.ops.windows import WindowConfig
from intertrack.recon.depthmaps import DepthMapsConfig, depthmap_points, depthmaps_weights_ids
from intertrack.recon.hdm import HDMConfig, hdm_points, hdm_weights_ids
from intertrack.recon.noisy_gt import NoisyGTConfig, noisy_gt_points
from intertrack.recon.points import PointsSeq

__all__ = ["DEFAULT_HEIGHT_PRIOR_WEIGHT", "DEFAULT_HUMAN_STEPS", "DEFAULT_OBJECT_CARVE_OUTSIDE", "DEFAULT_OBJECT_FUSE_SUPPORT", "DEFAULT_OBJECT_SILHOUETTE_WEIGHT", "DEFAULT_TOPNET", "STAGES", "TrackConfig", "height_prior_weight", "object_source_defaults", "recon_fingerprint", "run_track", "with_source_defaults",
           "write_recon_stage"]

log = logging.getLogger(__name__)

STAGES = ("recon", "pose", "human", "object", "joint")


@dataclass
class TrackConfig:
    """Settings of ``intertrack track``."""

    stages: tuple[str, ...] = STAGES
    """stages to run, in order (recon, human, object, joint); later stages need the earlier ones' caches."""
    recon: Literal["hdm", "depthmaps", "noisy-gt"] = "depthmaps"
    """per-frame reconstruction source: depthmaps (the default) or hdm (the paper's point diffusion;
    ``--preset paper``), both from the frames and masks, or noisy-gt (a benchmark source made from the
    sequence's GT)."""
    hdm: HDMConfig = field(default_factory=HDMConfig)
    depthmaps: DepthMapsConfig = field(default_factory=DepthMapsConfig)
    noisy: NoisyGTConfig = field(default_factory=NoisyGTConfig)
    human: HumanStageConfig = field(default_factory=HumanStageConfig)
    object: ObjectStageConfig = field(default_factory=ObjectStageConfig)
    joint: JointOptConfig = field(default_factory=JointOptConfig)
    overlay: bool = True
    """write RUN/overlay.mp4 (and overlay.png, a contact sheet)."""
    recording: bool = True
    """write RUN/result.rrd (rerun)."""
    eval_samples: int | None = None
    """surface samples per part for metrics.json (default: each protocol's, 8,192 or 10,000)."""
    protocols: tuple[str, ...] = ("normalized",)
    """evaluation protocols of metrics.json when the sequence has GT (each costs a scoring pass of the
    track and of the input points; ``intertrack eval RUN --protocol all`` scores the others later)."""
    window: WindowConfig = field(default_factory=WindowConfig)
    """long sequences: the human, object and joint stages run in overlapping windows of this many
    frames and the recon stage in chunks of them, each kept as it finishes (bounded memory; a stopped
    run continues with the first unfinished one). A sequence no longer than one window runs as one
    piece, exactly as with windows off."""
    redo: bool = False
    """recompute the listed stages even if cached."""
    person_height: float | Literal["gt"] | None = None
    """the person's standing height in metres, if you know it (``gt``: the GT body's, for benchmarks):
    after the human stage the whole scene (body and per-frame points) is scaled about the camera to
    the depth at which a person this tall, in the tracked pose, is as large as the person mask
    (:func:`intertrack.human.stage.rescale_to_height`), which every projection allows; the object and
    joint stages and the result then have that scale. Without it a learned depth is combined with
    the population's height (``height_prior_weight``). The human stage's own cache is kept: another
    height reruns the object and joint stages only."""
    height_prior_weight: float | None = None
    """with no ``person_height`` and a learned depth (``--recon depthmaps`` or ``hdm`` at
    ``depth=learned``): the scene is scaled as for a known height, to the body model's adult
    population's geometric-mean height (about 1.70 m for Anny), but only part of the way, k ** weight
    (the weighted geometric mean of the learned depth and the height's); 0: the learned depth alone
    (``--preset paper``); 1: the population's height as if known. None: the recon source's
    (:data:`DEFAULT_HEIGHT_PRIOR_WEIGHT`)."""


DEFAULT_TOPNET = {"hdm": "topnet_nohuman", "depthmaps": "topnet_nohuman", "noisy-gt": "topnet"}
"""The packaged TOPNet each recon source uses when no weights are given. On HDM's points the human
stage's body is a few cm to decimetres off, and the model trained without human features turns the
object better from it (docs/tracking.md: on four validation sequences
rotation 28.8 -> 14.2 degrees, object F@1cm 0.235 -> 0.275); on noisy-gt's near-GT bodies the full
model is the better one (the rotation ablation with GT bodies)."""


DEFAULT_HUMAN_STEPS = {"hdm": 1000, "depthmaps": 200, "noisy-gt": DEFAULT_STEPS}
"""The human optimisation's most Adam steps for each recon source when ``--human.steps`` is not given
(fewer when the loss flattens, ``HumanOptConfig.stop_tol``). On the depth maps' points, started from the
body landmarks, what more steps buy depends on the sequence: human F@1cm at GT depth (steps 0 / 50 /
100 / 200 / 300 / 600) rose 0.27 / 0.39 / 0.41 / 0.44 / 0.44 on a monitor push and peaked early on a chair
push whose person stands behind the chair, 0.24 / 0.34 / 0.34 / 0.31 / 0.31 / 0.32: 200 keeps most of
both, and the whole tracker at 200 steps beats its input on the test split (docs/results.md). HDM's clouds
are spread and a few cm off: without the landmarks the optimisation kept gaining after 200 steps (four
validation sequences, learned depth: human F@1cm 0.157 -> 0.180 at 1000), at ~4x the time; on
noisy-gt's near-GT points 200 is enough."""


DEFAULT_SCALE_WEIGHT = {"hdm": 100.0, "depthmaps": 100.0, "noisy-gt": 0.0}
"""The weight of the human optimisation's prior on the per-frame body scale when
``--human.scale-weight`` is not given. HDM's human clouds are too small (0.81 of the GT's radius,
docs/per-frame-models.md); a free scale follows them and the silhouette then draws
the smaller body towards the camera. Holding the scale near 1 leaves the body's size to its shape.
The whole tracker on the ten test sequences, normalized F@1cm human / combined, without -> with
(docs/results.md): learned depth 0.200 / 0.240 -> 0.211 / 0.245, GT depth
0.276 / 0.355 -> 0.292 / 0.362 (human better on 9 and 8 of 10), the object unchanged; chosen on four
val sequences first (human stage, learned depth: 0.188 -> 0.195). noisy-gt's clouds have the GT's
size on average: there the free scale absorbs its per-frame scale jitter."""


DEFAULT_REPROJECTION_WEIGHT = {"hdm": 3e3, "depthmaps": 3e3, "noisy-gt": 300.0}
"""The weight of the landmarks' reprojection term (``--human.reprojection-weight``) per recon source
when left at None: the image wins over a learned cloud and defers to a near-GT one
(docs/body-from-landmarks.md has the sweep)."""

DEFAULT_CHAMFER_TRIM = {"hdm": 0.2, "depthmaps": 0.2, "noisy-gt": 0.0}
"""The Chamfer term's trimmed fraction (``--human.chamfer-trim``) per recon source when left at None
and the stage has landmarks: HDM's clouds have points in the wrong place; noisy-gt's hardly any."""

DEFAULT_HEIGHT_PRIOR_WEIGHT = {"hdm": 0.5, "depthmaps": 0.0}
"""The population height prior's weight (``--height-prior-weight``) per learned-depth source when left
at None. Six val sequences, the whole tracker at the learned depth, human / object / combined F@1cm
(normalized): with the depth maps' current weights 0 scores 0.285 / 0.429 / 0.372 against 0.5's
0.254 / 0.433 / 0.359 (the human stage draws the body about 5% shorter than the person, so the prior
moves the scene too far; docs/tracking.md); with their weights before the last fine-tuning, and on
HDM's points, 0.5 was the best of 0 / 0.5 / 1."""

DEFAULT_OBJECT_SILHOUETTE_WEIGHT = {"hdm": 1e-3, "depthmaps": 3e-2, "noisy-gt": 1e-3}
"""The weight of the object's occlusion-aware silhouette term (``--object.silhouette-weight``) per recon
source when left at None. The paper's 1e-3 trusted its clouds; on the depth maps' points the mask is the
better evidence: six val sequences, learned depth, the whole tracker's object / combined F@1cm
(normalized) 1e-3 0.303 / 0.298, 1e-2 0.333 / 0.312, 3e-2 0.338 / 0.314, 1e-1 0.333 / 0.313
(docs/tracking.md; the depth-map weights before their generator-3 fine-tuning). At the GT depth, where
the points are placed right, the paper's 1e-3 scores higher on the test split (docs/results.md). HDM's
and noisy-gt's keep the paper's weight (not swept)."""


DEFAULT_OBJECT_FUSE_SUPPORT = {"hdm": 0.0, "depthmaps": 0.1, "noisy-gt": 0.0}
"""The support a fused canonical point needs (``--object.fuse-support``; 0: the most visible frame's
points, the paper's) per recon source when left at None. On the depth maps' points every frame sees
the object front and back and the frames agree: six val sequences, learned depth, object F@1cm of the
tracked result with its canonical shape replaced 0.411 (one frame) -> 0.418 / 0.422 / 0.423 / 0.402 at
support 0 / 0.05 / 0.1 / 0.2; on the ten test sequences the whole tracker's object 0.267 -> 0.296
(learned depth) and 0.418 -> 0.461 (GT depth) with a statistical outlier removal after the fusion,
0.308 and 0.478 without it (the default). On noisy-gt's points, each frame already near the GT
surface, fusing blurs it by the poses' errors: 0.715 -> 0.659 on the test split (with the outlier
removal), so off there; HDM's keep the paper's (not measured)."""

DEFAULT_OBJECT_CARVE_OUTSIDE = {"hdm": 0.0, "depthmaps": 0.1, "noisy-gt": 0.0}
"""The fraction of its visible frames in which a canonical point may project off the object and human
masks before carving drops it (``--object.carve-outside``; 0: no carving) per recon source when left at
None. On the depth maps' points, fused: six val sequences, learned depth, object F@1cm of the tracked
result with its canonical shape fused and carved 0.425 (not carved) -> 0.433 / 0.431 / 0.431 at 0.05 /
0.1 / 0.2 (0.05 and 0.1 better on all six); on the ten test sequences the whole tracker's object
+0.005 (GT depth) and +0.004 (learned depth), its mask IoU 0.80 -> 0.86. Off on noisy-gt's points
(already on the surface) and HDM's (not measured)."""


def object_source_defaults(opt, recon: str):
    """An :class:`~intertrack.object.optimize.ObjectOptConfig` with the settings whose default depends on
    the recon source filled in where left at None: the silhouette's weight
    (:data:`DEFAULT_OBJECT_SILHOUETTE_WEIGHT`), the fused shape's support (:data:`DEFAULT_OBJECT_FUSE_SUPPORT`)
    and its carving (:data:`DEFAULT_OBJECT_CARVE_OUTSIDE`)."""
    return _fill_unset(opt, [("silhouette_weight", DEFAULT_OBJECT_SILHOUETTE_WEIGHT), ("fuse_support", DEFAULT_OBJECT_FUSE_SUPPORT),
                             ("carve_outside", DEFAULT_OBJECT_CARVE_OUTSIDE)], recon)  # fmt: skip


def _fill_unset(settings, tables: list[tuple[str, dict]], recon: str):
    """``settings`` (a dataclass) with each field named in ``tables`` that is None set to its table's
    value for ``recon``; ``settings`` itself when none is None."""
    fill = {k: table[recon] for k, table in tables if getattr(settings, k) is None}
    return dataclasses.replace(settings, **fill) if fill else settings


def with_source_defaults(cfg: TrackConfig) -> TrackConfig:
    """``cfg`` with the settings whose default depends on the recon source filled in where left at
    None: the TOPNet weights (:data:`DEFAULT_TOPNET`), the human optimisation's steps
    (:data:`DEFAULT_HUMAN_STEPS`), its scale prior (:data:`DEFAULT_SCALE_WEIGHT`), reprojection
    weight and Chamfer trim, the object silhouette's weight and the fused shape's support and carving
    (:func:`object_source_defaults`) and the population height prior's (:data:`DEFAULT_HEIGHT_PRIOR_WEIGHT`)."""
    if cfg.recon not in DEFAULT_TOPNET:
        raise ValueError(f"unknown recon source {cfg.recon!r}; choose hdm, depthmaps or noisy-gt")
    landmarks = cfg.human.landmarks != "off"
    tables = [("steps", DEFAULT_HUMAN_STEPS), ("scale_weight", DEFAULT_SCALE_WEIGHT), ("reprojection_weight", DEFAULT_REPROJECTION_WEIGHT)]
    if landmarks:
        tables.append(("chamfer_trim", DEFAULT_CHAMFER_TRIM))
    opt = _fill_unset(cfg.human.opt, tables, cfg.recon)
    if opt is not cfg.human.opt:
        cfg = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, opt=opt))
    opt = object_source_defaults(cfg.object.opt, cfg.recon)
    if opt is not cfg.object.opt:
        cfg = dataclasses.replace(cfg, object=dataclasses.replace(cfg.object, opt=opt))
    if cfg.height_prior_weight is None:
        cfg = dataclasses.replace(cfg, height_prior_weight=height_prior_weight(cfg))
    if cfg.object.topnet_weights is not None or cfg.object.rotations != "topnet":
        return cfg
    weights = packaged_weights(DEFAULT_TOPNET[cfg.recon])
    return dataclasses.replace(cfg, object=dataclasses.replace(cfg.object, topnet_weights=weights))


def person_height_and_weight(cfg: TrackConfig, seq) -> tuple[float, float] | None:
    """The height (metres) the scene is scaled to after the human stage and the weight of that move
    (``TrackConfig.person_height``, ``height_prior_weight``): a given height or the GT's with weight 1;
    with neither and a learned depth, the body model's adult population's geometric-mean height
    (:meth:`~intertrack.body.base.BodyModel.population_height`) with ``height_prior_weight``; None
    when the scene keeps its depth."""
    if cfg.person_height == "gt":
        return gt_person_height(seq), 1.0
    if cfg.person_height is not None:
        return float(cfg.person_height), 1.0
    depth = {"hdm": cfg.hdm.depth, "depthmaps": cfg.depthmaps.depth}.get(cfg.recon)
    weight = height_prior_weight(cfg)
    if depth != "learned" or weight == 0:
        return None
    return ANNY_POPULATION_HEIGHT, weight


def height_prior_weight(cfg: TrackConfig) -> float:
    """The population height prior's weight of a run: ``cfg.height_prior_weight``, or where None the
    recon source's default (:data:`DEFAULT_HEIGHT_PRIOR_WEIGHT`; 0 for sources without a learned depth)."""
    if cfg.height_prior_weight is not None:
        return float(cfg.height_prior_weight)
    return DEFAULT_HEIGHT_PRIOR_WEIGHT.get(cfg.recon, 0.0)


ANNY_POPULATION_HEIGHT = 1.6981594134120068
"""Anny's adult geometric-mean standing height in metres, the population height prior's height:
:meth:`~intertrack.body.base.BodyModel.population_height` of the packaged Anny (1,000 seeded adults;
computing it builds the full model and poses them, 2-4 s, so it is kept here and a test recomputes it)."""


def gt_person_height(seq) -> float:
    """The standing height (metres) of a sequence's GT body (``--person-height gt``)."""
    gt = seq.gt_human()
    if gt is None or "shape" not in gt.params or gt.body_model != "anny":
        raise UserError(f"{seq.root}: --person-height gt needs Anny GT body parameters (gt/human.npz); give the height in metres")
    return anny_height(gt.params["shape"], gt.params.get("scale", np.ones(1)))


def _fingerprint(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _stage(out: Path, name: str, fp: str, run: bool, redo: bool, compute: Callable[[], dict],
           file: str = "track.npz") -> tuple[dict | None, bool]:  # fmt: skip
    """Load ``out/name/file`` when cached with fingerprint ``fp``; else compute it if the stage
    is to ``run``. Returns (arrays or None, recomputed)."""
    d = out / name
    meta = d / "stage.json"
    cached = False
    if not redo and meta.is_file() and (d / file).is_file():
        try:
            cached = json.loads(meta.read_text()).get("fingerprint") == fp
        except json.JSONDecodeError:
            cached = False
    if cached:
        log.info("%s: cached (%s)", name, d / file)
        return open_npz(d / file), False  # large arrays mapped, not read (a long sequence's points)
    if not run:
        if (d / file).is_file():
            log.warning("%s: the cached result was made with other settings or inputs and the stage is not in "
                        "--stages; it and the stages after it are not used", name)  # fmt: skip
        return None, False
    if redo:
        clear_windows(d / "windows")  # the finished windows of an earlier try
    t0 = time.time()
    arrays = compute()
    if isinstance(arrays, Path):  # written already (a long sequence's chunks streamed into it)
        os.replace(arrays, d / file)
        arrays = open_npz(d / file)
    else:
        write_npz_stored_atomic(d / file, **arrays)
    write_json_atomic(meta, {"fingerprint": fp, "seconds": time.time() - t0})
    clear_windows(d / "windows")
    return arrays, True


def _merge_info(infos: list[dict], frames: list[int]) -> dict:
    """One info dict of a recon made in chunks: per-frame lists joined, numbers that differ averaged
    over the chunks' frames, anything else the first chunk's."""
    out = {}
    for k, v in infos[0].items():
        vals = [i.get(k) for i in infos]
        if all(isinstance(x, list) for x in vals):
            out[k] = [y for x in vals for y in x]
        elif all(isinstance(x, float) for x in vals):
            out[k] = float(np.average(vals, weights=frames))
        else:
            out[k] = v
    return out


def _recon_in_chunks(out: Path, reconstruct: Callable[[list[int]], PointsSeq], num_frames: int, window: WindowConfig,
                     key: str) -> Path:  # fmt: skip
    """The recon of a long sequence in chunks of ``window.size`` frames, each kept as it finishes
    (RUN/recon/windows/; a rerun under the same ``key`` continues after the last one kept), then
    streamed into one points file; returns its path (not yet under its final name)."""
    from intertrack.data.npz_stream import NpzStreamWriter, WindowStore

    store = WindowStore(out / "recon" / "windows", key)
    chunks = [(a, min(a + window.size, num_frames)) for a in range(0, num_frames, window.size)]
    for k, (a, b) in enumerate(chunks):
        kept = store.load(k)
        if kept is None or not np.array_equal(kept["window"], [a, b]):
            store.save(k, {**reconstruct(list(range(a, b))).to_arrays(), "window": np.array([a, b])})
    first = store.load(0)
    n_h, n_o = first["human_points"].shape[1], first["object_points"].shape[1]
    infos = []
    path = out / "recon" / "windows" / "points.npz"
    with NpzStreamWriter(path) as w:
        for name, n in (("human_points", n_h), ("object_points", n_o)):
            rows = w.begin(name, (num_frames, n, 3), np.float32)
            for k in range(len(chunks)):
                part = store.load(k)
                rows.write(part[name])
                if name == "human_points":
                    infos.append(json.loads(str(part["info"])))
            w.end()
        w.add("source", first["source"])
        w.add("info", np.array(json.dumps(_merge_info(infos, [b - a for a, b in chunks]))))
    return path


def _recon_chunked(cfg: TrackConfig, num_frames: int) -> bool:
    """Whether the recon runs in chunks of the windows (per-frame sources only: noisy-gt draws from one
    generator over all frames)."""
    return cfg.window.applies(num_frames) and cfg.recon != "noisy-gt"


def sequence_files_id(sequence: str | Path) -> str:
    """A fingerprint of the input files of a sequence folder (``sequence.json``, ``frames/``, ``gt/``,
    ``pose/``: :func:`~intertrack.models.weights.file_id` of each): every stage reads the frames or masks, so a sequence
    prepared again (new masks) into the same run folder is tracked again, not read from the cache."""
    root = Path(sequence).resolve()
    files = [root / "sequence.json"] if (root / "sequence.json").is_file() else []
    for sub in ("frames", "gt", "pose"):
        files += [p for p in (root / sub).rglob("*") if p.is_file()] if (root / sub).is_dir() else []
    files.sort()
    return _fingerprint([file_id(p) for p in files])


def recon_fingerprint(sequence: str | Path, cfg: TrackConfig) -> str:
    """The fingerprint of the recon stage of ``sequence`` under ``cfg`` (the sequence's files, the
    source, its settings, its weights; the chunks of a long sequence)."""
    asd, where = dataclasses.asdict, (str(Path(sequence).resolve()), sequence_files_id(sequence))
    chunks = (asd(cfg.window),) if _recon_chunked(cfg, read_sequence(sequence, validate=False).meta.num_frames) else ()
    if cfg.recon == "hdm":
        return _fingerprint(where, cfg.recon, asd(cfg.hdm), hdm_weights_ids(cfg.hdm), *chunks)
    if cfg.recon == "depthmaps":
        return _fingerprint(where, cfg.recon, asd(cfg.depthmaps), depthmaps_weights_ids(cfg.depthmaps), *chunks)
    if cfg.recon == "noisy-gt":
        return _fingerprint(where, cfg.recon, asd(cfg.noisy))
    raise ValueError(f"unknown recon source {cfg.recon!r}; choose hdm, depthmaps or noisy-gt")


def write_recon_stage(out: str | Path, sequence: str | Path, cfg: TrackConfig, points: PointsSeq) -> Path:
    """Write ``points`` as the cached recon stage of the run folder ``out`` for ``sequence`` under
    ``cfg``, so that :func:`run_track` uses them instead of reconstructing. Only for points equal to
    what ``cfg``'s source computes, such as a learned-depth recon moved to the GT depth with
    :meth:`~intertrack.recon.points.PointsSeq.at_depths` (the benchmarks' GT-depth runs)."""
    d = Path(out) / "recon"
    write_npz_stored_atomic(d / "points.npz", **points.to_arrays())
    write_json_atomic(d / "stage.json", {"fingerprint": recon_fingerprint(sequence, cfg), "seconds": 0.0, "written_by": "write_recon_stage"})
    return d / "points.npz"


def run_track(sequence: str | Path, out: str | Path, cfg: TrackConfig | None = None) -> dict:
    """Run the configured stages on ``sequence`` into the run folder ``out``; returns the metrics
    (without GT: only the timings)."""
    cfg = with_source_defaults(cfg or TrackConfig())
    bad = [s for s in cfg.stages if s not in STAGES]
    if bad:
        raise ValueError(f"unknown stage(s) {', '.join(bad)}; available: {', '.join(STAGES)}")
    if cfg.height_prior_weight is not None and not 0.0 <= cfg.height_prior_weight <= 1.0:  # before any work
        raise UserError(f"--height-prior-weight must be between 0 (off) and 1, got {cfg.height_prior_weight}")
    seq = read_sequence(sequence)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    redo = {s: cfg.redo and s in cfg.stages for s in STAGES}
    asd = dataclasses.asdict

    fp = recon_fingerprint(sequence, cfg)
    chunked = _recon_chunked(cfg, len(seq))
    if cfg.recon == "hdm":
        reconstruct = lambda frames=None: hdm_points(seq, cfg.hdm, frames=frames, progress=True)  # noqa: E731
    elif cfg.recon == "depthmaps":
        reconstruct = lambda frames=None: depthmap_points(seq, cfg.depthmaps, frames=frames, progress=True)  # noqa: E731
    else:
        reconstruct = lambda: noisy_gt_points(seq, cfg.noisy, progress=True)  # noqa: E731
    compute = (lambda: _recon_in_chunks(out, reconstruct, len(seq), cfg.window, fp)) if chunked else (lambda: reconstruct().to_arrays())
    recon, fresh = _stage(out, "recon", fp, "recon" in cfg.stages, redo["recon"], compute, file="points.npz")
    if recon is None:
        raise FileNotFoundError(f"{out / 'recon/points.npz'} missing: run the recon stage first")
    points = PointsSeq.from_arrays(recon, str(out / "recon/points.npz"))
    if len(points) != len(seq):
        raise ValueError(f"{out / 'recon/points.npz'} has {len(points)} frames, the sequence {len(seq)}")

    landmarks = None
    if cfg.human.uses_landmarks:
        from intertrack.human.landmarks import sequence_landmarks

        src = seq.root / "pose" / "mediapipe.npz"
        pose_fp = _fingerprint(str(Path(sequence).resolve()), file_id(src) if src.is_file() else "mediapipe-backwards")
        landmarks, pose_fresh = _stage(out, "pose", pose_fp, "pose" in cfg.stages or "human" in cfg.stages,
                                       redo["pose"], lambda: sequence_landmarks(seq), file="landmarks.npz")  # fmt: skip
        fresh = fresh or pose_fresh
        fp = _fingerprint(fp, pose_fp)
    weights = corrae_weights_id(cfg.human.corrae_weights) if cfg.human.method != "nicp" else None
    # the windows are part of a stage's settings only where they cut the sequence (older caches hold)
    win = (asd(cfg.window),) if cfg.window.applies(len(seq)) else ()
    fp = _fingerprint(fp, asd(cfg.human), weights, *win)
    human, fresh = _stage(out, "human", fp, "human" in cfg.stages, redo["human"] or fresh,
                          lambda: run_human_stage(cfg.human, points, seq=seq, landmarks=landmarks, window=cfg.window,
                                                  cache=out / "human" / "windows", key=fp))  # fmt: skip
    obj = joint = None
    scene = points  # the points the later stages see: rescaled with the body for a known height
    height, weight = None, 1.0
    target = person_height_and_weight(cfg, seq) if human is not None else None
    if target is not None and cfg.person_height is None and "param_shape" not in human:
        target = None  # the prior needs a body with a height (not --human.method latent's): the learned depth stays
    if target is not None:
        height, weight = target
        human, k = rescale_to_height(human, height, K=seq.meta.K, human_masks=lambda frames: seq.masks(frames)[1],
                                     weight=weight)  # fmt: skip
        scene = points.scaled(k)
        log.info("person height %.3f m (weight %.2f): scene scaled by %.4f about the camera (body / mask image size %.3f)",
                 height, weight, k, float(human["image_size_ratio"]))  # fmt: skip
    if human is not None:
        tn = topnet_weights_id(cfg.object.topnet_weights) if cfg.object.rotations == "topnet" else None
        tmpl = cfg.object.template
        # absent when unset (and the weight when 1): older caches hold
        known = () if height is None else (("person_height", height),) + ((("height_weight", weight),) if weight != 1.0 else ())
        fp = _fingerprint(fp, asd(cfg.object), tn, file_id(tmpl) if tmpl and Path(tmpl).is_file() else tmpl, *known)
        obj, fresh = _stage(out, "object", fp, "object" in cfg.stages, redo["object"] or fresh,
                            lambda: run_object_stage(cfg.object, seq, scene, human, window=cfg.window,
                                                     cache=out / "object" / "windows", key=fp))  # fmt: skip
    if obj is not None:
        from intertrack.joint.stage import run_joint_stage

        fp = _fingerprint(fp, asd(cfg.joint))
        joint, _ = _stage(out, "joint", fp, "joint" in cfg.stages, redo["joint"] or fresh,
                          lambda: run_joint_stage(cfg.joint, seq, scene, human, obj, human_cfg=cfg.human.opt,
                                                  object_cfg=cfg.object.opt, window=cfg.window,
                                                  cache=out / "joint" / "windows", key=fp))  # fmt: skip
    if human is None:
        return {}
    from intertrack.outputs import write_outputs

    # the input columns of metrics.json score the recon as it is (HDM per frame, without the height)
    return write_outputs(seq, out, points, human, obj, joint, overlay=cfg.overlay, recording=cfg.recording,
                         eval_samples=cfg.eval_samples, protocols=cfg.protocols)  # fmt: skip
