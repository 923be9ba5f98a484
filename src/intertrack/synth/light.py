"""Light rigs for the synthetic renders (:class:`intertrack.synth.shading.LightRig`): drawn from the
CC0 HDRI panoramas that ship with Blender (Debian ``blender-data``), or today's white key light.

pyrender has no image-based lighting, so a panorama is reduced to a constant ambient colour and one
or two directional key lights (:func:`analyse_panorama`):

- the panorama (equirectangular, row 0 the zenith, world Y up) is blurred and its brightest point
  above the horizon found; the key is the light in a cone of :data:`KEY_CONE_DEG` around it above
  the mean radiance outside the cone; its ``direction`` is the way the light travels (from that
  point towards the centre), its colour the cone's colour and its strength the irradiance it
  gives a surface facing it (the solid-angle integral of the excess radiance);
- a second key the same way with the first cone taken out, when it is at least
  :data:`SECOND_KEY_MIN` of the first;
- the ambient colour is what is left: the solid-angle-weighted mean radiance of the panorama less
  the keys' share, i.e. the mean over all normals of the diffuse irradiance divided by pi (a white
  Lambertian surface lit by the remaining environment alone has this radiance, which is what
  pyrender's ``ambient_light`` gives it).

Intensities are then scaled to the renderer's range: pyrender adds about ``0.31 x intensity`` for a
surface facing a directional light on top of the ambient light; a random per-sequence exposure
sets what a surface facing the key gets to :data:`FACING_RANGE` times unit light (today's white
rig gives 0.65-1.6), and the key-to-ambient ratio is kept within :data:`KEY_RATIO` (a clear-sky sun
would leave the shadows black otherwise).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from intertrack.synth.shading import KeyLight, LightRig

__all__ = ["FACING_RANGE", "HDRI_DIR", "HDRI_WEIGHTS", "KEY_CONE_DEG", "KEY_RATIO", "PanoramaLight", "analyse_panorama",
           "hdri_light_rig", "load_hdri", "panorama_directions", "random_light_rig", "rig_from_panorama", "rotation_y"]  # fmt: skip

HDRI_DIR = Path("/usr/share/blender/datafiles/studiolights/world")
"""Blender's studio-light worlds (Greg Zaal, HDRI Haven, CC0; ``license.txt`` beside them)."""
HDRI_WEIGHTS = {"interior": 3.0, "studio": 2.0, "courtyard": 1.0, "city": 1.0, "forest": 0.7, "sunrise": 0.7,
                "sunset": 0.7, "night": 0.5}  # fmt: skip
"""How often each panorama is drawn (indoor-ish first, as the BEHAVE/InterCap captures)."""
KEY_CONE_DEG = 20.0
SECOND_KEY_MIN = 0.3
MIN_KEY_ELEVATION_DEG = 10.0
"""Keys are lifted to at least this elevation (a sun on the horizon would only graze the scene)."""
FACING_RANGE = (0.7, 1.5)
"""Ambient + 0.31 x key intensity (luminance) for a surface facing the first key, per sequence."""
KEY_RATIO = (0.4, 6.0)
"""Range of 0.31 x key intensity over ambient (luminance)."""
SHADOW_SHARE = 0.3
_LUMA = np.array([0.2126, 0.7152, 0.0722])
_FACING_GAIN = 0.96 / np.pi  # pyrender's Lambert term for a surface facing a directional light


@dataclass(frozen=True)
class PanoramaLight:
    """A panorama reduced to ambient light and key lights, in its own frame (radiance units)."""

    ambient: np.ndarray
    """(3,) linear RGB mean radiance left after the keys."""
    keys: tuple[tuple[np.ndarray, np.ndarray], ...]
    """(direction (3,) unit, the way the light travels; irradiance (3,) linear RGB on a surface
    facing it) per key, strongest first."""


def panorama_directions(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction (H, W, 3) towards each pixel of an equirectangular panorama (world Y up; row
    0 the zenith, the image centre towards -Z, u growing to the right seen from inside) and each
    pixel's solid angle (H, 1)."""
    theta = (np.arange(h) + 0.5) / h * np.pi  # polar angle from +Y
    phi = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    d = np.stack([st * np.sin(phi)[None], np.broadcast_to(ct, (h, w)), -st * np.cos(phi)[None]], -1)
    omega = (2 * np.pi / w) * (np.pi / h) * st
    return d, omega


def _blur(lum: np.ndarray, sigma: float) -> np.ndarray:
    from scipy import ndimage

    out = ndimage.gaussian_filter1d(lum, sigma, axis=1, mode="wrap")
    return ndimage.gaussian_filter1d(out, sigma, axis=0, mode="nearest")


def analyse_panorama(pano: np.ndarray, *, max_keys: int = 2, cone_deg: float = KEY_CONE_DEG,
                     second_min: float = SECOND_KEY_MIN) -> PanoramaLight:  # fmt: skip
    """Ambient and key lights of an equirectangular linear-RGB panorama (H, W, 3) (see the module doc)."""
    L = np.clip(np.asarray(pano, np.float64), 0, None)
    h, w = L.shape[:2]
    d, omega = panorama_directions(h, w)
    total = (L * omega[..., None]).sum((0, 1))  # (3,) integral of the radiance
    lum = L @ _LUMA
    blurred = _blur(lum, max(1.0, w / 256))
    upper = np.broadcast_to((np.arange(h) < h // 2)[:, None], (h, w))
    taken = np.zeros((h, w), bool)
    keys: list[tuple[np.ndarray, np.ndarray]] = []
    cos_cone = np.cos(np.radians(cone_deg))
    for _ in range(max_keys):
        score = np.where(upper & ~taken, blurred, -np.inf)
        i, j = np.unravel_index(int(np.argmax(score)), score.shape)
        src = d[i, j]
        cone = ((d @ src) > cos_cone) & ~taken
        outside = ~cone & ~taken
        bg = (L * omega[..., None])[outside].sum(0) / max(float(np.broadcast_to(omega, (h, w))[outside].sum()), 1e-12)
        excess = (np.clip(L - bg, 0, None) * omega[..., None])[cone].sum(0)
        if excess @ _LUMA <= 1e-9 * max(total @ _LUMA, 1e-12) or (keys and excess @ _LUMA < second_min * (keys[0][1] @ _LUMA)):
            break
        keys.append((-src, excess))
        taken |= cone
    # the keys' irradiance on a facing surface is their radiance integral; what is left is ambient
    rest = total - sum((e for _, e in keys), np.zeros(3))
    ambient = np.clip(rest, 0, None) / (4 * np.pi)
    return PanoramaLight(ambient, tuple(keys))


def rotation_y(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about +Y."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _lift(direction: np.ndarray, min_elev_deg: float) -> np.ndarray:
    """A travel direction whose source is at least ``min_elev_deg`` above the horizon (y <= -sin)."""
    d = np.asarray(direction, float)
    s = np.sin(np.radians(min_elev_deg))
    if -d[1] >= s:
        return d
    horiz = np.array([d[0], 0.0, d[2]])
    n = np.linalg.norm(horiz)
    horiz = horiz / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    return horiz * np.sqrt(1 - s * s) + np.array([0.0, -s, 0.0])


def rig_from_panorama(light: PanoramaLight, rng: np.random.Generator, *, source: str, licence: str = "CC0-1.0",
                      rotation: float | None = None, shadows: bool | None = None) -> LightRig:  # fmt: skip
    """A :class:`LightRig` from a reduced panorama: rotated about Y by ``rotation`` (random if None),
    exposed so that a surface facing the first key gets a random share of :data:`FACING_RANGE`,
    shadows on :data:`SHADOW_SHARE` of rigs unless given."""
    angle = float(rng.uniform(0, 2 * np.pi)) if rotation is None else float(rotation)
    R = rotation_y(angle)
    facing = float(rng.uniform(*FACING_RANGE))
    if shadows is None:
        shadows = bool(rng.random() < SHADOW_SHARE)
    amb = np.asarray(light.ambient, float)
    keys = list(light.keys)
    if not keys:  # a uniform panorama: no key (a zero one keeps the rig's shape)
        keys = [(np.array([0.0, -1.0, 0.0]), np.zeros(3))]
    a_lum = float(amb @ _LUMA)
    k_lum = float(keys[0][1] @ _LUMA) * _FACING_GAIN
    key_scale = 1.0
    if k_lum > 0 and a_lum > 0:  # keep the key-to-ambient ratio in range
        key_scale = float(np.clip(k_lum / a_lum, *KEY_RATIO)) / (k_lum / a_lum)
    elif k_lum > 0:  # keys only: a little white ambient light
        amb = np.full(3, k_lum / KEY_RATIO[1])
        a_lum = float(amb @ _LUMA)
    scaled_keys = [(dirn, irr * key_scale) for dirn, irr in keys]
    k_lum = float(scaled_keys[0][1] @ _LUMA) * _FACING_GAIN
    exposure = facing / max(a_lum + k_lum, 1e-12)
    out = []
    for dirn, irr in scaled_keys:
        irr = irr * exposure
        peak = float(irr.max())
        color = irr / peak if peak > 0 else np.ones(3)
        out.append(KeyLight(direction=_lift(R @ dirn, MIN_KEY_ELEVATION_DEG), color=color, intensity=peak))
    return LightRig(ambient=amb * exposure, keys=tuple(out), shadows=shadows, source=source, licence=licence)


def load_hdri(name: str, *, width: int = 256) -> np.ndarray:
    """Linear-RGB float32 panorama ``name`` of :data:`HDRI_DIR`, box-downsampled to ``width`` (cached)."""
    return _load_hdri(name, width)


@functools.lru_cache(maxsize=16)
def _load_hdri(name: str, width: int) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(HDRI_DIR / f"{name}.exr")) as f:
        px = np.asarray(f.channels()["RGB"].pixels, np.float32)
    h, w = px.shape[:2]
    k = max(1, w // width)
    px = np.clip(px[: h // k * k, : w // k * k], 0, None).reshape(h // k, k, w // k, k, 3).mean((1, 3))
    px.setflags(write=False)
    return px


@functools.lru_cache(maxsize=16)
def _analysed(name: str) -> PanoramaLight:
    return analyse_panorama(load_hdri(name))


def hdri_light_rig(rng: np.random.Generator, *, name: str | None = None) -> LightRig:
    """A light rig from one of Blender's CC0 HDRIs (``name``, or drawn by :data:`HDRI_WEIGHTS`),
    turned about Y at random (panoramas are read and reduced once per process)."""
    names = [n for n in HDRI_WEIGHTS if (HDRI_DIR / f"{n}.exr").is_file()]
    if name is None:
        if not names:
            raise FileNotFoundError(f"no HDRIs in {HDRI_DIR} (Debian package blender-data)")
        p = np.array([HDRI_WEIGHTS[n] for n in names])
        name = names[int(rng.choice(len(names), p=p / p.sum()))]
    light = _analysed(name)
    return rig_from_panorama(light, rng, source=f"hdri:{name}", licence="CC0-1.0")


def random_light_rig(rng: np.random.Generator, R_cam_from_world: np.ndarray | None = None) -> LightRig:
    """Today's white light (:meth:`intertrack.synth.render.Lighting.random`, the same draws) as a
    world-fixed rig: a key from above-front of the camera ``R_cam_from_world`` (default: a camera
    on +Z looking at the origin along -Z, world Y up), intensity 1.5-3.5, ambient 0.2-0.5, no shadows."""
    d = np.array([rng.uniform(-1, 1), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0)])  # camera frame, from above-front
    intensity, ambient = float(rng.uniform(1.5, 3.5)), float(rng.uniform(0.2, 0.5))
    R = np.diag([1.0, -1.0, -1.0]) if R_cam_from_world is None else np.asarray(R_cam_from_world, float)
    dw = R.T @ (d / np.linalg.norm(d))
    key = KeyLight(direction=dw / np.linalg.norm(dw), color=np.ones(3), intensity=intensity)
    return LightRig(ambient=np.full(3, ambient), keys=(key,), shadows=False, source="random-white", licence="none")
