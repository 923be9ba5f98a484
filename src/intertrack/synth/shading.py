"""What the appearance, lighting and rendering modules of the generator hand each other: a light rig
fixed in the world, and a texture on a mesh. Pure data, so that each side can be built and tested
on its own (:mod:`intertrack.synth.light` and :mod:`intertrack.synth.texture` make them,
:mod:`intertrack.synth.render` draws them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KeyLight", "LightRig", "SurfaceTexture"]


@dataclass(frozen=True)
class KeyLight:
    """A directional light fixed in the world."""

    direction: np.ndarray
    """(3,) unit vector in the world frame (Y up): the direction the light travels (from the light)."""
    color: np.ndarray
    """(3,) linear RGB, largest component 1."""
    intensity: float
    """pyrender ``DirectionalLight`` intensity (a surface facing it gains about 0.31 x intensity)."""


@dataclass(frozen=True)
class LightRig:
    """The light of one interaction: coloured ambient light and one or two coloured key lights."""

    ambient: np.ndarray
    """(3,) linear RGB ambient light (pyrender's ``ambient_light``)."""
    keys: tuple[KeyLight, ...]
    """one or two key lights."""
    shadows: bool
    """whether the first key light casts shadow maps (a share of sequences)."""
    source: str
    """where it came from, e.g. ``"hdri:interior"``."""
    licence: str
    """licence of the source (``"CC0-1.0"`` for the HDRIs)."""


@dataclass(frozen=True)
class SurfaceTexture:
    """An sRGB image mapped onto a mesh by per-corner texture coordinates."""

    uv: np.ndarray
    """(F, 3, 2) float32 texture coordinates of each face corner (the faces of the mesh it is drawn
    on), OpenGL convention: u to the right, v up, so v = 0 is the image's bottom row."""
    image: np.ndarray
    """(H, W, 3) uint8 sRGB."""
    credits: tuple[str, ...] = ()
    """sources and licences of what was painted into it."""
    faces: np.ndarray | None = None
    """(F,) indices of the mesh's faces it covers, in the order of ``uv`` (a textured part of a model
    with several parts); there it replaces the vertex colours. None: all faces, in order, and
    vertex colours given with it multiply it."""
