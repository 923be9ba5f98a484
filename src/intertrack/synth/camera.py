"""Camera placement for synthetic sequences: a BEHAVE-like camera looking at the interaction."""

from __future__ import annotations

import numpy as np

from intertrack.structures.camera import Camera

__all__ = ["BEHAVE_LIKE", "FRONT_ARC_DEG", "behave_like_camera", "look_at", "random_extrinsics", "spread_extrinsics"]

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


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = WORLD_UP) -> np.ndarray:
    """``R_cam_from_world`` (OpenCV: x right, y down, z forward) of a camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)  # right = forward x up (world Y up, camera y down)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def random_extrinsics(rng: np.random.Generator, centre: np.ndarray, facing: float, *,
                      azimuth: float | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(R_cam_from_world, camera centre) around ``centre`` (world, Y up): within 100 degrees of
    the person's front ``facing`` (a heading about +Y; ``azimuth``: the camera's heading relative
    to it, in radians, instead of a random one), 1.8-2.8 m away, 0.8-1.7 m high."""
    az = facing + (np.deg2rad(rng.uniform(-FRONT_ARC_DEG, FRONT_ARC_DEG)) if azimuth is None else azimuth)
    dist = rng.uniform(1.8, 2.8)
    eye = centre + np.array([dist * np.sin(az), 0.0, dist * np.cos(az)])
    eye[1] = rng.uniform(0.8, 1.7)
    target = centre.copy()
    target[1] = rng.uniform(0.7, 1.0)
    return look_at(eye, target), eye


def spread_extrinsics(rng: np.random.Generator, centre: np.ndarray, facing: float, first_eye: np.ndarray, view: int,
                      views: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(R_cam_from_world, camera centre) of camera ``view`` (1 ... ``views`` - 1) of an interaction
    whose camera 0 sits at ``first_eye``: the heading moves on from camera 0's by ``view / views``
    of the front arc (wrapping round within it; jittered by up to a quarter of that step), so that
    the cameras spread evenly over the arc; distance and height are drawn as for camera 0."""
    arc = np.deg2rad(FRONT_ARC_DEG)
    d = first_eye - centre
    first = (np.arctan2(d[0], d[2]) - facing + np.pi) % (2 * np.pi) - np.pi  # camera 0's heading from the front
    step = 2 * arc / views
    rel = (first + arc + step * (view + rng.uniform(-0.25, 0.25))) % (2 * arc) - arc
    return random_extrinsics(rng, centre, facing, azimuth=float(rel))
