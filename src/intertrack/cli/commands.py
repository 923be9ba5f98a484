"""The ``intertrack`` subcommands (thin wrappers over the library; each saves its config)."""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from intertrack.cli.common import save_config, user_input
from intertrack.cli.hdm import recon, train_depthmaps, train_hdm
from intertrack.cli.prepare import prepare, train_masks
from intertrack.cli.topnet import train_topnet
from intertrack.human.corrae_train import CORRAE_LOOP, CorrAETrainConfig
from intertrack.human.optimize import HumanOptConfig
from intertrack.joint.optimize import JointOptConfig
from intertrack.models.training import LoopConfig
from intertrack.object.optimize import ObjectOptConfig
from intertrack.ops.windows import WindowConfig
from intertrack.pipeline import TrackConfig, with_source_defaults
from intertrack.recon.depthmaps import DepthMapsConfig
from intertrack.recon.hdm import HDMConfig
from intertrack.recon.noisy_gt import NoisyGTConfig

log = logging.getLogger("intertrack")

Protocol = Literal["normalized", "procrustes-frame", "procrustes-window", "metric"]


def explain_metrics(
    out: Path = Path("runs/explain-metrics"),
    num_frames: int = 16,
    noise_levels: tuple[float, ...] = (0.0, 0.005, 0.01, 0.02),
    seed: int = 0,
    body_model: Literal["anny", "smpl", "smplh"] = "anny",
) -> None:
    """What an F-score means under each protocol, on a built-in example:
    score noisy per-frame reconstructions of a synthetic human-box clip under every evaluation
    protocol, and write metrics.json / metrics.md.

    Args:
        out: output folder.
        num_frames: frames of the example clip.
        noise_levels: Gaussian point noise levels to score, in metres.
        seed: random seed (same seed, same numbers).
        body_model: body model of the example clip.
    """
    from intertrack.eval.sensitivity import metric_sensitivity

    save_config(out, "explain-metrics", out=out, num_frames=num_frames, noise_levels=noise_levels, seed=seed, body_model=body_model)
    res = metric_sensitivity(out, num_frames=num_frames, noise_levels=noise_levels, seed=seed, body_model=body_model)
    print(res["table"])
    print(f"wrote {out / 'metrics.json'} and {out / 'metrics.md'}")


def info() -> None:
    """Print versions, caches and which body models are available."""
    import torch

    from intertrack import __version__
    from intertrack.body.cache import anny_cache_dir, user_cache_dir
    from intertrack.body.smpl_model import BodyModelFileNotFound, find_model_file

    print(f"intertrack {__version__}, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"user cache: {user_cache_dir()}")
    cache = anny_cache_dir()
    built = sorted(cache.glob("**/build_compact_model_data_*.safetensors")) if cache.is_dir() else []
    print(f"anny: available; cache {cache} ({'built' if built else 'not built yet: run `intertrack setup-body`'})")
    for kind in ("smpl", "smplh"):
        try:
            print(f"{kind}: {find_model_file(kind)}")
        except BodyModelFileNotFound:
            print(f"{kind}: no model file (optional; see `intertrack setup-body --help`)")


def setup_body(prune: bool = False) -> None:
    """Build Anny's caches for both topologies (first use: about a minute) and the map between
    them. SMPL / SMPL-H need no set-up beyond their files: put SMPL_{NEUTRAL,MALE,FEMALE}.pkl and
    SMPLH_*.pkl in $INTERTRACK_BODY_MODELS or <user cache>/body_models.

    Args:
        prune: afterwards delete Anny's large intermediate cache files (about 800 MB), keeping the
            compact ones intertrack uses; a later build of another Anny configuration redoes them.
    """
    from intertrack.body import load_body_model
    from intertrack.body.cache import anny_cache_dir

    full = load_body_model("anny", topology="full")
    load_body_model("anny", topology="tracking")
    full.topology_map("tracking")
    cache = anny_cache_dir()
    if prune:
        freed = 0
        for p in list(cache.glob("**/load_data_*.safetensors")) + list(cache.glob("**/build_model_data_*.safetensors")):
            freed += p.stat().st_size
            p.unlink()
        print(f"pruned {freed / 1e6:.0f} MB of intermediate files")
    size = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())
    print(f"anny ready: {cache} ({size / 1e6:.0f} MB)")


def validate(sequences: tyro.conf.Positional[tuple[Path, ...]]) -> None:
    """Check intertrack sequence folders (frames, masks, sizes, intrinsics, GT) and report every
    problem.

    Args:
        sequences: sequence folders to check.
    """
    from intertrack.data import FormatError, read_sequence

    bad = 0
    for s in sequences:
        try:
            seq = read_sequence(s)
            print(f"ok  {s}: {len(seq)} frames, {seq.meta.width}x{seq.meta.height}, gt={'yes' if seq.has_gt else 'no'}")
        except FormatError as e:
            bad += 1
            print(f"BAD {e}")
    if bad:
        raise SystemExit(1)


def import_behave(
    sequence: tyro.conf.Positional[Path],
    out: Path,
    camera: int = 1,
    image_scale: float = 0.25,
    object_template: Path | None = None,
    body_model_path: Path | None = None,
    with_gt: bool = True,
) -> None:
    """Convert one camera of a BEHAVE sequence into an intertrack sequence folder.

    Args:
        sequence: BEHAVE sequence folder (<root>/sequences/<Date>_<Sub>_<obj>...).
        out: output sequence folder.
        camera: Kinect index (1 needs no calibration files; others need BEHAVE's calibs/).
        image_scale: resize factor (0.25 gives 512x384).
        object_template: the object mesh (default <root>/objects/<obj>/<obj>.obj).
        body_model_path: SMPL-H model file or folder (for GT meshes).
        with_gt: also convert GT meshes (needs SMPL-H files and the template).
    """
    from intertrack.data import BehaveSequence, export_sequence

    src = BehaveSequence(sequence, camera=camera, image_scale=image_scale, object_template=object_template,
                         body_model_path=body_model_path)  # fmt: skip
    save_config(out, "import-behave", sequence=sequence, out=out, camera=camera, image_scale=image_scale,
                object_template=object_template, body_model_path=body_model_path, with_gt=with_gt)  # fmt: skip
    export_sequence(src, out, with_gt=with_gt)
    print(f"wrote {out} ({len(src)} frames)")


def import_video(
    video: tyro.conf.Positional[Path],
    human_masks: Path,
    object_masks: Path,
    out: Path,
    K: Annotated[str | None, tyro.conf.arg(name="K")] = None,
    fov: float | None = None,
    fps: float | None = None,
    category: str = "unknown",
) -> None:
    """Convert a video (file or image folder) with per-frame human and object masks into an
    intertrack sequence folder.

    Args:
        video: video file (.mp4, ...) or folder of frames.
        human_masks: folder with one human mask per frame (sorted order matches frames).
        object_masks: folder with one object mask per frame.
        out: output sequence folder.
        K: intrinsics: a .json/.txt/.npy file with the 3x3 matrix, or "fx,fy,cx,cy" in pixels.
        fov: horizontal field of view in degrees, a guess used when K is unknown.
        fps: frame rate (default: the video's, or 30 for image folders).
        category: object category name.
    """
    from intertrack.data import VideoSequence, export_sequence

    src = VideoSequence(video, human_masks, object_masks, K=K, fov_x_deg=fov, fps=fps, category=category)
    save_config(out, "import-video", video=video, human_masks=human_masks, object_masks=object_masks, out=out, K=K,
                fov=fov, fps=fps, category=category)  # fmt: skip
    export_sequence(src, out, with_gt=False)
    print(f"wrote {out} ({len(src)} frames)")


def evaluate(
    result: tyro.conf.Positional[Path],
    sequence: tyro.conf.Positional[Path],
    protocol: Protocol | Literal["all"] = "normalized",
    out: Path | None = None,
    seed: int = 0,
) -> None:
    """Score a tracking result against a sequence's GT (human / object / combined F-scores and
    Chamfer; object rotation error).

    Args:
        result: a run folder or its result.npz (DESIGN.md: human_vertices (T,V,3), human_faces;
            object_points_canonical (N,3) or object_template_vertices + object_faces; R (T,3,3),
            t (T,3), scale (T,)).
        sequence: the intertrack sequence folder with gt/.
        protocol: normalized (official), procrustes-frame (CHORE), procrustes-window (VisTracker),
            metric, or all.
        out: where to write metrics.json (default: beside result.npz).
        seed: seed of the surface sampling.
    """
    from intertrack.data import FormatError, read_sequence
    from intertrack.data.files import write_json_atomic
    from intertrack.data.result import TrackResult
    from intertrack.eval import PROTOCOLS, Part
    from intertrack.eval.track import evaluate_track

    path = result / "result.npz" if result.is_dir() else result
    if not path.is_file():
        raise FormatError(f"{path}: missing result file")
    r = TrackResult.load(path)
    seq = read_sequence(sequence)
    if not seq.has_gt:
        raise FormatError(f"{sequence}: has no gt/human.npz and gt/object.npz to evaluate against")
    if not r.has_object:
        raise FormatError(f"{path}: a human-only result (no object arrays); track with the object stage to score it")
    r.check_frames(len(seq), str(path))
    protocols = PROTOCOLS if protocol == "all" else (protocol,)
    m = evaluate_track(seq, Part(r.human_vertices, r.human_faces), Part(r.object_points_cam(), r.object_faces),
                       rotations={"tracked": r.R}, protocols=protocols, seed=seed)  # fmt: skip
    dest = (out or path.parent) / "metrics.json"
    write_json_atomic(dest, m)
    for p in protocols:
        for part, v in m["tracked"][p].items():
            print(f"{p:17s} {part:9s} " + "  ".join(f"{k} {x:.4f}" for k, x in v.items()))
    rot = m["rotation"]["tracked"]
    print(f"object rotation: {rot['chamfer_cm']:.2f} cm (Chamfer), {rot['v2v_cm']:.2f} cm (v2v), {rot['degrees']:.1f} deg")
    print(f"wrote {dest}")


def synth(
    out: Path,
    sequences: int = 10,
    frames: int = 64,
    categories: str = "all",
    split: Literal["train", "val", "test"] = "train",
    seed: int = 0,
    workers: int | None = None,
    engine: Literal["local", "ray"] = "local",
    ray_address: str | None = None,
    width: int = 480,
    height: int = 360,
    fps: float = 15.0,
    views: int = 1,
    room: bool = True,
    occluder_share: float = 0.25,
    handheld_share: float = 0.0,
    textures: bool = True,
    light: Literal["hdri", "random"] = "hdri",
    sensor: bool = True,
    plain_background: bool = False,
    mocap: bool = True,
    optimisation_steps: int = 150,
    object_mesh: Path | None = None,
    object_category: str | None = None,
) -> None:
    """Generate ProciGen-Video sequences (rendered frames, masks, depth, full 3D GT). Resumable:
    finished sequences are skipped; writes <out>/index.json with splits and licences.

    Args:
        out: dataset folder (sequences in out/<split>/<name>).
        sequences: how many interactions (each written as --views sequences).
        frames: frames per sequence: a window of the interaction, which plays at real speed
            (a longer window than the motion holds its first and last poses).
        categories: comma-separated categories, or "all" (chair,table,monitor,stool,box,backpack,
            suitcase,trashbin,ball,toolbox).
        split: object-instance split to draw shapes from (no instance is in two splits).
        seed: random seed (same seed, same bytes).
        workers: interactions generated at once (default: 1 with --engine local, every CPU Ray has
            with --engine ray; 0: one per CPU).
        engine: local (this process with --workers 1, else that many processes) or ray (Ray tasks of
            one CPU each; needs `pip install 'intertrack[ray]'`).
        ray_address: a running Ray cluster (e.g. ray://head:10001 or auto; default: $RAY_ADDRESS,
            else a local Ray started and stopped by this command); only with --engine ray. The
            cluster's workers must reach --out (a shared file system).
        width: image width (BEHAVE's k1 intrinsics scaled to it).
        height: image height.
        fps: frame rate.
        views: cameras per interaction: the interaction is optimised once and rendered from each
            camera (spread around the person's front) as its own sequence, <name>_v0 ... <name>_v<K-1>.
        room: put each interaction in a furnished, textured room with floor shadows (--no-room: the
            older colour-noise backgrounds; faster).
        occluder_share: share of views with a piece of furniture between the camera and the person
            (hidden pixels leave the visible masks, not object_full_mask).
        handheld_share: share of views filmed handheld: the camera's aim and position wander and
            tremble a little every frame (poses in gt/camera.npz); needs --room, which is then
            rendered every frame (slower).
        textures: textured skin and clothing, and objects with their own textures (--no-textures: flat colours
            per body region, object textures baked into vertex colours).
        light: hdri (ambient colour and key lights from Blender's CC0 HDRI panoramas, shadow maps on
            30% of interactions) or random (the older white key light).
        sensor: camera effects on the colour images (exposure, white balance, noise, blur,
            vignetting, JPEG), drawn per view; masks and depth stay exact.
        plain_background: plain colour backgrounds instead of random textures (with --no-room).
        mocap: layer real motion capture (packaged CMU clips) onto the scripted neck, spine and,
            standing, legs (--no-mocap: scripted motion only).
        optimisation_steps: steps of the interaction optimisation per sequence (coarse body mesh).
        object_mesh: your own mesh (OBJ/PLY/GLB, Y up, +Z front, metres) used for every sequence.
        object_category: category of --object-mesh.
    """
    from intertrack.synth.generate import SynthConfig, generate_dataset, validate_config
    from intertrack.synth.objects.canonical import CATEGORIES

    cats = CATEGORIES if categories == "all" else tuple(c.strip() for c in categories.split(",") if c.strip())
    if object_mesh is not None:
        cats = (object_category,) if object_category else cats
    cfg = SynthConfig(out=out, sequences=sequences, frames=frames, categories=cats, split=split, width=width,
                      height=height, fps=fps, views=views, seed=seed, room=room, occluder_share=occluder_share,
                      handheld_share=handheld_share, textures=textures, light=light, sensor=sensor, plain_background=plain_background, mocap=mocap,
                      optimisation_steps=optimisation_steps, object_mesh=object_mesh, object_category=object_category)  # fmt: skip
    with user_input():
        validate_config(cfg)  # before anything is written
    _check_engine(engine, ray_address)
    n_workers = _workers(workers, engine)
    save_config(out, "synth", **dataclasses.asdict(cfg), workers=n_workers, engine=engine, ray_address=ray_address)
    index = generate_dataset(cfg, workers=n_workers, engine=engine, ray_address=ray_address)
    n = len(json.loads(index.read_text())["sequences"])
    print(f"{n} sequences in {out}; index {index}")


def synth_mocap(out: Path | None = None, folder: Path = Path("/usr/share/assimp/models/BVH"), fps: float = 15.0,
                steps: int = 300) -> None:
    """Retarget the BVH motion-capture clips (Debian's assimp-testmodels: CMU 01_01 and 01_03, and
    Boxing_Toes) to Anny by bone-direction matching and write them as one .npz, by default into the
    user cache (<user cache>/mocap/mocap_anny.npz; `intertrack info` prints the user cache). It does
    not change what `intertrack synth` uses: the packaged copy, intertrack/synth/motion/data/mocap_anny.npz
    inside the installed package (src/intertrack/synth/motion/data/ in a source checkout). To replace
    that one deliberately (a rebuild to commit), give its path as --out.

    Args:
        out: where to write (default: <user cache>/mocap/mocap_anny.npz).
        folder: folder of .bvh files.
        fps: frame rate to resample to (ProciGen-Video's: 15).
        steps: Adam steps of the retargeting per clip.
    """
    from intertrack.body import load_body_model
    from intertrack.body.cache import user_cache_dir
    from intertrack.synth.motion.mocap import (
        PACKAGED,
        find_bvh_files,
        read_bvh,
        retarget,
        save_library,
    )

    files = find_bvh_files(folder)  # a missing folder before the minute of loading the body model
    model = load_body_model("anny", topology="tracking")
    clips = []
    for f in files:
        r = retarget(model, read_bvh(f), fps=fps, steps=steps, progress=True)
        print(f"{f.name}: {len(r.body_pose)} frames at {fps:g} fps, mean bone-direction error {r.direction_error_deg:.2f} deg")
        clips.append(r)
    path = save_library(clips, out if out is not None else user_cache_dir() / "mocap" / "mocap_anny.npz")
    print(f"wrote {path}")
    if path.resolve() != PACKAGED.resolve():
        print(f"intertrack synth uses the packaged {PACKAGED}; to replace it, rerun with --out {PACKAGED}")


def synth_preview(sequence: tyro.conf.Positional[Path], out: Path | None = None, frames: int = 8) -> None:
    """Write a contact sheet (preview.png) and a GIF (preview.gif) of a sequence with its masks
    overlaid (human red, object green, full object outline blue).

    Args:
        sequence: a sequence folder.
        out: where to write (default: the sequence folder).
        frames: frames on the contact sheet.
    """
    from intertrack.synth.preview import preview_sequence

    png, gif = preview_sequence(sequence, out, num=frames)
    print(f"wrote {png} and {gif}")


def synth_summary(dataset: tyro.conf.Positional[Path]) -> None:
    """Summarise a generated dataset: sequences and distinct instances per category, mean object
    visibility, share of frames with contact, and GT checks (max penetration depth, max hand-object
    gap in contact frames); per sequence the motion's checks: the object's and the wrists' median
    and peak acceleration (cm/frame^2 at the sequence's frame rate, and m/s^2), the share of frames
    with the body over 1 cm inside the object, the deepest point, the contact share and the share
    of the hands' contact frames in which they touch the object, flagging the sequences outside the
    bounds (object median 2.25 m/s^2 and peak 10.1 m/s^2, i.e. 1 and 4.5 cm/frame^2 at 15 fps;
    wrists' peak 13.5 m/s^2 = 6 cm/frame^2; at most 5% of frames over 1 cm deep, none over 2 cm;
    hands on the object in 95% of their contact frames). Writes <dataset>/summary.json.

    Args:
        dataset: the folder given to `intertrack synth --out`.
    """
    from intertrack.synth.summary import summarize_dataset

    s = summarize_dataset(dataset)
    print("| category | sequences | instances | visibility | contact frames | max penetration (cm) | frames pen > 1 cm | max hand gap (cm) |")
    print("|---|---|---|---|---|---|---|---|")
    for cat, c in s["categories"].items():
        gap = f"{c['max_hand_gap_cm']:.1f}" if c["max_hand_gap_cm"] is not None else "-"
        print(f"| {cat} | {c['sequences']} | {c['instances']} | {c['mean_visibility']:.2f} | {c['contact_frame_share']:.2f} | "
              f"{c['max_penetration_cm']:.1f} | {c['frames_penetration_over_1cm_share']:.2f} | {gap} |")
    print()
    print("| sequence | object accel median / max (cm/frame^2) | (m/s^2) | wrists max (cm/frame^2) | (m/s^2) "
          "| frames pen > 1 cm | max pen (cm) | contact | hands held | flags |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in s["per_sequence"]:
        q = r["motion"]
        o, w = q["object_acceleration"], q["wrist_acceleration"]
        held = f"{q['hand_contact_held_share']:.2f}" if "hand_contact_held_share" in q else "-"
        print(f"| {r['path']} | {o['median_cm_per_frame2']:.2f} / {o['max_cm_per_frame2']:.2f} | "
              f"{o['median_m_s2']:.2f} / {o['max_m_s2']:.2f} | {w['max_cm_per_frame2']:.2f} | {w['max_m_s2']:.2f} | "
              f"{q['penetration_over_1cm_share']:.2f} | {q['max_penetration_cm']:.1f} | {q.get('contact_share', 0.0):.2f} | "
              f"{held} | {len(q['flags'])} |")  # fmt: skip
    if s["flagged"]:
        print(f"\n{len(s['flagged'])} of {s['sequences']} sequences outside the motion bounds:")
        for path, flags in s["flagged"].items():
            print(f"  {path}: " + "; ".join(flags))
    else:
        print(f"\nall {s['sequences']} sequences within the motion bounds")


def train_corrae(cfg: Annotated["CorrAETrainConfig", tyro.conf.arg(name="")],
                 loop: Annotated["LoopConfig", tyro.conf.arg(name="")] = CORRAE_LOOP) -> None:  # fmt: skip
    """Train CorrAE (points -> Anny tracking-mesh vertices) on random bodies in random orientations
    with HDM-like corruption (optionally mixed with ProciGen-Video GT bodies), with the shared
    training loop. Resumable: rerun the same command to continue from <out>/checkpoint.pt
    (--minutes stops early and saves). Data-parallel with
    `torchrun --nproc_per_node N --no-python intertrack train corrae ...`. Writes <out>/corrae.safetensors
    (fp16) and <out>/log.jsonl."""
    from intertrack.human.corrae_train import train_corrae as run

    path = run(cfg, loop)
    print(f"wrote {path}")


@dataclasses.dataclass
class TrackOptions:
    """The tracker's settings, shared by ``intertrack track`` and ``intertrack track-dataset``.

    The field defaults are the fast preset's; :meth:`from_preset` gives another preset's (the
    command line reads ``--preset`` first and parses the other options over those, so every option
    given wins over the preset)."""

    stages: str = "recon,pose,human,object,joint"
    """comma-separated stages to run: recon, pose (the body landmarks; also runs with human), human, object, joint."""
    recon: Literal["hdm", "depthmaps", "noisy-gt"] = "depthmaps"
    """per-frame reconstruction source: depthmaps (the default: front and back depth maps from the
    frames and masks, two network passes a frame), hdm (the paper's point diffusion from the frames and
    masks, the packaged HDM weights; ``--preset paper``) or noisy-gt (a benchmark source made from the GT)."""
    object_template: Path | None = None
    """template mode: a known object mesh (metres, the category's canonical frame: Y up, +Z front);
    only the object's per-frame transforms are optimised."""
    human_method: Literal["corrae", "nicp", "latent"] = "corrae"
    """corrae (ours), nicp (no learned correspondence) or latent (optimise CorrAE's latent codes), the
    paper's ablation."""
    heading: Literal["off", "mediapipe"] = "off"
    """the human stage's heading cue: mediapipe (MediaPipe's torso direction in each frame turns a body
    fitted facing the wrong way and holds it, --human.heading-weight; from the sequence's
    pose/mediapipe.npz or MediaPipe run on its frames) or off (the default: docs/tracking.md says why)."""
    landmarks: Literal["mediapipe", "off"] = "mediapipe"
    """the human stage's image evidence: mediapipe (the default: MediaPipe Pose's body landmarks of
    every frame, RUN/pose/, start each detected frame's body and hold it with a robust 2-D
    reprojection term; the per-frame cloud becomes a trimmed Chamfer term and sets the depth) or off
    (the points alone: the paper's human stage, as --preset paper)."""
    population: Literal["adult", "any"] = "adult"
    """the body shapes the person is fitted among: adult (the default: 18 to 65 years; a person seen
    only in part, behind a counter, otherwise comes out child-sized) or any (children too)."""
    rotations: Literal["topnet", "gt"] = "topnet"
    """initial object rotations: topnet, or gt (an upper bound; needs GT)."""
    visibility: Literal["points", "masks"] = "points"
    """object visibility ratio: rendered from the per-frame points (test time, the paper) or from GT
    masks (synthetic data)."""
    topnet_window: int = 64
    """TOPNet's test-time window (stride 1, overlapping predictions averaged)."""
    depthmaps: DepthMapsConfig = dataclasses.field(default_factory=DepthMapsConfig)
    """depth-map model settings (points per part, depth source, amodal pixels, weights)."""
    hdm: HDMConfig = dataclasses.field(default_factory=HDMConfig)
    """HDM settings (DDIM steps, stage 2, point counts, depth source, weights, seed)."""
    noisy: NoisyGTConfig = dataclasses.field(default_factory=NoisyGTConfig)
    """noisy-gt corruption (defaults documented in intertrack.recon.noisy_gt)."""
    human: HumanOptConfig = dataclasses.field(default_factory=HumanOptConfig)
    """temporal human optimisation (paper weights by default)."""
    object: ObjectOptConfig = dataclasses.field(default_factory=ObjectOptConfig)
    """object shape + pose optimisation (paper weights by default)."""
    joint: JointOptConfig = dataclasses.field(default_factory=JointOptConfig)
    """contact-aware joint refinement."""
    window: WindowConfig = dataclasses.field(default_factory=WindowConfig)
    """long sequences (docs/tracking.md, "Long videos"): the stages run in overlapping windows of
    --window.size frames (0: never cut), each kept as it finishes, so memory stays bounded and a
    stopped run continues where it stopped; a sequence no longer than one window is unchanged."""
    corrae_weights: Path | None = None
    """CorrAE weights file (default: the packaged corrae_anny)."""
    topnet_weights: Path | None = None
    """TOPNet weights file (default: the packaged topnet_nohuman with --recon hdm, topnet with
    --recon noisy-gt; intertrack.pipeline.DEFAULT_TOPNET says why)."""
    overlay: bool = True
    """write overlay.mp4 and overlay.png."""
    recording: bool = True
    """write result.rrd."""
    redo: bool = False
    """recompute the listed stages even when cached."""
    protocols: str = "normalized"
    """evaluation protocols of metrics.json when the sequence has GT: comma-separated names
    (normalized, procrustes-frame, procrustes-window, metric) or all; each costs a scoring pass
    (`intertrack eval RUN SEQ --protocol all` scores a finished run under all four later)."""
    person_height: float | Literal["gt"] | None = None
    """the person's standing height in metres, if you know it (gt: the GT body's, for benchmarks):
    the scene is scaled about the camera to the depth at which a person this tall, in the tracked
    pose, is as large as the person mask (projections unchanged), in place of the learned depth and
    its population height prior (docs/tracking.md, "A known height"); reruns the object and joint
    stages only."""
    height_prior_weight: float | None = None
    """with no --person-height and a learned depth: how far the scene moves from the learned depth
    towards the depth of a person of the adult population's mean height (about 1.70 m), k ** weight;
    0 keeps the learned depth, 1 takes the population's height as known. Default: 0 on the depth
    maps' points (their learned depth scored higher alone on val), 0.5 on HDM's."""

    @classmethod
    def from_preset(cls, name: str) -> TrackOptions:
        """The options of ``--preset NAME`` with no other option given: the preset's values in place
        of the defaults (:func:`intertrack.configs.apply_preset`). Change options afterwards with
        ``dataclasses.replace``; ``from_preset("fast")`` is ``TrackOptions()``."""
        from intertrack.configs import apply_preset

        cfg = apply_preset(cls()._track_config(), name)
        opts = cls._from_track_config(cfg)
        if opts._track_config() != cfg:
            raise ValueError(f"preset {name!r} sets a setting that no option of intertrack track holds")
        return opts

    @classmethod
    def _from_track_config(cls, cfg: TrackConfig) -> TrackOptions:
        """The options holding ``cfg``'s settings (the inverse of :meth:`_track_config` on what they hold)."""
        from intertrack.eval.protocols import PROTOCOLS

        return cls(stages=",".join(cfg.stages), recon=cfg.recon, object_template=cfg.object.template,
                   human_method=cfg.human.method, heading=cfg.human.heading, landmarks=cfg.human.landmarks,
                   population=cfg.human.population, rotations=cfg.object.rotations, visibility=cfg.object.visibility,
                   topnet_window=cfg.object.topnet_window, hdm=cfg.hdm, depthmaps=cfg.depthmaps, noisy=cfg.noisy,
                   human=cfg.human.opt,
                   object=cfg.object.opt, joint=cfg.joint, corrae_weights=cfg.human.corrae_weights,
                   topnet_weights=cfg.object.topnet_weights, overlay=cfg.overlay, recording=cfg.recording,
                   redo=cfg.redo, person_height=cfg.person_height, height_prior_weight=cfg.height_prior_weight,
                   window=cfg.window,
                   protocols="all" if set(cfg.protocols) == set(PROTOCOLS) else ",".join(cfg.protocols))  # fmt: skip

    def config(self) -> TrackConfig:
        """The TrackConfig these options describe, with the settings whose default depends on the
        recon source filled in (:func:`intertrack.pipeline.with_source_defaults`). Unknown stages are
        a :class:`~intertrack.errors.UserError`."""
        from intertrack.errors import UserError
        from intertrack.pipeline import STAGES

        cfg = self._track_config()
        bad = [s for s in cfg.stages if s not in STAGES]
        if bad:
            raise UserError(f"--stages: unknown stage(s) {', '.join(bad)}; available: {', '.join(STAGES)}")
        return with_source_defaults(cfg)

    def _track_config(self) -> TrackConfig:
        from intertrack.human.stage import HumanStageConfig
        from intertrack.object.stage import ObjectStageConfig

        return TrackConfig(stages=tuple(x.strip() for x in self.stages.split(",") if x.strip()), recon=self.recon,
                          hdm=self.hdm, depthmaps=self.depthmaps, noisy=self.noisy,
                          human=HumanStageConfig(method=self.human_method, opt=self.human,
                                                 corrae_weights=self.corrae_weights, heading=self.heading,
                                                 landmarks=self.landmarks, population=self.population),
                          object=ObjectStageConfig(opt=self.object, rotations=self.rotations,
                                                   topnet_weights=self.topnet_weights, topnet_window=self.topnet_window,
                                                   visibility=self.visibility, template=self.object_template),
                          joint=self.joint, overlay=self.overlay, recording=self.recording, redo=self.redo,
                          person_height=self.person_height, height_prior_weight=self.height_prior_weight,
                          protocols=self._protocols(), window=self.window)  # fmt: skip

    def _protocols(self) -> tuple[str, ...]:
        from intertrack.errors import UserError
        from intertrack.eval.protocols import PROTOCOLS

        names = PROTOCOLS if self.protocols.strip() == "all" else tuple(p.strip() for p in self.protocols.split(",") if p.strip())
        bad = [p for p in names if p not in PROTOCOLS]
        if bad or not names:
            raise UserError(f"--protocols: unknown protocol(s) {', '.join(bad) or '(none)'}; choose from {', '.join(PROTOCOLS)} or all")
        return names


PRESET_COMMANDS = ("track", "track-dataset")
"""The subcommands with ``--preset`` (their tracker options: :class:`TrackOptions`)."""

Preset = Literal["fast", "paper"]


def preset_named(args: list[str]) -> str | None:
    """The value of the last ``--preset NAME`` / ``--preset=NAME`` in ``args`` (the one argparse
    keeps), or None."""
    name = None
    for i, a in enumerate(args):
        if a == "--":
            break
        if a == "--preset" and i + 1 < len(args):
            name = args[i + 1]
        elif a.startswith("--preset="):
            name = a.split("=", 1)[1]
    return name


def with_preset_defaults(commands: dict, args: list[str]) -> dict:
    """``commands`` for parsing ``args`` (the subcommand first): for ``track`` and ``track-dataset``
    with ``--preset NAME``, the command with the preset's options as the defaults of its
    :class:`TrackOptions`, so that the preset applies first and every option given wins over it,
    even one set to the fast preset's value (``--preset paper --object.steps 300`` keeps 300). An
    unknown preset is left to the parser to reject."""
    from intertrack.configs import PRESETS

    if not args or args[0] not in PRESET_COMMANDS:
        return commands
    name = preset_named(args[1:])
    if name is None or name == "fast" or name not in PRESETS:
        return commands
    fn = functools.partial(commands[args[0]], opts=TrackOptions.from_preset(name))
    fn.__doc__ = commands[args[0]].__doc__  # the command's help, not partial's
    return {**commands, args[0]: fn}


def track(
    sequence: tyro.conf.Positional[Path],
    out: Path,
    opts: Annotated[TrackOptions, tyro.conf.arg(name="")],
    preset: Preset = "fast",
) -> None:
    """Track the human and the object of a sequence into a run folder: per-frame points (recon),
    the body (human), the object's shape and poses (object), contact-aware refinement (joint).
    Stages are cached in <out>/<stage>/ and skipped when their settings and input are unchanged.

    Args:
        sequence: an intertrack-seq/1 folder (`intertrack synth`, `import-behave`, `import-video`).
        out: run folder: config.yaml, recon/ human/ object/ joint/, result.npz, metrics.json (with
            GT), overlay.mp4 + overlay.png, result.rrd (open with `rerun result.rrd`).
        opts: the tracker's settings.
        preset: fast (default: after the per-frame points, ~1.5 min for 64 frames on noisy-gt's
            points and ~4 min on HDM's, one core) or paper (the paper's step counts, point counts
            and learning rates: hours). It applies first: every option you give wins over it.
    """
    from intertrack.pipeline import run_track

    cfg = opts.config()
    save_config(out, "track", sequence=sequence, preset=preset, **dataclasses.asdict(cfg))
    metrics = run_track(sequence, out, cfg)
    print(f"wrote {out / 'result.npz'}")
    print_track_metrics(metrics)


def track_dataset(
    dataset: tyro.conf.Positional[Path],
    out: Path,
    opts: Annotated[TrackOptions, tyro.conf.arg(name="")],
    preset: Preset = "fast",
    split: str = "test",
    sequences: int | None = None,
    engine: Literal["local", "ray"] = "local",
    ray_address: str | None = None,
    workers: int | None = None,
) -> None:
    """Track every sequence of a dataset, one task per sequence (in this process, local processes or
    Ray tasks), into <out>/<sequence>/ (each as `intertrack track` would, with the same settings), and
    write <out>/summary.{json,md,csv}: per-sequence F@1cm (normalized protocol) of the track and of its
    input points for the human, the object and both, the object rotation error and seconds, with
    per-category and overall means. Resumable: a sequence already tracked with these settings is not
    run again. A failing sequence is recorded in the summary and the others go on; the exit code is
    then 1.

    Args:
        dataset: a dataset folder (`intertrack synth --out`; sequences in <dataset>/<split>/), or a
            folder of sequence folders.
        out: runs folder: one run folder per sequence, config.yaml and the summary.
        opts: the tracker's settings (as for `intertrack track`).
        preset: fast or paper, as for `intertrack track` (every option you give wins over it).
        split: which split folder of the dataset to track.
        sequences: track only the first N sequences (sorted by name).
        engine: local (this process with --workers 1, else that many processes) or ray (Ray tasks of
            one CPU each; needs `pip install 'intertrack[ray]'`).
        ray_address: a running Ray cluster (e.g. ray://head:10001 or auto; default: $RAY_ADDRESS,
            else a local Ray started and stopped by this command); only with --engine ray.
        workers: sequences tracked at once (default: 1 with --engine local, every CPU Ray has with
            --engine ray; 0: one per CPU).
    """
    from intertrack.dataset_track import track_dataset as run
    from intertrack.errors import UserError

    if sequences is not None and sequences < 1:
        raise UserError(f"--sequences must be at least 1, got {sequences}")
    _check_engine(engine, ray_address)
    cfg, workers = opts.config(), _workers(workers, engine)
    save_config(out, "track-dataset", dataset=dataset, split=split, sequences=sequences, engine=engine,
                ray_address=ray_address, workers=workers, preset=preset, **dataclasses.asdict(cfg))  # fmt: skip
    summary = run(dataset, out, cfg, split=split, sequences=sequences, engine=engine, workers=workers,
                  address=ray_address)  # fmt: skip
    print((out / "summary.md").read_text(), end="")
    print(f"wrote {out / 'summary.json'}, summary.md and summary.csv")
    if summary["failed"]:
        print(f"intertrack: error: {len(summary['failed'])} of {len(summary['rows'])} sequences failed "
              f"(see {out / 'summary.md'}): " + ", ".join(f["sequence"] for f in summary["failed"]), file=sys.stderr)  # fmt: skip
        raise SystemExit(1)


def _check_engine(engine: str, ray_address: str | None) -> None:
    """A one-line CLI error for an unusable engine (Ray not installed, an address without Ray)."""
    from intertrack.engine import check_engine
    from intertrack.errors import UserError

    if ray_address and engine != "ray":
        raise UserError("--ray-address needs --engine ray")
    try:
        check_engine(engine)
    except ImportError as e:
        raise UserError(str(e)) from e


def _workers(workers: int | None, engine: str) -> int:
    """--workers' default: 1 in this process for local, every CPU Ray has (0) for ray."""
    return workers if workers is not None else (1 if engine == "local" else 0)


def print_track_metrics(metrics: dict) -> None:
    """The metric table of a run (normalized protocol, F@1cm and Chamfer; rotation errors; seconds)."""
    if "stage_seconds" in metrics:
        print("seconds per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in metrics["stage_seconds"].items()))
    if "tracked" not in metrics and "input_points" not in metrics:
        return
    print("| normalized | human F@1cm | object F@1cm | combined F@1cm | human CD | object CD |")
    print("|---|---|---|---|---|---|")
    for name in ("input_points", "tracked"):
        if name not in metrics:
            continue
        m = metrics[name]["normalized"]
        print(f"| {name} | {m['human']['fscore@0.01']:.3f} | {m['object']['fscore@0.01']:.3f} | "
              f"{m['combined']['fscore@0.01']:.3f} | {m['human']['chamfer'] * 100:.2f} | {m['object']['chamfer'] * 100:.2f} |")
    for name, r in metrics.get("rotation", {}).items():
        print(f"object rotation ({name}): {r['chamfer_cm']:.2f} cm (Chamfer), {r['v2v_cm']:.2f} cm (v2v), {r['degrees']:.1f} deg")
    if "contacts" in metrics and metrics["contacts"].get("pairs"):
        c = metrics["contacts"]
        print(f"contacts: {c['pairs']} pairs in {c['frames_with_contact']} frames, mean distance "
              f"{c['contact_distance_cm_before']:.2f} -> {c['contact_distance_cm_after']:.2f} cm")


COMMANDS = {
    "explain-metrics": explain_metrics,
    "info": info,
    "setup-body": setup_body,
    "validate": validate,
    "import-behave": import_behave,
    "import-video": import_video,
    "eval": evaluate,
    "synth": synth,
    "synth-mocap": synth_mocap,
    "synth-preview": synth_preview,
    "synth-summary": synth_summary,
    "train-corrae": train_corrae,
    "track": track,
    "track-dataset": track_dataset,
    "recon": recon,
    "train-hdm": train_hdm,
    "train-depthmaps": train_depthmaps,
    "train-topnet": train_topnet,
    "train-masks": train_masks,
    "prepare": prepare,
}
