"""Appearance of the synthetic person and object: skin, clothing and shoe colours painted on the
rest mesh, and the roughness of each (non-metallic materials; see :mod:`intertrack.synth.render`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from intertrack.body.base import BodyModel

__all__ = ["CLOTH_ROUGHNESS", "OBJECT_ROUGHNESS", "SHOE_ROUGHNESS", "SKIN_ROUGHNESS", "BodyAppearance", "body_appearance",
           "object_roughness"]  # fmt: skip

SKIN_TONES = np.array([[255, 224, 196], [241, 194, 125], [224, 172, 105], [198, 134, 66], [141, 85, 36], [92, 56, 30]])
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


def body_appearance(model: BodyModel, rng: np.random.Generator) -> BodyAppearance:
    """Per-vertex sRGBA colours (V, 4) uint8 and roughness (V,): a skin tone, a shirt (random
    sleeve length), trousers or shorts, shoes; regions are chosen on the rest mesh so they follow
    the body when it moves."""
    with torch.no_grad():
        out = model(model.rest_params(1))
    v, j = out.vertices[0].numpy(), out.joints[0].numpy()
    J = {n: j[i] for i, n in enumerate(model.joint_names)}
    skin = SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.9, 1.05)
    shirt, trousers, shoes = (rng.integers(20, 235, 3) for _ in range(3))
    colors = np.tile(np.clip(skin, 0, 255), (len(v), 1))
    roughness = np.full(len(v), SKIN_ROUGHNESS)
    pelvis_y, neck_y = J["pelvis"][1], J["neck"][1]
    # shirt: the trunk, and the arms out to the sleeve length
    sleeve = rng.uniform(0.15, 1.0)
    shoulder_x, wrist_x = abs(J["left_shoulder"][0]), abs(J["left_wrist"][0])
    arm_limit = shoulder_x + sleeve * (wrist_x - shoulder_x)
    torso = (v[:, 1] > pelvis_y - 0.05) & (v[:, 1] < neck_y + 0.01) & (np.abs(v[:, 0]) < arm_limit)
    colors[torso] = shirt
    # trousers (or shorts) from the waist down
    knee_y, ankle_y = J["left_knee"][1], J["left_ankle"][1]
    leg_end = ankle_y + 0.05 if rng.random() < 0.7 else knee_y + 0.05
    legs = (v[:, 1] <= pelvis_y - 0.05) & (v[:, 1] > leg_end)
    colors[legs] = trousers
    roughness[torso | legs] = CLOTH_ROUGHNESS
    feet = v[:, 1] < ankle_y + 0.04
    colors[feet] = shoes
    roughness[feet] = SHOE_ROUGHNESS
    rgba = np.concatenate([np.clip(colors, 0, 255), np.full((len(v), 1), 255)], 1)
    return BodyAppearance(rgba.astype(np.uint8), roughness)


def object_roughness(rng: np.random.Generator) -> float:
    """An object's roughness, drawn from :data:`OBJECT_ROUGHNESS`."""
    return float(rng.uniform(*OBJECT_ROUGHNESS))
