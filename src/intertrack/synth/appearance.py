"""Appearance of the synthetic person and object: skin, clothing and shoe colours painted on the
rest mesh, and the roughness of each (non-metallic materials; see :mod:`intertrack.synth.render`).

With ``textured=True`` the person also gets a painted texture in MakeHuman's UV layout
(:mod:`intertrack.synth.texture`: skin detail, hair, fabrics); its per-vertex colours are then the
texture's local average, for code paths that draw vertex colours."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from intertrack.body.base import BodyModel
from intertrack.synth import texture as tx
from intertrack.synth.shading import SurfaceTexture
from intertrack.synth.texture import SKIN_TONES

__all__ = ["CLOTH_ROUGHNESS", "OBJECT_ROUGHNESS", "SHOE_ROUGHNESS", "SKIN_ROUGHNESS", "SKIN_TONES", "BodyAppearance",
           "body_appearance", "object_roughness"]  # fmt: skip

SKIN_ROUGHNESS = 0.55
"""Skin: a soft sheen (the usual PBR value for skin is 0.5-0.6)."""
CLOTH_ROUGHNESS = 0.9
"""Cotton and denim: nearly matte."""
SHOE_ROUGHNESS = 0.65
"""Leather and rubber."""
OBJECT_ROUGHNESS = (0.45, 0.9)
"""Range of an object's roughness (painted wood and plastic to fabric), drawn per sequence."""


class BodyAppearance(NamedTuple):
    colors: np.ndarray  # (V, 4) uint8 sRGBA
    roughness: np.ndarray  # (V,) float
    texture: SurfaceTexture | None = None  # painted texture on the model's faces (textured=True)


def body_appearance(model: BodyModel, rng: np.random.Generator, *, textured: bool = False,
                    size: int = 1024) -> BodyAppearance:  # fmt: skip
    """Per-vertex sRGBA colours (V, 4) uint8 and roughness (V,): a skin tone, a shirt (random
    sleeve length), trousers or shorts, shoes; regions are chosen on the rest mesh so they follow
    the body when it moves.

    ``textured``: also paint a ``size`` x ``size`` texture (Anny's full topology only; about 0.3 s,
    the UV rasterisation once per model and size a few seconds more); the vertex colours are then
    the texture's average around each vertex and the regions also give hair (from the texture's
    layout). Without it the draws and the result are those of the flat look."""
    with torch.no_grad():
        out = model(model.rest_params(1))
    v, j = out.vertices[0].numpy(), out.joints[0].numpy()
    J = {n: j[i] for i, n in enumerate(model.joint_names)}
    skin = tx.random_skin(rng)
    if textured:
        atlas = tx.uv_atlas(model, size)
        layout = tx.ClothingLayout.random(rng)
        texture = tx.paint_body_texture(atlas, rng, layout, skin)
        labels = tx.region_labels(v, J, layout)
        roughness = np.select([labels == tx.SHIRT, labels == tx.LEGS, labels == tx.SHOES],
                              [CLOTH_ROUGHNESS, CLOTH_ROUGHNESS, SHOE_ROUGHNESS], SKIN_ROUGHNESS).astype(float)  # fmt: skip
        colors = tx.vertex_colors(atlas, texture.image)
        rgba = np.concatenate([colors, np.full((len(v), 1), 255, np.uint8)], 1)
        return BodyAppearance(rgba, roughness, texture)
    shirt, trousers, shoes = (rng.integers(20, 235, 3) for _ in range(3))
    layout = tx.ClothingLayout(sleeve=float(rng.uniform(0.15, 1.0)), shorts=bool(rng.random() >= 0.7), hair=None)
    labels = tx.region_labels(v, J, layout)
    colors = np.tile(skin, (len(v), 1))
    colors[labels == tx.SHIRT] = shirt
    colors[labels == tx.LEGS] = trousers
    colors[labels == tx.SHOES] = shoes
    roughness = np.full(len(v), SKIN_ROUGHNESS)
    roughness[(labels == tx.SHIRT) | (labels == tx.LEGS)] = CLOTH_ROUGHNESS
    roughness[labels == tx.SHOES] = SHOE_ROUGHNESS
    rgba = np.concatenate([np.clip(colors, 0, 255), np.full((len(v), 1), 255)], 1)
    return BodyAppearance(rgba.astype(np.uint8), roughness)


def object_roughness(rng: np.random.Generator) -> float:
    """An object's roughness, drawn from :data:`OBJECT_ROUGHNESS`."""
    return float(rng.uniform(*OBJECT_ROUGHNESS))
