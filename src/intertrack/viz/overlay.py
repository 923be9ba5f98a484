"""Overlay videos and contact sheets: the tracked body and object drawn over the input frames.

Body and object are rendered together with pyrender (OSMesa, offscreen) through the sequence's
intrinsics K, so they occlude each other correctly; the rendering is then alpha-blended over the
RGB frame (body semi-transparent, object nearly opaque). Object points are splatted as small
camera-facing discs whose size is a fixed number of pixels; a template mesh is shaded like the body.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np
from PIL import Image, ImageDraw
from tqdm import tqdm

from intertrack.data.files import atomic_path
from intertrack.data.result import TrackResult
from intertrack.data.sequence import IntertrackSequence
from intertrack.structures.camera import Camera

__all__ = ["BODY_COLOR", "OBJECT_COLOR", "OverlayRenderer", "write_overlay", "write_overlay_sheet"]

BODY_COLOR = (0.35, 0.62, 1.0)  # light blue
OBJECT_COLOR = (1.0, 0.55, 0.12)  # orange
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_DISC_SIDES = 6
_LABEL_BODY, _LABEL_OBJECT = 0, 1
_OBJECT_LABEL_MIN = 30  # object discs carry vertex colours: label green times G >= 0.30 (77/255)


def _even(x: float) -> int:
    return max(2, 2 * round(x / 2))


def scaled_camera(camera: Camera, max_size: int) -> tuple[np.ndarray, int, int]:
    """K and (width, height) of the camera resized so its longer side is at most ``max_size`` (never
    enlarged), both sides even (yuv420p). Pixel centres stay at integer coordinates (OpenCV)."""
    s = min(1.0, max_size / max(camera.width, camera.height))
    w, h = _even(camera.width * s), _even(camera.height * s)
    sx, sy = w / camera.width, h / camera.height
    K = np.array(camera.K, dtype=float)
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K, w, h


def _discs(points: np.ndarray, radius_px: float, fx: float, depth_range: tuple[float, float]):
    """Camera-facing fans of ``_DISC_SIDES`` triangles at ``points`` (N, 3), ``radius_px`` pixels wide at
    their depth; colours darken with depth over ``depth_range`` so the shape reads in 3D."""
    p = points[points[:, 2] > 1e-3]
    n = len(p)
    ang = np.linspace(0, 2 * np.pi, _DISC_SIDES, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)  # (S, 3)
    r = radius_px * p[:, 2] / fx  # metres per disc
    verts = np.concatenate([p[:, None], p[:, None] + r[:, None, None] * ring[None]], 1)  # (n, S+1, 3)
    k = np.arange(_DISC_SIDES)
    fan = np.stack([np.zeros_like(k), 1 + k, 1 + (k + 1) % _DISC_SIDES], 1)  # (S, 3)
    faces = (fan[None] + (_DISC_SIDES + 1) * np.arange(n)[:, None, None]).reshape(-1, 3)
    z0, z1 = depth_range
    shade = 1.0 - 0.45 * np.clip((p[:, 2] - z0) / max(z1 - z0, 1e-6), 0, 1)
    col = np.clip(np.asarray(OBJECT_COLOR)[None] * shade[:, None], 0, 1)
    colors = np.repeat(np.concatenate([col, np.ones((n, 1))], 1)[:, None], _DISC_SIDES + 1, 1)
    normals = np.broadcast_to(np.array([0.0, 0.0, -1.0]), verts.shape)  # towards the camera
    return verts.reshape(-1, 3), faces, normals.reshape(-1, 3), colors.reshape(-1, 4)


class OverlayRenderer:
    """Renders one result frame over one RGB frame. ``max_size``: longer output side in pixels."""

    def __init__(self, camera: Camera, *, max_size: int = 640, body_alpha: float = 0.6,
                 object_alpha: float = 0.85, point_radius_px: float | None = None):  # fmt: skip
        import pyrender

        self._pr = pyrender
        self.K, self.width, self.height = scaled_camera(camera, max_size)
        self.body_alpha, self.object_alpha = body_alpha, object_alpha
        self.point_radius_px = point_radius_px or max(1.2, max(self.width, self.height) / 320)
        self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        self._label_materials = {_LABEL_BODY: self._material((1.0, 0.0, 0.0)), _LABEL_OBJECT: self._material((0.0, 1.0, 0.0))}
        K = self.K  # OpenGL pixel centres sit at i + 0.5
        self._cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.02, zfar=100.0)
        self._light_pose = _GL_FROM_CV.copy()
        c, s = np.cos(np.radians(25)), np.sin(np.radians(25))  # a headlight tilted down from above
        self._light_pose[:3, :3] = self._light_pose[:3, :3] @ np.array([[1, 0, 0], [0, c, s], [0, -s, c]])

    def close(self) -> None:
        self._renderer.delete()

    def __enter__(self) -> OverlayRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _material(self, color):
        return self._pr.MetallicRoughnessMaterial(baseColorFactor=[*color, 1.0], metallicFactor=0.0,
                                                  roughnessFactor=0.7, doubleSided=True)  # fmt: skip

    def _mesh(self, vertices: np.ndarray, faces: np.ndarray, color):
        import trimesh

        tm = trimesh.Trimesh(vertices, faces, process=False)
        return self._pr.Primitive(positions=vertices.astype(np.float32), normals=tm.vertex_normals.astype(np.float32),
                                  indices=faces.astype(np.uint32), material=self._material(color))  # fmt: skip

    def render_layers(self, result: TrackResult, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Colour (H, W, 3) uint8 and the body / object pixel masks (H, W) bool of frame ``i``."""
        pr = self._pr
        scene = pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0.35] * 3)
        scene.add(self._cam, pose=_GL_FROM_CV)
        scene.add(pr.DirectionalLight(intensity=2.5), pose=self._light_pose)
        layers: list = []  # (primitive, flat label material) per drawn mesh
        hv = np.asarray(result.human_vertices[i], dtype=np.float64)
        if len(result.human_faces):
            layers.append((self._mesh(hv, np.asarray(result.human_faces), BODY_COLOR), _LABEL_BODY))
        if result.has_object:
            pts = result.object_points_cam(i).astype(np.float64)
            if result.is_template:
                layers.append((self._mesh(pts, np.asarray(result.object_faces), OBJECT_COLOR), _LABEL_OBJECT))
            else:
                z = np.concatenate([hv[:, 2], pts[:, 2]])
                z = z[z > 1e-3]
                rng = (float(z.min()), float(z.max())) if len(z) else (1.0, 2.0)
                v, f, n, c = _discs(pts, self.point_radius_px, self.K[0, 0], rng)
                if len(f):
                    layers.append((pr.Primitive(positions=v.astype(np.float32), normals=n.astype(np.float32),
                                                indices=f.astype(np.uint32), color_0=c.astype(np.float32),
                                                material=self._material((1.0, 1.0, 1.0))), _LABEL_OBJECT))  # fmt: skip
        if not layers:
            empty = np.zeros((self.height, self.width), bool)
            return np.zeros((self.height, self.width, 3), np.uint8), empty, empty
        for prim, _ in layers:
            scene.add(pr.Mesh([prim]))
        color, _ = self._renderer.render(scene)
        # label pass: the same geometry, unlit, in pure label colours. (RenderFlags.SEG would be the
        # obvious choice, but pyrender culls back faces there whatever the material says.)
        for prim, label in layers:
            prim.material = self._label_materials[label]
        labels, _ = self._renderer.render(scene, flags=pr.RenderFlags.FLAT)
        body = labels[..., 0] > 127
        obj = (labels[..., 1] > _OBJECT_LABEL_MIN) & ~body
        return np.ascontiguousarray(color[..., :3]), body, obj

    def render(self, rgb: np.ndarray, result: TrackResult, i: int) -> np.ndarray:
        """Frame ``i`` of ``result`` blended over ``rgb`` (any size; resized to the output size)."""
        if rgb.shape[:2] != (self.height, self.width):
            rgb = np.asarray(Image.fromarray(rgb).resize((self.width, self.height), Image.BILINEAR))
        color, body, obj = self.render_layers(result, i)
        alpha = np.where(body, self.body_alpha, 0.0) + np.where(obj, self.object_alpha, 0.0)
        out = rgb.astype(np.float32) * (1 - alpha[..., None]) + color.astype(np.float32) * alpha[..., None]
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _frames(seq: IntertrackSequence, result: TrackResult, max_size: int, indices, progress: bool, desc: str):
    result.check_frames(len(seq), str(seq.root))
    with OverlayRenderer(seq.camera, max_size=max_size) as r:
        for i in tqdm(indices, desc=desc, unit="frame", disable=not progress, leave=False):
            yield int(i), r.render(seq.frame(int(i)).rgb, result, int(i))


def write_overlay(seq: IntertrackSequence, result: TrackResult, path: str | os.PathLike, *,
                  fps: float | None = None, max_size: int = 640, quality: float = 8.0,
                  progress: bool = False) -> Path:  # fmt: skip
    """Write an H.264 MP4 (yuv420p, even sizes, longer side at most ``max_size``) of every frame
    with the tracked body and object blended over it; ``fps`` defaults to the sequence's.
    ``quality`` 1-10 (imageio-ffmpeg scale: CRF 51·(1 - q/10); 8 gives CRF 10). Written atomically."""
    import imageio_ffmpeg

    path = Path(path)
    _, w, h = scaled_camera(seq.camera, max_size)
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (w, h), fps=float(fps or seq.meta.fps), codec="libx264", pix_fmt_out="yuv420p",
            quality=quality, macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-f", "mp4", "-movflags", "+faststart"],
        )  # fmt: skip
        writer.send(None)
        try:
            for _, frame in _frames(seq, result, max_size, range(len(seq)), progress, "overlay"):
                writer.send(np.ascontiguousarray(frame))
        finally:
            writer.close()
    return path


def write_overlay_sheet(seq: IntertrackSequence, result: TrackResult, path: str | os.PathLike, *,
                        num: int = 6, columns: int = 3, max_size: int = 400,
                        progress: bool = False) -> Path:  # fmt: skip
    """Write a PNG contact sheet of ``num`` evenly spaced overlay frames (``columns`` per row), each
    labelled with its frame index. Written atomically."""
    path = Path(path)
    idx = np.unique(np.linspace(0, len(seq) - 1, min(num, len(seq))).round().astype(int))
    tiles = [(i, f) for i, f in _frames(seq, result, max_size, idx, progress, "overlay sheet")]
    h, w = tiles[0][1].shape[:2]
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    gap = 2
    sheet = Image.new("RGB", (cols * w + (cols - 1) * gap, rows * h + (rows - 1) * gap), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for k, (i, tile) in enumerate(tiles):
        x, y = (k % cols) * (w + gap), (k // cols) * (h + gap)
        sheet.paste(Image.fromarray(tile), (x, y))
        if h >= 24:
            draw.rectangle((x, y, x + 58, y + 13), fill=(0, 0, 0))
            draw.text((x + 3, y + 1), f"frame {i}", fill=(255, 255, 255))
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG")
    return path
