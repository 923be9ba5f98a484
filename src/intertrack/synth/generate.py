"""ProciGen-Video sequence generation: object + interaction script + optimisation + cameras +
rendering -> ``intertrack-seq/1`` folders with full 3D ground truth.

Each interaction is optimised once and rendered from ``views`` cameras, each written as its own
sequence (``<index>_<category>_<family>``, with ``_v0`` ... ``_v<views-1>`` when there are several).
Every sequence is a pure function of (seed, index, view, configuration): the same seed gives the
same bytes, and camera 0 of an interaction is the same for any number of views. Finished sequences
(with ``sequence.json``) are skipped on a re-run (an interaction whose views are all finished is not
optimised again); an unfinished folder is removed and redone. ``index.json`` lists every finished
sequence with its split and licence, and every room asset's licence.

Scene (``--room``, the default): each interaction stands in a room (:mod:`intertrack.synth.room`)
shared by its views, lit by one world-fixed light rig (:func:`light_rig`); on ``occluder_share`` of
the views one more piece of furniture stands between that camera and the person. The room is
rendered once per view and every frame is composited onto it (:mod:`intertrack.synth.render`). Each
view also writes ``room/occluder_depth.png`` (uint16 mm, 0 = none): the depth of the furniture,
which hides what lies behind it (the visible masks leave those pixels; ``object_full_mask`` does
not). ``--no-room``: the older colour-noise backgrounds.

Cameras stand still, except on ``handheld_share`` of the views (:func:`~intertrack.synth.camera.handheld_path`):
those move every frame, so their room is rendered every frame and their furniture depth is written
per frame (``room/occluder_depth_<frame>.png``). Every sequence has ``gt/camera.npz``:
``R_cam_from_world`` (T, 3, 3) and ``camera_centre_world`` (T, 3), the camera of each frame in the
interaction's world (Y up); ``sequence.json`` keeps frame 0's and names the ``camera_motion``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from intertrack.data.files import write_json_atomic, write_png_atomic
from intertrack.data.sequence import SequenceMeta, SequenceWriter
from intertrack.ops.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from intertrack.structures.sequence import ObjectGT
from intertrack.synth.objects.canonical import CATEGORIES

if TYPE_CHECKING:
    from intertrack.synth.appearance import BodyAppearance
    from intertrack.synth.motion.script import InteractionScript
    from intertrack.synth.motion.solve import SolvedMotion
    from intertrack.synth.objects.canonical import ObjectInstance
    from intertrack.synth.render import RoomView
    from intertrack.synth.room import Room
    from intertrack.synth.shading import LightRig

__all__ = ["SynthConfig", "draw_interaction", "generate_dataset", "generate_interaction", "interaction_motion", "interaction_sdf", "light_rig", "sequence_name", "validate_config"]

log = logging.getLogger(__name__)


@dataclass
class SynthConfig:
    """ProciGen-Video generation settings."""

    out: Path
    """output folder (sequences go to out/<split>/<name>)."""
    sequences: int = 10
    """number of interactions (each written as ``views`` sequences)."""
    frames: int = 64
    """frames per sequence (the paper: 64): a window of the interaction, which plays at real speed."""
    fps: float = 15.0
    """frame rate (the paper: 15)."""
    views: int = 1
    """cameras per interaction: the interaction is optimised once and each camera's rendering is its own
    sequence (named ..._v0, ..._v1, ... when more than one)."""
    categories: tuple[str, ...] = CATEGORIES
    """object categories, cycled over the sequences."""
    split: str = "train"
    """object-instance split to draw shapes from: train, val or test."""
    width: int = 480
    """image width; the intrinsics are BEHAVE's k1 camera scaled to it."""
    height: int = 360
    """image height."""
    seed: int = 0
    """random seed: the same seed gives the same bytes."""
    room: bool = True
    """put the interaction in a furnished, textured room with floor shadows (False: the older colour-noise
    backgrounds, faster)."""
    occluder_share: float = 0.25
    """share of views with a piece of furniture between the camera and the person (with --room)."""
    handheld_share: float = 0.0
    """share of views filmed handheld: the camera's aim and position wander and tremble a little every
    frame (a person holding a phone); needs --room, which is then rendered every frame (slower)."""
    textures: bool = True
    """textured skin and clothing (MakeHuman UVs; fabrics from the furniture catalogs and procedural
    patterns), and objects drawn with their own textures (catalog and user meshes with textured
    materials); False: flat colours per body region, object textures baked into vertex colours."""
    light: Literal["hdri", "random"] = "hdri"
    """hdri: ambient colour and key lights from one of Blender's CC0 HDRI panoramas (shadow maps on a
    share); random: the older white key light from above the first camera."""
    sensor: bool = True
    """a camera model on the rendered colour (exposure, white balance, shot and read noise, blur,
    vignetting, JPEG) drawn per view; the masks and depth stay exact."""
    plain_background: bool = False
    """plain colour backgrounds instead of random textures (without --room)."""
    optimisation_steps: int = 150
    """steps of the interaction optimisation on the coarse (tracking) body mesh."""
    procedural_per_category: int = 24
    """procedural shapes per category, besides the real meshes."""
    mocap: bool = True
    """layer real motion capture (the packaged CMU clips) onto the scripted neck, spine and, standing, legs."""
    object_mesh: Path | None = None
    """a user mesh (OBJ/PLY/GLB) to use for every sequence (needs object_category)."""
    object_category: str | None = None
    """category of object_mesh."""


_LEGS = ["left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"]
MOCAP_JOINTS = {"carry": ["neck", "spine"], "hold": ["neck", "spine", *_LEGS], "sit": ["neck", "spine"],
                "push": ["neck"]}  # fmt: skip
"""The joints each family leaves to motion capture (the others are the interaction's)."""
SOLVE_CONTEXT = 4
"""Frames of the motion optimised before and after each window and then dropped, so that the
window's first and last frames have neighbours (the acceleration term; mid-motion windows)."""
MOCAP_SMOOTH_S = 0.15
"""Seconds (a Gaussian's standard deviation) over which the mocap layer is low-passed: the packaged
clips' per-frame retargeting and capture tremor would jerk the wrists by several cm/frame^2."""
GENERATOR_VERSION = 4
"""The motion generator's version, written to every ``sequence.json`` (``generator``) and to
``index.json``: 4 carries at a person's pace with a load (the carry's whole motion over 6 s, not
5) and holds each wrist and object corner under a peak acceleration in the interaction
optimisation (:data:`~intertrack.synth.motion.solve.PEAK_ACCELERATION`); 3 pushes the body's skin
out of the object where it still sinks in after the optimisation
(:func:`~intertrack.synth.motion.solve.project_out`); 2 made the motion smooth (spline
trajectories in the interaction optimisation, minimum-jerk scripts, a low-passed mocap layer, smooth
releases); 1 (or none) is the one before."""
MOCAP_GAIN = 0.5
"""Share of the mocap's deviation from its mean pose that is layered on: the packaged 64-frame calm
windows are boxing footwork (a full share turns each of Anny's five spine bones by up to 13 deg)."""


def sequence_name(index: int, category: str, family: str, view: int | None = None) -> str:
    """``<index>_<category>_<family>``, with ``_v<view>`` for one of several views."""
    return f"{index:05d}_{category}_{family}" + ("" if view is None else f"_v{view}")


def validate_config(cfg: SynthConfig) -> None:
    """Raise ``ValueError`` naming the option for settings that cannot make a dataset."""
    for name in ("sequences", "frames", "views", "width", "height"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name} must be at least 1, got {getattr(cfg, name)}")
    if not cfg.fps > 0:
        raise ValueError(f"--fps must be positive, got {cfg.fps}")
    if cfg.light not in ("hdri", "random"):
        raise ValueError(f"--light must be hdri or random, got {cfg.light!r}")
    for name in ("occluder_share", "handheld_share"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be between 0 and 1, got {getattr(cfg, name)}")
    if cfg.handheld_share > 0 and not cfg.room:
        raise ValueError("--handheld-share needs --room: a colour-noise background cannot move with the camera")
    for c in cfg.categories:
        if c not in CATEGORIES and c != cfg.object_category:
            raise ValueError(f"unknown category {c!r}; choose from {', '.join(CATEGORIES)}")


class _Context:
    """What a worker loads once: body models, object library, renderer (``render``: False leaves out
    the renderer and the furniture, for the motion alone: :func:`interaction_motion`)."""

    def __init__(self, cfg: SynthConfig, render: bool = True):
        from intertrack.body import load_body_model
        from intertrack.synth.camera import behave_like_camera
        from intertrack.synth.objects.library import ObjectLibrary, load_user_mesh
        self.tracking = load_body_model("anny", topology="tracking")
        self.full = load_body_model("anny", topology="full")
        for body in (self.tracking, self.full):  # the generator's bytes stay those of its version
            body.share_rest_model = False
        self.library = ObjectLibrary(procedural_per_category=cfg.procedural_per_category)
        if cfg.object_mesh is not None:
            if not cfg.object_category:
                raise ValueError("--object-mesh needs --object-category")
            self.library.add_user_mesh(load_user_mesh(cfg.object_mesh, cfg.object_category))
        self.mocap = []
        if cfg.mocap:
            from intertrack.synth.motion.mocap import load_mocap_library

            self.mocap = load_mocap_library(self.tracking, fps=cfg.fps)  # real speed at any frame rate
        self.camera = behave_like_camera(cfg.width, cfg.height)
        self.renderer = None
        if render:
            from intertrack.synth.render import Renderer

            self.renderer = Renderer(self.camera)
        self.furniture = None
        if cfg.room and render:
            from intertrack.synth.room import FurnitureLibrary

            self.furniture = FurnitureLibrary()


def light_rig(rng: np.random.Generator, kind: str, R_cam_from_world: np.ndarray) -> LightRig:
    """The light of one interaction, fixed in the world (``kind``: :attr:`SynthConfig.light`; the
    random light is placed relative to the first camera ``R_cam_from_world``): the one place that picks it."""
    from intertrack.synth.light import hdri_light_rig, random_light_rig

    if kind == "hdri":
        return hdri_light_rig(rng)
    if kind == "random":
        return random_light_rig(rng, R_cam_from_world)
    raise ValueError(f"--light must be hdri or random, got {kind!r}")


def _to_camera(R_cw: np.ndarray, eye: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """World points ``pts`` (T, ..., 3) in the camera of each frame (``R_cw`` (T, 3, 3), ``eye`` (T, 3))."""
    d = pts - eye.reshape(len(eye), *([1] * (pts.ndim - 2)), 3)
    return np.einsum("tij,t...j->t...i", R_cw, d)


@dataclass
class _Interaction:
    """An optimised interaction in the world frame (Y up), with its contacts: what every view shares."""

    index: int
    name: str  # the sequence name without a view suffix
    category: str
    instance_id: str
    obj: ObjectInstance
    family: str
    script: InteractionScript
    sol: SolvedMotion
    v_world: np.ndarray  # (T, V, 3) full body mesh
    j_world: np.ndarray  # (T, J, 3)
    mocap: dict
    human_contact: np.ndarray  # (T, V) bool
    object_contact: np.ndarray  # (T, N) bool
    parts: dict  # body_part_vertices of the full mesh


def draw_interaction(index: int, cfg: SynthConfig, ctx: _Context) -> tuple[str, str, str, np.random.Generator, torch.Generator]:
    """Interaction ``index``'s category, object instance and family, and the generators the rest of it
    draws from (numpy, then torch), as :func:`generate_interaction` draws them: the one place that does."""
    from intertrack.synth.motion.script import FAMILIES

    rng = np.random.default_rng([cfg.seed, index])
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    if cfg.object_mesh is not None:
        category = cfg.object_category
        ids = [i for i in ctx.library.instance_ids(category) if i.startswith("user-")]
    else:
        category = cfg.categories[index % len(cfg.categories)]
        ids = ctx.library.instance_ids(category, cfg.split)
    instance_id = ids[int(rng.integers(len(ids)))]
    family = str(rng.choice(FAMILIES.get(category, ("carry",))))
    return category, instance_id, family, rng, gen


def generate_interaction(index: int, cfg: SynthConfig, ctx: _Context) -> list[Path]:
    """Generate interaction ``index`` of the dataset described by ``cfg``: one optimisation, rendered
    from ``cfg.views`` cameras; returns the view sequences' folders. Finished views are kept."""
    from intertrack.synth.appearance import body_appearance, object_roughness
    from intertrack.synth.camera import handheld_path, random_extrinsics, spread_extrinsics
    from intertrack.synth.render import random_background
    from intertrack.synth.room import build_room, place_occluder

    category, instance_id, family, rng, gen = draw_interaction(index, cfg, ctx)
    name = sequence_name(index, category, family)
    suffixes = [None] if cfg.views == 1 else list(range(cfg.views))  # one view keeps the plain name
    roots = [cfg.out / cfg.split / sequence_name(index, category, family, v) for v in suffixes]
    todo = [k for k, root in enumerate(roots) if not (root / "sequence.json").is_file()]
    if not todo:
        return roots
    for k in todo:
        if roots[k].exists():
            shutil.rmtree(roots[k])  # an unfinished sequence from an interrupted run
    it = _solve(index, name, category, instance_id, family, cfg, ctx, rng, gen)
    # camera 0 and the appearance from the interaction's generator (as for a single view); the other
    # cameras and their backgrounds from generators of their own; the light and the room are fixed in
    # the world (the room from a generator of its own), an occluder belongs to one view
    centre = np.array([it.v_world[:, :, 0].mean(), 0.0, it.v_world[:, :, 2].mean()])
    facing = float(np.mean(it.script.yaw))
    o_world = np.einsum("nj,tij->tni", np.asarray(it.obj.mesh.vertices, dtype=np.float64), it.sol.R_obj) + it.sol.t_obj[:, None]
    points = np.concatenate([it.v_world[:, ::7].reshape(-1, 3), o_world.reshape(-1, 3)])  # the interaction, all frames
    R0, eye0 = random_extrinsics(rng, centre, facing, points=points, camera=ctx.camera)
    body = body_appearance(ctx.full, rng, textured=cfg.textures)
    obj_rough = object_roughness(rng)
    rig = light_rig(rng, cfg.light, R0)
    background0 = None if cfg.room else random_background(rng, cfg.height, cfg.width, plain=cfg.plain_background)
    room = None
    if cfg.room:
        room = build_room(np.random.default_rng([cfg.seed, index, 0, 1]), ctx.furniture, points, centre, facing,
                          category=it.category)
    for k in todo:
        if k == 0:
            R_cw, eye, background = R0, eye0, background0
        else:
            vrng = np.random.default_rng([cfg.seed, index, k])
            R_cw, eye = spread_extrinsics(vrng, centre, facing, eye0, k, cfg.views, points=points, camera=ctx.camera)
            background = None if cfg.room else random_background(vrng, cfg.height, cfg.width, plain=cfg.plain_background)
        view_room = room
        if room is not None:
            orng = np.random.default_rng([cfg.seed, index, k, 2])
            if orng.random() < cfg.occluder_share:
                view_room = place_occluder(room, orng, ctx.furniture, eye, points, o_world.reshape(-1, 3),
                                           category=it.category)
        path, handheld = (np.broadcast_to(R_cw, (cfg.frames, 3, 3)), np.broadcast_to(eye, (cfg.frames, 3))), None
        hrng = np.random.default_rng([cfg.seed, index, k, 4])
        if hrng.random() < cfg.handheld_share:
            *path, handheld = handheld_path(hrng, R_cw, eye, cfg.frames, cfg.fps, points=points, camera=ctx.camera)
        _write_view(roots[k], it, k, cfg, ctx, *path, handheld=handheld, background=background, body=body,
                    obj_rough=obj_rough, room=view_room, rig=rig)  # fmt: skip
    return roots


def interaction_motion(index: int, cfg: SynthConfig, ctx: _Context | None = None) -> _Interaction:
    """Interaction ``index``'s ground-truth motion in the world frame (Y up) as
    :func:`generate_interaction` makes it (the same draws, the same bytes), without cameras or
    rendering: the script, the optimised body (``v_world``, ``j_world``: the full mesh) and object
    (``sol.R_obj``, ``sol.t_obj``), the contacts. ``ctx``: a context loaded once for many calls
    (``_Context(cfg, render=False)``; made here if not given)."""
    validate_config(cfg)
    ctx = ctx or _Context(cfg, render=False)
    category, instance_id, family, rng, gen = draw_interaction(index, cfg, ctx)
    return _solve(index, sequence_name(index, category, family), category, instance_id, family, cfg, ctx, rng, gen)


def interaction_sdf(mesh, index: int):
    """The object's signed distance of interaction ``index`` (40,000 surface samples, seeded by the
    index), as the interaction optimisation and the contacts use it."""
    from intertrack.synth.motion.sdf import ObjectSDF

    return ObjectSDF(mesh, num_samples=40_000, seed=index)


def _solve(index: int, name: str, category: str, instance_id: str, family: str, cfg: SynthConfig, ctx: _Context,
           rng: np.random.Generator, gen: torch.Generator) -> _Interaction:  # fmt: skip
    """Script, mocap layer, body shape, the interaction optimisation, the release of what still sinks
    into the held object (:func:`~intertrack.synth.motion.solve.release_penetration`), the contacts."""
    from intertrack.synth.motion.mocap import mocap_layer
    from intertrack.synth.motion.script import make_script
    from intertrack.synth.motion.sdf import ObjectSDF
    from intertrack.synth.motion.solve import (
        body_part_vertices,
        project_out,
        release_penetration,
        solve_interaction,
    )

    obj = ctx.library.get(instance_id)
    T, c = cfg.frames, SOLVE_CONTEXT
    padded = make_script(family, obj, T, rng, fps=cfg.fps, context=c)
    layer, mocap = (mocap_layer(ctx.tracking, ctx.mocap, T + 2 * c, rng, MOCAP_JOINTS[family], gain=MOCAP_GAIN,
                                smooth_s=MOCAP_SMOOTH_S) if ctx.mocap else (None, {}))  # fmt: skip
    shape = ctx.tracking.random_shape(1, generator=gen)
    sdf = interaction_sdf(obj.mesh, index)  # one SDF serves the solver and the contacts
    sol = solve_interaction(ctx.tracking, padded, obj, shape, skin_model=ctx.full, iters=cfg.optimisation_steps, sdf=sdf,
                            pose_layer=layer, fps=cfg.fps)  # fmt: skip
    script = padded.window(c, T, cfg.fps)
    if mocap:
        mocap = {**mocap, "start_frame": mocap["start_frame"] + c}  # the clip frame of the sequence's frame 0
    sol = dataclasses.replace(sol, params=sol.params[c : c + T], R_obj=sol.R_obj[c : c + T], t_obj=sol.t_obj[c : c + T])
    with torch.no_grad():
        out = ctx.full(sol.params)
    v_world, j_world = out.vertices.numpy().astype(np.float64), out.joints.numpy().astype(np.float64)
    # what the coarse mesh's sparse vertices let the rendered fingers sink into, the held object leaves
    t_free, d = release_penetration(v_world, sol.R_obj, sol.t_obj, sdf, np.asarray(script.moving, bool), obj.mesh.vertices,
                                    fps=cfg.fps)  # fmt: skip
    sol = dataclasses.replace(sol, t_obj=t_free)
    # and what still sinks in (both hands squeezing it, the thighs on a seat) the body's skin leaves,
    # measured by the denser signed distance the dataset summary checks with (the solver's 40,000
    # samples leave up to a centimetre between them)
    v_world, d = project_out(v_world, sol.R_obj, t_free, ObjectSDF(obj.mesh, num_samples=100_000, seed=1), fps=cfg.fps)
    # contacts: body vertices within 2 cm of the object surface (d: their distance at t_free), and the object vertices near them
    human_contact = (d < 0.02).numpy()
    o_world = np.einsum("nj,tij->tni", np.asarray(obj.mesh.vertices, dtype=np.float64), sol.R_obj) + sol.t_obj[:, None]
    object_contact = _object_contacts(v_world, human_contact, o_world)
    return _Interaction(index, name, category, instance_id, obj, family, script, sol, v_world, j_world, mocap,
                        human_contact, object_contact, body_part_vertices(ctx.full))  # fmt: skip


def _write_view(root: Path, it: _Interaction, view: int, cfg: SynthConfig, ctx: _Context, R_cw: np.ndarray,
                eye: np.ndarray, *, handheld: dict | None, background: np.ndarray | None, body: BodyAppearance,
                obj_rough: float, room: Room | None, rig: LightRig) -> Path:  # fmt: skip
    """Render the interaction from the camera of each frame (``R_cw`` (T, 3, 3), ``eye`` (T, 3); one
    pose for all frames unless ``handheld`` gives the settings of its path) and write it, GT in that
    camera, to ``root``."""
    from intertrack.synth.camera import world_to_camera
    from intertrack.synth.render import Lighting

    T, obj, sol = cfg.frames, it.obj, it.sol
    sensor, srng = None, None
    if cfg.sensor:  # the camera's own settings and noise, from a generator of this view's own
        from intertrack.synth.sensor import SensorModel

        srng = np.random.default_rng([cfg.seed, it.index, view, 3])
        sensor = SensorModel.random(srng)
    v_cam = _to_camera(R_cw, eye, it.v_world).astype(np.float32)
    j_cam = _to_camera(R_cw, eye, it.j_world).astype(np.float32)
    R_obj = np.einsum("tij,tjk->tik", R_cw, sol.R_obj)
    t_obj = _to_camera(R_cw, eye, sol.t_obj)
    canon = np.asarray(obj.mesh.vertices, dtype=np.float64)
    obj_gt = ObjectGT(canon.astype(np.float32), np.asarray(obj.mesh.faces), R_obj, t_obj, np.ones(T))
    o_cam = obj_gt.vertices_cam()
    colors_o = np.asarray(obj.mesh.visual.vertex_colors, dtype=np.uint8)
    obj_textures = obj.textures if cfg.textures and obj.textures else None  # its textured parts, else baked colours
    faces_h, faces_o = ctx.full.faces.numpy(), obj_gt.faces
    # body params in the camera frame (Anny's root is its model origin, so the rotation composes)
    go = matrix_to_axis_angle(torch.tensor(np.asarray(R_cw), dtype=torch.float32) @ axis_angle_to_matrix(sol.params.global_orient))
    transl = torch.tensor(_to_camera(R_cw, eye, sol.params.transl.numpy().astype(np.float64)), dtype=torch.float32)
    params = dataclasses.replace(sol.params, global_orient=go, transl=transl)
    meta = SequenceMeta(
        fps=cfg.fps, width=cfg.width, height=cfg.height, K=ctx.camera.K.tolist(), num_frames=T, category=it.category,
        object_id=it.instance_id, body_model="anny", source="procigen-video",
        extra={"generator": GENERATOR_VERSION, "split": cfg.split, "family": it.family, "seed": cfg.seed, "index": it.index, "interaction": it.name,
               "view": view, "views": cfg.views, "licence": obj.licence, "attribution": obj.attribution,
               "R_cam_from_world": R_cw[0].tolist(), "camera_centre_world": eye[0].tolist(),
               "camera_motion": "static" if handheld is None else {"kind": "handheld", **handheld},
               "motion_start_s": it.script.start_s, "optimisation_losses": sol.losses, "mocap": it.mocap,
               "light": {"source": rig.source, "licence": rig.licence, "shadows": bool(rig.shadows)},
               "sensor": None if sensor is None else dataclasses.asdict(sensor),
               "body_texture": None if body.texture is None else list(body.texture.credits),
               "room": None if room is None else {**room.credits, "licences": room.licences()}},
    )  # fmt: skip
    writer = SequenceWriter(root, meta)

    def room_from(t: int, light: Lighting) -> RoomView:  # the room seen from frame t's camera, its furniture depth written
        (root / "room").mkdir(parents=True, exist_ok=True)
        p0, n = room.floor_plane_in_camera(R_cw[t], eye[t])
        if handheld is None:  # once per view: the room in the camera frame
            view = ctx.renderer.render_room(room.parts_in_camera(R_cw[t], eye[t]), lighting=light, floor_point=p0,
                                            floor_normal=n)  # fmt: skip
        else:  # every frame: the room's meshes stay on the GPU, placed by this frame's camera
            view = ctx.renderer.render_room(room.parts, lighting=light, floor_point=p0, floor_normal=n,
                                            pose=world_to_camera(R_cw[t], eye[t]))  # fmt: skip
        mm = np.clip(np.round(view.occluder_depth * 1000.0), 0, 65535).astype(np.uint16)
        write_png_atomic(root / "room" / ("occluder_depth.png" if handheld is None else f"occluder_depth_{t:06d}.png"), mm)
        return view

    room_view = None
    for t in range(T):
        if t == 0 or handheld is not None:  # a world-fixed rig: its directions move with a moving camera
            light = Lighting.from_rig(rig, R_cw[t])
            room_view = room_from(t, light) if room is not None else None
        human = (v_cam[t], faces_h, body.colors, body.roughness) if body.texture is None else \
            (v_cam[t], faces_h, None, body.roughness, body.texture)  # the texture alone (colours would multiply it)
        f = ctx.renderer.render(human, (o_cam[t], faces_o, colors_o, obj_rough, obj_textures), lighting=light,
                                background=background, room=room_view)  # fmt: skip
        rgb = f.rgb if sensor is None else sensor.apply(f.rgb, srng)
        writer.write_frame(t, rgb, f.human_mask, f.object_mask, object_full_mask=f.object_full_mask, depth=f.depth)
    writer.write_gt_human(v_cam, faces_h, j_cam, params.to_numpy())
    writer.write_gt_camera(R_cw, eye)
    writer.write_gt_object(obj_gt)
    parts = it.parts
    writer.write_gt_contacts(human=np.packbits(it.human_contact, axis=1), num_vertices=np.array(v_cam.shape[1]),
                             object=np.packbits(it.object_contact, axis=1), num_object_vertices=np.array(o_cam.shape[1]),
                             **{f"{p}_frames": np.asarray(c.frames) for c in it.script.contacts for p in [c.part]},
                             hand_vertices_left=parts["left_hand"].numpy(), hand_vertices_right=parts["right_hand"].numpy())  # fmt: skip
    return writer.finish()


def _object_contacts(body_v: np.ndarray, body_contact: np.ndarray, obj_v: np.ndarray, radius: float = 0.02) -> np.ndarray:
    """(T, N_obj) bool: object vertices within ``radius`` of a body vertex in contact."""
    from scipy.spatial import cKDTree

    out = np.zeros(obj_v.shape[:2], dtype=bool)
    for t in range(len(body_v)):
        pts = body_v[t][body_contact[t]]
        if len(pts):
            d, _ = cKDTree(pts).query(obj_v[t], k=1, distance_upper_bound=radius)
            out[t] = np.isfinite(d)
    return out


_WORKER: _Context | None = None


def _init_worker(cfg: SynthConfig, one_raster_thread: bool = False) -> None:
    """A worker's context, one torch thread; ``one_raster_thread``: Mesa's llvmpipe rasterises on
    one thread too (several workers share the cores: 2 workers x 4 views x 64 frames on this 2-core
    machine, 335 s with llvmpipe's default of a thread per core, 311 s with one)."""
    global _WORKER
    torch.set_num_threads(1)
    if one_raster_thread:
        os.environ.setdefault("LP_NUM_THREADS", "1")  # read when the GL context is made, below
    _WORKER = _Context(cfg)


def _run(args: tuple[int, SynthConfig]) -> list[str]:
    index, cfg = args
    return [str(p) for p in generate_interaction(index, cfg, _WORKER)]


def _motion_kind(motion: str | dict | None) -> str | None:
    """``static`` or ``handheld`` from a sequence's ``camera_motion`` (None: written before it existed)."""
    return motion.get("kind") if isinstance(motion, dict) else motion


def write_index(out: Path) -> Path:
    """Collect every finished sequence under ``out`` into ``out/index.json``."""
    rows, room_assets, lights = [], set(), set()
    for meta_path in sorted(out.glob("*/*/sequence.json")):
        m = json.loads(meta_path.read_text())
        rows.append({"path": str(meta_path.parent.relative_to(out)), "split": m.get("split"), "category": m["category"],
                     "family": m.get("family"), "interaction": m.get("interaction"), "view": m.get("view"),
                     "object_id": m["object_id"], "licence": m.get("licence"),
                     "attribution": m.get("attribution"), "num_frames": m["num_frames"],
                     "mocap": (m.get("mocap") or {}).get("clip"), "camera_motion": _motion_kind(m.get("camera_motion")),
                     "generator": m.get("generator", 1)})  # fmt: skip
        for a in (m.get("room") or {}).get("licences", []):
            room_assets.add((a["source"], a["licence"], a["attribution"]))
        light = m.get("light") or {}
        if light.get("source"):
            lights.add((light["source"], light.get("licence")))
    licences = sorted({(r["object_id"], r["licence"], r["attribution"]) for r in rows})
    index = {"dataset": "ProciGen-Video (intertrack)", "format": "intertrack-seq/1", "generator": GENERATOR_VERSION,
             "sequences": rows,
             "object_licences": [{"object_id": i, "licence": lic, "attribution": a} for i, lic, a in licences],
             "room_licences": [{"source": s, "licence": lic, "attribution": a} for s, lic, a in sorted(room_assets)],
             "light_sources": [{"source": s, "licence": lic} for s, lic in sorted(lights)],
             "notes": "CC-BY-3.0 objects and room assets must be credited with their attribution when the data is used."}  # fmt: skip
    if any(r["mocap"] for r in rows):
        from intertrack.synth.motion.mocap import clip_credit

        clips = sorted({r["mocap"] for r in rows if r["mocap"]})
        index["motion_capture"] = [{"clip": c, "credit": clip_credit(c)} for c in clips]
    write_json_atomic(out / "index.json", index)
    return out / "index.json"


def generate_dataset(cfg: SynthConfig, *, workers: int = 1, progress: bool = True, engine: str = "local",
                     ray_address: str | None = None) -> Path:  # fmt: skip
    """Generate ``cfg.sequences`` interactions of ``cfg.views`` sequences each (resumable), one task per
    interaction on ``engine`` (:func:`intertrack.engine.map_tasks`: this process, ``workers``
    processes, or Ray tasks, at ``ray_address`` when given); returns the index, which lists the
    finished sequences even when a task failed."""
    from intertrack.engine import map_tasks

    validate_config(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    jobs = [(i, cfg) for i in range(cfg.sequences)]
    shared = engine == "ray" or workers != 1  # several workers share the cores
    try:
        for _ in map_tasks(_run, jobs, engine=engine, workers=workers, address=ray_address, init=_init_worker,
                           init_args=(cfg, shared), desc="synth", unit="interaction", progress=progress,
                           label=lambda job: f"interaction {job[0]}"):  # fmt: skip
            pass
    finally:
        index = write_index(cfg.out)
    return index
