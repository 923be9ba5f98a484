"""Rendering with pyrender on OSMesa (CPU, offline): RGB, depth, visible and full masks.

Meshes are given in the OpenCV camera frame; pyrender's OpenGL camera looks down -Z with +Y up,
so the camera node carries a 180-degree rotation about X. One render gives colour and depth; a
segmentation pass gives the visible human and object masks; a depth pass of the object alone gives
its unoccluded (full) mask.

Colour: pyrender multiplies its shaded colour by the vertex colour and writes ``c ** (1 / 2.2)``
(no sRGB decode of vertex colours, unlike textures). Vertex colours are sRGB, so they are decoded
with the same 2.2 power (:func:`srgb_to_linear`): under :meth:`Lighting.neutral` (unit white ambient
light, no key light) a colour ``v`` renders as ``v``. Materials are non-metallic (skin and cloth
are dielectrics) with a roughness per vertex group. The colour pass is 4x multisampled over a
transparent clear colour, so its alpha is each pixel's coverage and its colour is premultiplied:
the background is composited as ``rgb + (1 - alpha) * background``, which keeps the anti-aliased
silhouette (the masks come from the aliased segmentation pass and stay exact).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np

from intertrack.structures.camera import Camera

__all__ = ["DEFAULT_ROUGHNESS", "GAMMA", "Lighting", "RenderedFrame", "Renderer", "random_background", "srgb_to_linear"]

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

GAMMA = 2.2
"""pyrender's output encoding is ``c ** (1 / GAMMA)``; vertex colours are decoded with its inverse."""
DEFAULT_ROUGHNESS = 0.8
"""Roughness of a mesh given without one (matte)."""


def srgb_to_linear(colors: np.ndarray) -> np.ndarray:
    """(..., 3 or 4) uint8 sRGB colours -> (..., 4) float32 linear RGB in [0, 1] and alpha 1: the
    inverse of pyrender's ``c ** (1 / 2.2)`` output encoding (not the piecewise sRGB curve, which
    pyrender does not apply), so that a colour renders as itself under unit light."""
    c = np.asarray(colors)
    lin = (c[..., :3].astype(np.float32) / 255.0) ** GAMMA
    return np.concatenate([lin, np.ones((*lin.shape[:-1], 1), np.float32)], -1)


@dataclass
class Lighting:
    """A white key light (``direction`` in the camera frame, pointing from the light, and its
    ``intensity``) and white ambient light. A surface of sRGB colour ``v`` lit by ambient ``a`` alone
    renders as ``v * a ** (1 / 2.2)``; one facing the key light gains ``0.96 / pi * intensity`` on
    ``a`` (pyrender's Lambert term, about 0.31 x intensity)."""

    direction: np.ndarray
    intensity: float = 2.5
    ambient: float = 0.35

    @classmethod
    def random(cls, rng: np.random.Generator) -> Lighting:
        """A key light from above-front and dimmer ambient: a surface facing the light gets 0.65-1.6
        times unit light, one facing away 0.2-0.5 times."""
        d = np.array([rng.uniform(-1, 1), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0)])  # from above-front
        return cls(d / np.linalg.norm(d), float(rng.uniform(1.5, 3.5)), float(rng.uniform(0.2, 0.5)))

    @classmethod
    def neutral(cls) -> Lighting:
        """Unit white ambient light and no key light: every sRGB colour renders as itself."""
        return cls(np.array([0.0, 0.0, 1.0]), intensity=0.0, ambient=1.0)

    def rotated(self, R: np.ndarray) -> Lighting:
        """The same light seen from a camera whose frame is ``R`` (3, 3) times this one's
        (``R = R_cam2_from_world @ R_cam1_from_world.T``: a light fixed in the world)."""
        return dataclasses.replace(self, direction=np.asarray(R) @ np.asarray(self.direction, float))


@dataclass
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = background
    human_mask: np.ndarray  # (H, W) bool, visible
    object_mask: np.ndarray  # visible
    object_full_mask: np.ndarray  # unoccluded


def random_background(rng: np.random.Generator, h: int, w: int, *, plain: bool = False) -> np.ndarray:
    """A plain colour or a smooth random texture (low-frequency noise in colour)."""
    base = rng.integers(30, 220, 3)
    if plain:
        return np.broadcast_to(base.astype(np.uint8), (h, w, 3)).copy()
    grid = rng.normal(0, 25, size=(6, 8, 3))
    from PIL import Image

    big = np.asarray(Image.fromarray(np.clip(grid + 128, 0, 255).astype(np.uint8)).resize((w, h), Image.BICUBIC)).astype(float)
    grey = np.full(3, base.mean())
    img = 0.5 * (base + grey) + (big - 128) + rng.normal(0, 5, size=(h, w, 3))  # muted colours
    return np.clip(img, 0, 255).astype(np.uint8)


def _use_framebuffers(renderer) -> None:
    """Make ``renderer`` (a ``pyrender.OffscreenRenderer``) draw into pyrender's own framebuffers
    (4x multisampled RGBA colour), as it does on EGL. Its OSMesa platform reports no framebuffer
    support, so pyrender draws into OSMesa's window buffer: one sample per pixel, read back as RGB
    without alpha. Mesa's OSMesa (a GL 3.3 core context) has framebuffers."""
    platform = renderer._platform
    if not platform.supports_framebuffers():
        platform.supports_framebuffers = lambda: True


class Renderer:
    """Renders a human mesh and an object mesh seen by ``camera``: an anti-aliased colour pass
    (composited over the background by its coverage), and single-sample segmentation passes for
    the visible masks, the depth and the unoccluded object mask."""

    def __init__(self, camera: Camera, *, znear: float = 0.05, zfar: float = 30.0):
        import pyrender

        self.camera = camera
        K = camera.K
        self._pr = pyrender
        self._renderer = pyrender.OffscreenRenderer(camera.width, camera.height)
        _use_framebuffers(self._renderer)
        # OpenCV puts pixel i's centre at coordinate i, OpenGL at i + 0.5: shift the principal point
        self._cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=znear, zfar=zfar)
        self._materials: dict[float, object] = {}

    def close(self) -> None:
        self._renderer.delete()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _material(self, roughness: float):
        """The non-metallic material of ``roughness`` (white base colour: the vertex colours multiply
        the shading), made once and reused."""
        key = round(float(roughness), 4)
        if key not in self._materials:
            self._materials[key] = self._pr.MetallicRoughnessMaterial(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=key, alphaMode="OPAQUE")
        return self._materials[key]

    def _primitives(self, vertices, faces, colors, roughness: float | np.ndarray = DEFAULT_ROUGHNESS) -> list:
        """Flat-shaded pyrender primitives with linear vertex colours, one per roughness (of each
        face's first vertex). (``Mesh.from_trimesh`` with a material would drop the vertex colours.)"""
        f = np.asarray(faces)
        v = np.asarray(vertices, np.float32)[f]  # (F, 3, 3)
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        lin = srgb_to_linear(colors)[f]  # (F, 3, 4)
        rough = np.broadcast_to(np.asarray(roughness, np.float64), (len(vertices),))[f[:, 0]]
        prims = []
        for r in np.unique(rough):
            sel = rough == r
            prims.append(self._pr.Primitive(positions=v[sel].reshape(-1, 3), normals=np.repeat(n[sel], 3, axis=0),
                                            color_0=lin[sel].reshape(-1, 4), material=self._material(r)))  # fmt: skip
        return prims

    def _silhouette(self, vertices, faces):
        """The mesh's triangles alone (positions), for the segmentation passes."""
        positions = np.asarray(vertices, np.float32)[np.asarray(faces)].reshape(-1, 3)
        return self._pr.Mesh([self._pr.Primitive(positions=positions, material=self._material(DEFAULT_ROUGHNESS))])

    def render(
        self,
        human: tuple[np.ndarray, ...],
        obj: tuple[np.ndarray, ...],
        *,
        lighting: Lighting,
        background: np.ndarray | None = None,
    ) -> RenderedFrame:
        """``human`` / ``obj``: (vertices (V, 3) camera frame, faces (F, 3), sRGB vertex colours (V, 3 or 4)
        uint8[, roughness: one, or (V,) per vertex; default :data:`DEFAULT_ROUGHNESS`]). ``background``:
        (H, W, 3) uint8, composited behind with the anti-aliased coverage (black if None).

        Each pass draws one mesh node (pyrender orders equally distant nodes by a set, so two nodes
        would be drawn in a varying order, and where the surfaces meet at equal depth the winner
        would vary): the colour pass one mesh of the object's then the human's primitives, the human
        and the object alone in the segmentation passes, whose depths decide the visible masks, the
        object winning ties as in the colour pass. Same input, same bytes."""
        pr = self._pr
        scene = pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=[lighting.ambient] * 3)
        scene.add(pr.Mesh(self._primitives(*obj) + self._primitives(*human)))
        scene.add(self._cam, pose=_GL_FROM_CV)
        # a directional light shining along ``direction`` (camera frame -> GL frame)
        d = -np.asarray(lighting.direction, float)
        z = -(np.diag([1.0, -1.0, -1.0]) @ d)
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0, 0])
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        scene.add(pr.DirectionalLight(intensity=lighting.intensity), pose=pose)
        color, _ = self._renderer.render(scene, flags=pr.RenderFlags.RGBA)  # 4x MSAA: alpha = coverage
        # masks and depth from single-sample segmentation passes (pixel centres, as the GT projects)
        seg_scene = pr.Scene()
        hn = seg_scene.add(self._silhouette(*human[:2]))
        on = seg_scene.add(self._silhouette(*obj[:2]))
        seg_scene.add(self._cam, pose=_GL_FROM_CV)
        seg_h, depth_h = self._renderer.render(seg_scene, flags=pr.RenderFlags.SEG, seg_node_map={hn: (255, 0, 0)})
        seg_o, depth_o = self._renderer.render(seg_scene, flags=pr.RenderFlags.SEG, seg_node_map={on: (0, 255, 0)})
        human_cover, object_full = seg_h[..., 0] > 127, seg_o[..., 1] > 127
        object_mask = object_full & (~human_cover | (depth_o <= depth_h))
        human_mask = human_cover & ~object_mask
        depth = np.where(object_mask, depth_o, np.where(human_mask, depth_h, 0.0))
        rgb = color[..., :3].astype(np.float32)  # premultiplied by the coverage alpha
        if background is not None:
            rgb = rgb + (1.0 - color[..., 3:].astype(np.float32) / 255.0) * background
        return RenderedFrame(
            rgb=np.clip(np.round(rgb), 0, 255).astype(np.uint8),
            depth=depth.astype(np.float32),
            human_mask=human_mask,
            object_mask=object_mask,
            object_full_mask=object_full,
        )
