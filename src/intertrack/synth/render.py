"""Rendering with pyrender on OSMesa (CPU, offline): RGB, depth, visible and full masks.

Meshes are given in the OpenCV camera frame; pyrender's OpenGL camera looks down -Z with +Y up,
so the camera node carries a 180-degree rotation about X. One render gives colour and depth; a
segmentation pass gives the visible human and object masks; a depth pass of the object alone gives
its unoccluded (full) mask.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np

from intertrack.structures.camera import Camera

__all__ = ["Lighting", "RenderedFrame", "Renderer", "random_background"]

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Lighting:
    """A key light direction (camera frame, pointing from the light), its intensity, and ambient."""

    direction: np.ndarray
    intensity: float = 3.0
    ambient: float = 0.35

    @classmethod
    def random(cls, rng: np.random.Generator) -> Lighting:
        d = np.array([rng.uniform(-1, 1), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0)])  # from above-front
        return cls(d / np.linalg.norm(d), float(rng.uniform(2.0, 5.0)), float(rng.uniform(0.2, 0.5)))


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


class Renderer:
    """Renders a human mesh and an object mesh seen by ``camera``."""

    def __init__(self, camera: Camera, *, znear: float = 0.05, zfar: float = 30.0):
        import pyrender

        self.camera = camera
        K = camera.K
        self._pr = pyrender
        self._renderer = pyrender.OffscreenRenderer(camera.width, camera.height)
        # OpenCV puts pixel i's centre at coordinate i, OpenGL at i + 0.5: shift the principal point
        self._cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=znear, zfar=zfar)

    def close(self) -> None:
        self._renderer.delete()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _mesh(self, vertices, faces, colors):
        import trimesh

        tm = trimesh.Trimesh(vertices, faces, vertex_colors=colors, process=False)
        return self._pr.Mesh.from_trimesh(tm, smooth=False)

    def render(
        self,
        human: tuple[np.ndarray, np.ndarray, np.ndarray],
        obj: tuple[np.ndarray, np.ndarray, np.ndarray],
        *,
        lighting: Lighting,
        background: np.ndarray | None = None,
    ) -> RenderedFrame:
        """``human`` / ``obj``: (vertices (V, 3) camera frame, faces (F, 3), vertex colours (V, 4) uint8)."""
        pr = self._pr
        scene = pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=[lighting.ambient] * 3)
        hn = scene.add(self._mesh(*human))
        on = scene.add(self._mesh(*obj))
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
        flags = pr.RenderFlags.RGBA
        color, depth = self._renderer.render(scene, flags=flags)
        seg, _ = self._renderer.render(scene, flags=pr.RenderFlags.SEG, seg_node_map={hn: (255, 0, 0), on: (0, 255, 0)})
        hn.mesh.is_visible = False
        full_depth = self._renderer.render(scene, flags=pr.RenderFlags.DEPTH_ONLY)
        rgb = color[..., :3]
        fg = depth > 0
        if background is not None:
            rgb = np.where(fg[..., None], rgb, background)
        return RenderedFrame(
            rgb=np.ascontiguousarray(rgb, dtype=np.uint8),
            depth=depth.astype(np.float32),
            human_mask=seg[..., 0] > 127,
            object_mask=seg[..., 1] > 127,
            object_full_mask=full_depth > 0,
        )
