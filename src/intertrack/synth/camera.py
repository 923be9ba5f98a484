"""Camera placement for synthetic sequences: cameras placed like the BEHAVE and InterCap rigs.

BEHAVE's four Kinects stand about 2-3.5 m from the capture centre at about 1-1.5 m, looking slightly
down (k0 sits 3.35 m from k1, about 96 degrees round, at the same height); InterCap's six are
similar or closer. Cameras here: 75 % at 2.0-3.4 m and 1.0-1.5 m high, 25 % closer (1.3-2.0 m,
0.9-1.4 m high), all aimed at a point 0.7-1.0 m above the floor within :data:`FRONT_ARC_DEG` of
the person's front; a camera whose view would cut the person or the object off by more than a few
pixels backs away (up to :data:`MAX_DISTANCE`) until the whole interaction is in frame.

Handheld views (:func:`handheld_path`) move such a camera every frame the way a person holding a
phone or a camcorder does: a slow wander of the aim and of the position plus a faint tremor.
"""

from __future__ import annotations

import numpy as np
import torch

from intertrack.ops.rotations import axis_angle_to_matrix, wrap_angle
from intertrack.structures.camera import Camera

__all__ = ["BEHAVE_LIKE", "CLOSE_SHARE", "FRONT_ARC_DEG", "HANDHELD_SHIFT_M", "HANDHELD_TREMOR_DEG", "HANDHELD_WANDER_DEG",
           "MAX_DISTANCE", "behave_like_camera", "fit_in_frame", "handheld_path", "look_at", "random_extrinsics",
           "spread_extrinsics", "world_to_camera"]  # fmt: skip

BEHAVE_LIKE = {"fx": 979.7844, "fy": 979.840, "cx": 1018.952, "cy": 779.486, "width": 2048, "height": 1536}


def behave_like_camera(width: int = 320, height: int = 240) -> Camera:
    """BEHAVE's k1 colour intrinsics scaled to ``width`` (the aspect ratio follows ``height``)."""
    s = width / BEHAVE_LIKE["width"]
    sy = height / BEHAVE_LIKE["height"]
    K = np.array([[BEHAVE_LIKE["fx"] * s, 0, BEHAVE_LIKE["cx"] * s], [0, BEHAVE_LIKE["fy"] * sy, BEHAVE_LIKE["cy"] * sy], [0, 0, 1.0]])
    return Camera(K, width, height)


WORLD_UP = np.array([0.0, 1.0, 0.0])
FRONT_ARC_DEG = 100.0
"""Cameras sit within this many degrees of the person's front, either side."""
FAR_DISTANCE = (2.0, 3.4)
"""Distance range (m, horizontal) of the BEHAVE/InterCap-like views."""
FAR_HEIGHT = (1.0, 1.5)
CLOSE_DISTANCE = (1.3, 2.0)
"""Distance range of the closer views."""
CLOSE_HEIGHT = (0.9, 1.4)
CLOSE_SHARE = 0.25
"""Share of closer views."""
MAX_DISTANCE = 3.8
"""No camera is farther than this from the interaction's centre (rooms leave this much space)."""
FRAME_SLACK = 0.03
"""How far (share of the image size) the interaction may leave the frame before the camera backs away."""


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = WORLD_UP) -> np.ndarray:
    """``R_cam_from_world`` (OpenCV: x right, y down, z forward) of a camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)  # right = forward x up (world Y up, camera y down)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def world_to_camera(R_cam_from_world: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """(4, 4) world -> camera transform of a camera at ``eye`` turned by ``R_cam_from_world``:
    ``x_cam = R (x_world - eye)``."""
    R = np.asarray(R_cam_from_world, float)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, -R @ np.asarray(eye, float)
    return M


def _overflow(R: np.ndarray, eye: np.ndarray, points: np.ndarray, camera: Camera) -> float:
    """How far (share of the image size, 0 = inside) the projected ``points`` (N, 3 world) reach outside the image;
    inf if any point is behind the camera."""
    p = (points - eye) @ R.T
    if np.any(p[:, 2] < 0.1):
        return float("inf")
    uv = p @ camera.K.T
    uv = uv[:, :2] / uv[:, 2:]
    w, h = camera.width, camera.height
    return float(max(-uv[:, 0].min() / w, (uv[:, 0].max() - (w - 1)) / w, -uv[:, 1].min() / h, (uv[:, 1].max() - (h - 1)) / h, 0.0))


def fit_in_frame(R: np.ndarray, eye: np.ndarray, target: np.ndarray, points: np.ndarray, camera: Camera, *,
                 centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Back the camera away from ``target`` horizontally (keeping its height and aim) in 5 % steps
    until ``points`` (N, 3 world) are in frame up to :data:`FRAME_SLACK` or it is :data:`MAX_DISTANCE`
    from ``centre`` (3,)."""
    d = eye - target
    d[1] = 0.0
    for _ in range(40):
        if _overflow(R, eye, points, camera) <= FRAME_SLACK:
            break
        new = eye + 0.05 * d
        if np.linalg.norm((new - centre)[[0, 2]]) > MAX_DISTANCE:
            break
        eye = new
        R = look_at(eye, target)
    return R, eye


def random_extrinsics(rng: np.random.Generator, centre: np.ndarray, facing: float, *, azimuth: float | None = None,
                      points: np.ndarray | None = None, camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(R_cam_from_world, camera centre) around ``centre`` (world, Y up): within 100 degrees of
    the person's front ``facing`` (a heading about +Y; ``azimuth``: the camera's heading relative
    to it, in radians, instead of a random one), a BEHAVE-like far view or (:data:`CLOSE_SHARE`) a
    closer one. With ``points`` (N, 3 world: the interaction over all frames) and ``camera``, backs
    away until they are in frame (:func:`fit_in_frame`)."""
    az = facing + (np.deg2rad(rng.uniform(-FRONT_ARC_DEG, FRONT_ARC_DEG)) if azimuth is None else azimuth)
    close = rng.random() < CLOSE_SHARE
    dist = rng.uniform(*(CLOSE_DISTANCE if close else FAR_DISTANCE))
    eye = centre + np.array([dist * np.sin(az), 0.0, dist * np.cos(az)])
    eye[1] = rng.uniform(*(CLOSE_HEIGHT if close else FAR_HEIGHT))
    target = centre.copy()
    target[1] = rng.uniform(0.7, 1.0)
    R = look_at(eye, target)
    if points is not None and camera is not None:
        R, eye = fit_in_frame(R, eye, target, np.asarray(points, float), camera, centre=np.asarray(centre, float))
    return R, eye


def spread_extrinsics(rng: np.random.Generator, centre: np.ndarray, facing: float, first_eye: np.ndarray, view: int,
                      views: int, *, points: np.ndarray | None = None,
                      camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(R_cam_from_world, camera centre) of camera ``view`` (1 ... ``views`` - 1) of an interaction
    whose camera 0 sits at ``first_eye``: the heading moves on from camera 0's by ``view / views``
    of the front arc (wrapping round within it; jittered by up to a quarter of that step), so that
    the cameras spread evenly over the arc; distance and height are drawn as for camera 0."""
    arc = np.deg2rad(FRONT_ARC_DEG)
    d = first_eye - centre
    first = wrap_angle(np.arctan2(d[0], d[2]) - facing)  # camera 0's heading from the front
    step = 2 * arc / views
    rel = (first + arc + step * (view + rng.uniform(-0.25, 0.25))) % (2 * arc) - arc
    return random_extrinsics(rng, centre, facing, azimuth=float(rel), points=points, camera=camera)


HANDHELD_WANDER_DEG = (0.4, 1.5)
"""Range of the per-sequence amplitude (degrees, standard deviation about pitch and yaw; roll half of
it) of a handheld camera's slow wander (0.1-0.6 Hz)."""
HANDHELD_SHIFT_M = (0.005, 0.03)
"""Range of the amplitude (m, standard deviation per camera axis) of its position's wander."""
HANDHELD_TREMOR_DEG = (0.02, 0.1)
"""Range of the amplitude (degrees) of its tremor (4-8 Hz), which 15 frames/s alias into a jitter."""


def _wander(rng: np.random.Generator, times: np.ndarray, axes: int, band: tuple[float, float], components: int = 3) -> np.ndarray:
    """(T, axes) smooth random signals of unit standard deviation: each a sum of ``components``
    sinusoids with frequencies (Hz) drawn from ``band``, random phases and weights."""
    f = rng.uniform(*band, size=(components, axes))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(components, axes))
    w = rng.uniform(0.5, 1.0, size=(components, axes))
    w = w / np.sqrt((w**2).sum(0) / 2.0)  # sum of squared weights / 2 = the variance of the sum: 1
    return np.einsum("ca,tca->ta", w, np.sin(2.0 * np.pi * f[None] * times[:, None, None] + phase[None]))


def handheld_path(rng: np.random.Generator, R: np.ndarray, eye: np.ndarray, num_frames: int, fps: float, *,
                  points: np.ndarray | None = None, camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray, dict]:  # fmt: skip
    """A handheld camera's path about the fixed camera (``R`` cam-from-world, centre ``eye``):
    ``(R_t (T, 3, 3), eye_t (T, 3), settings)``. The aim wanders (pitch and yaw, roll at half the
    amplitude; :data:`HANDHELD_WANDER_DEG`) and trembles (:data:`HANDHELD_TREMOR_DEG`), the centre
    wanders along the camera's axes (:data:`HANDHELD_SHIFT_M`), each amplitude drawn per sequence.
    With ``points`` (N, 3 world: the interaction over all frames) and ``camera``, the amplitudes are
    scaled down (by 0.7 at a time) until no frame shows less of them than the fixed camera does (up
    to :data:`FRAME_SLACK`). ``settings``: the amplitudes used."""
    times = np.arange(num_frames) / float(fps)
    amp = {"wander_deg": float(rng.uniform(*HANDHELD_WANDER_DEG)), "tremor_deg": float(rng.uniform(*HANDHELD_TREMOR_DEG)),
           "shift_m": float(rng.uniform(*HANDHELD_SHIFT_M))}  # fmt: skip
    wander = _wander(rng, times, 3, (0.1, 0.6)) * np.array([1.0, 1.0, 0.5])  # about camera x (pitch), y (yaw), z (roll)
    tremor = _wander(rng, times, 3, (4.0, 8.0)) * np.array([1.0, 1.0, 0.5])
    shift = _wander(rng, times, 3, (0.1, 0.6))
    R, eye = np.asarray(R, float), np.asarray(eye, float)
    limit = None
    if points is not None and camera is not None:
        points = np.asarray(points, float)
        limit = max(_overflow(R, eye, points, camera), FRAME_SLACK)
    scale = 1.0
    for _ in range(8):
        angles = np.deg2rad(scale * (amp["wander_deg"] * wander + amp["tremor_deg"] * tremor))
        turn = axis_angle_to_matrix(torch.from_numpy(angles)).numpy()
        R_t = np.einsum("tij,jk->tik", turn, R)  # a turn in the camera's own frame
        eye_t = eye + scale * amp["shift_m"] * shift @ R  # along the camera's axes, in the world
        if limit is None or max(_overflow(Ri, ei, points, camera) for Ri, ei in zip(R_t, eye_t, strict=True)) <= limit:
            break
        scale *= 0.7
    else:
        R_t, eye_t, scale = np.broadcast_to(R, (num_frames, 3, 3)).copy(), np.broadcast_to(eye, (num_frames, 3)).copy(), 0.0
    return R_t, eye_t, {k: v * scale for k, v in amp.items()}

