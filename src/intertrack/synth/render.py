"""Rendering with pyrender on OSMesa (CPU, offline): RGB, depth, visible and full masks, in a room.

Meshes are given in the OpenCV camera frame; pyrender's OpenGL camera looks down -Z with +Y up,
so the camera node carries a 180-degree rotation about X. One render gives colour and depth; a
segmentation pass gives the visible human and object masks; a depth pass of the object alone gives
its unoccluded (full) mask.

Colour: pyrender multiplies its shaded colour by the vertex colour and writes ``c ** (1 / 2.2)``
(no sRGB decode of vertex colours, unlike textures). Vertex colours are sRGB, so they are decoded
with the same 2.2 power (:func:`gamma_to_linear_rgba`): under :meth:`Lighting.neutral` (unit white ambient
light, no key light) a colour ``v`` renders as ``v``. Textures (:class:`~intertrack.synth.shading.SurfaceTexture`)
are decoded by pyrender with the piecewise sRGB curve, so their texels are re-encoded once
(:func:`texture_texels`) to render as themselves too. Materials are non-metallic (skin and cloth
are dielectrics) with a roughness per vertex group. The colour pass is 4x multisampled over a
transparent clear colour, so its alpha is each pixel's coverage and its colour is premultiplied:
the background is composited as ``rgb + (1 - alpha) * background``, which keeps the anti-aliased
silhouette (the masks come from the aliased segmentation pass and stay exact).

Rooms (:mod:`intertrack.synth.room`): the room is static and so is the camera, so it is rendered
once per view (:meth:`Renderer.render_room`: colour with all lights, colour without the first key
light, which pixels show the floor, and the depth of the furniture that can stand in front of the
person) and each frame is depth-composited onto it. Where furniture is nearer than the person or
the object, those pixels leave the visible masks (the full object mask stays the unoccluded
object) and show the furniture. The person and the object throw a contact shadow on the floor: their
mesh projected along the first key light onto the floor plane, rasterised, blurred, blends the lit
floor towards the floor without that light; and a soft ambient-occlusion blob under the parts near
the floor. Shadows never touch the person, the object or the masks.
"""

from __future__ import annotations

import dataclasses
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np

from intertrack.structures.camera import Camera
from intertrack.synth.shading import LightRig, SurfaceTexture

if TYPE_CHECKING:
    from intertrack.synth.room import RoomPart

__all__ = ["DEFAULT_ROUGHNESS", "GAMMA", "SHADOW_MAP_SIZE", "Lighting", "RenderedFrame", "Renderer", "RoomView",
           "gamma_to_linear_rgba", "random_background", "texture_texels"]  # fmt: skip

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

GAMMA = 2.2
"""pyrender's output encoding is ``c ** (1 / GAMMA)``; vertex colours are decoded with its inverse."""
DEFAULT_ROUGHNESS = 0.8
"""Roughness of a mesh given without one (matte)."""
SHADOW_MAP_SIZE = 1024
"""Shadow-map size for :attr:`Lighting.shadows` (pyrender's default 2048 costs more; 512 shows acne)."""
TEXTURE_CACHE = 16
"""Textures kept on the GL context (most recently used); older ones are uploaded again when drawn."""


def gamma_to_linear_rgba(colors: np.ndarray) -> np.ndarray:
    """(..., 3 or 4) uint8 sRGB colours -> (..., 4) float32 linear RGB in [0, 1] and alpha 1: the
    inverse of pyrender's ``c ** (1 / 2.2)`` output encoding (not the piecewise sRGB curve, which
    pyrender does not apply), so that a colour renders as itself under unit light."""
    c = np.asarray(colors)
    lin = (c[..., :3].astype(np.float32) / 255.0) ** GAMMA
    return np.concatenate([lin, np.ones((*lin.shape[:-1], 1), np.float32)], -1)


def _texel_lut() -> np.ndarray:
    """uint8 -> uint8: the texel whose piecewise-sRGB decode (pyrender's shader) is ``(v / 255) ** 2.2``."""
    lin = (np.arange(256) / 255.0) ** GAMMA
    s = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return np.clip(np.round(s * 255.0), 0, 255).astype(np.uint8)


_LUT = _texel_lut()


def texture_texels(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB image -> the texels to upload so that, through pyrender's sRGB decode and
    its ``1 / 2.2`` output power, a texel renders as the image's colour under unit light."""
    return _LUT[np.asarray(image, np.uint8)[..., :3]]


class _Key(NamedTuple):
    direction: np.ndarray  # (3,) camera frame, the way the light travels
    color: np.ndarray  # (3,) linear RGB
    intensity: float


@dataclass
class Lighting:
    """Light seen from one camera: a key light (``direction`` in the camera frame, pointing from the
    light, its ``intensity`` and linear ``color``), up to one more key in ``extra`` (camera frame),
    and ``ambient`` light (a grey level or linear RGB). A surface of sRGB colour ``v`` lit by ambient
    ``a`` alone renders as ``v * a ** (1 / 2.2)``; one facing the key light gains ``0.96 / pi * intensity``
    on ``a`` (pyrender's Lambert term, about 0.31 x intensity). ``shadows``: the first key casts
    shadow maps on the person and the object (:data:`SHADOW_MAP_SIZE`)."""

    direction: np.ndarray
    intensity: float = 2.5
    ambient: float | np.ndarray = 0.35
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    extra: tuple[_Key, ...] = ()
    shadows: bool = False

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

    @classmethod
    def from_rig(cls, rig: LightRig, R_cam_from_world: np.ndarray) -> Lighting:
        """The world-fixed ``rig`` seen from a camera whose rotation is ``R_cam_from_world`` (3, 3):
        its coloured ambient light, its first two key lights and its shadow flag."""
        if not rig.keys:
            raise ValueError("a LightRig needs at least one key light")
        R = np.asarray(R_cam_from_world, float)
        keys = [_Key(R @ np.asarray(k.direction, float), np.asarray(k.color, float), float(k.intensity)) for k in rig.keys[:2]]
        return cls(keys[0].direction, keys[0].intensity, np.asarray(rig.ambient, float), keys[0].color, tuple(keys[1:]),
                   bool(rig.shadows))  # fmt: skip

    @property
    def keys(self) -> list[_Key]:
        """All key lights (camera frame), the first one first."""
        return [_Key(np.asarray(self.direction, float), np.asarray(self.color, float), float(self.intensity)), *self.extra]

    @property
    def ambient_rgb(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.ambient, float), (3,)).copy()

    def rotated(self, R: np.ndarray) -> Lighting:
        """The same light seen from a camera whose frame is ``R`` (3, 3) times this one's
        (``R = R_cam2_from_world @ R_cam1_from_world.T``: a light fixed in the world)."""
        R = np.asarray(R, float)
        return dataclasses.replace(self, direction=R @ np.asarray(self.direction, float),
                                   extra=tuple(k._replace(direction=R @ k.direction) for k in self.extra))  # fmt: skip

    def without_first_key(self) -> Lighting:
        """This light with the first key switched off (what its shadow leaves)."""
        return dataclasses.replace(self, intensity=0.0)


@dataclass
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = background (depth of the visible human/object pixels)
    human_mask: np.ndarray  # (H, W) bool, visible
    object_mask: np.ndarray  # visible
    object_full_mask: np.ndarray  # unoccluded (by the human and by the room)


@dataclass
class RoomView:
    """A room rendered once from a camera (what every frame of that view is composited onto)."""

    rgb: np.ndarray
    """(H, W, 3) float32 sRGB 0-255: the room under all lights."""
    rgb_unlit: np.ndarray
    """(H, W, 3) float32: the room without the first key light (what a shadow of that light leaves)."""
    floor: np.ndarray
    """(H, W) bool: pixels where the visible surface is the floor."""
    occluder_depth: np.ndarray
    """(H, W) float32 metres: depth of the furniture (what can stand in front of the person), 0 = none."""
    floor_point: np.ndarray
    """(3,) a point of the floor plane, camera frame."""
    floor_normal: np.ndarray
    """(3,) the floor's up normal, camera frame."""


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


def _cache_programs(renderer) -> None:
    """Make ``renderer``'s (a ``pyrender.OffscreenRenderer``) shader programs compile once per GL
    context. pyrender keys its program cache on ``OpenGL.contextdata.getContext()``, which on OSMesa
    is a new ctypes pointer object on every call; pointers compare by identity, so the key never
    matches and every primitive of every pass compiled and linked its program anew (26 per frame, a
    third of a frame's render time), keeping each one on the context until it was destroyed. The
    cache belongs to one renderer and so to one context: shader files and defines are a full key."""
    cache = renderer._renderer._program_cache
    if getattr(cache, "_intertrack_keyed", False):
        return
    lookup, clear, programs = cache.get_program, cache.clear, {}

    def get_program(vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
        if key not in programs:
            programs[key] = lookup(vertex_shader, fragment_shader, geometry_shader=geometry_shader, defines=defines)
        return programs[key]

    def clear_all():
        programs.clear()
        clear()

    cache.get_program, cache.clear, cache._intertrack_keyed = get_program, clear_all, True


def _set_shadow_map_size(size: int) -> None:
    """pyrender reads its shadow-map size from two module constants (the light's texture and the
    renderer's viewport): set both, before the first shadowed render."""
    import pyrender.light
    import pyrender.renderer

    pyrender.light.SHADOW_TEX_SZ = size
    pyrender.renderer.SHADOW_TEX_SZ = size


def _light_pose(direction: np.ndarray) -> np.ndarray:
    """Scene pose of a pyrender directional light shining along ``direction`` (the way the light
    travels, OpenCV camera frame, which is the scene's frame here): pyrender's light shines along its
    pose's -z."""
    z = -np.asarray(direction, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0, 0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    return pose


def _mesh_parts(mesh: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float | np.ndarray, SurfaceTexture | None]:
    """(vertices, faces, colours[, roughness[, texture]]) with the defaults filled in."""
    v, f, c = mesh[:3]
    rough = mesh[3] if len(mesh) > 3 and mesh[3] is not None else DEFAULT_ROUGHNESS
    tex = mesh[4] if len(mesh) > 4 else None
    return v, f, c, rough, tex


class Renderer:
    """Renders a human mesh and an object mesh seen by ``camera``: an anti-aliased colour pass
    (composited over the background or a :class:`RoomView` by its coverage), and single-sample
    segmentation passes for the visible masks, the depth and the unoccluded object mask."""

    def __init__(self, camera: Camera, *, znear: float = 0.05, zfar: float = 30.0):
        import pyrender

        self.camera = camera
        K = camera.K
        self._pr = pyrender
        _set_shadow_map_size(SHADOW_MAP_SIZE)
        self._renderer = pyrender.OffscreenRenderer(camera.width, camera.height)
        _use_framebuffers(self._renderer)
        _cache_programs(self._renderer)
        # OpenCV puts pixel i's centre at coordinate i, OpenGL at i + 0.5: shift the principal point
        self._cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=znear, zfar=zfar)
        self._materials: dict[tuple, object] = {}
        # id(SurfaceTexture) -> (the texture, pyrender.Texture, {roughness: material}); most recent last
        self._textures: OrderedDict[int, tuple] = OrderedDict()
        self._keep: tuple[tuple, object] | None = None  # (the materials it holds, the keep-alive mesh)
        self._room: tuple | None = None  # a moving camera's room: (its parts, its meshes), built once

    def close(self) -> None:
        self._renderer.delete()

    def reset(self) -> None:
        """Start afresh: destroy the GL context and make a new one. Textures and the keep-alive mesh
        belonged to the old context and go with it. (Not needed to bound memory: with the programs
        compiled once, :func:`_cache_programs`, a context's memory stays flat over any number of frames.)"""
        self._renderer.delete()
        self._renderer = self._pr.OffscreenRenderer(self.camera.width, self.camera.height)
        _use_framebuffers(self._renderer)
        _cache_programs(self._renderer)
        self._textures.clear()
        self._keep = None
        self._room = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- materials and primitives
    def _material(self, roughness: float, double_sided: bool = False):
        """The non-metallic material of ``roughness`` (white base colour: the vertex colours multiply
        the shading), made once and reused."""
        key = (round(float(roughness), 4), bool(double_sided))
        if key not in self._materials:
            self._materials[key] = self._pr.MetallicRoughnessMaterial(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=key[0], alphaMode="OPAQUE",
                doubleSided=key[1])  # fmt: skip
        return self._materials[key]

    def _texture_material(self, texture: SurfaceTexture, roughness: float, double_sided: bool = False):
        """The material drawing ``texture`` at ``roughness``: one pyrender Texture per SurfaceTexture
        object (uploaded once while it stays in use), one material per roughness."""
        key = id(texture)
        entry = self._textures.get(key)
        if entry is None or entry[0] is not texture:
            # RGBA (opaque): 4-byte texels keep every row aligned (pyrender uploads with GL's default
            # 4-byte unpack alignment, so RGB rows of a width not divisible by 4 would be read askew)
            texels = texture_texels(texture.image)
            rgba = np.concatenate([texels, np.full((*texels.shape[:2], 1), 255, np.uint8)], -1)
            tex = self._pr.Texture(source=rgba, source_channels="RGBA", sampler=self._pr.Sampler())
            entry = (texture, tex, {})
            self._textures[key] = entry
            while len(self._textures) > TEXTURE_CACHE:
                self._textures.popitem(last=False)
        self._textures.move_to_end(key)
        mats = entry[2]
        mkey = (round(float(roughness), 4), bool(double_sided))
        if mkey not in mats:
            mats[mkey] = self._pr.MetallicRoughnessMaterial(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=entry[1], metallicFactor=0.0,
                roughnessFactor=mkey[0], alphaMode="OPAQUE", doubleSided=mkey[1])  # fmt: skip
        return mats[mkey]

    def _keep_alive(self):
        """A mesh of degenerate triangles carrying every cached texture material: added to each scene
        (and left out of the segmentation maps) so that pyrender keeps the textures on the context
        between frames instead of deleting and uploading them again (+30 ms each). The same mesh
        object while the cache holds the same materials, so that it stays on the context too."""
        mats = tuple(m for _, _, ms in self._textures.values() for m in ms.values())
        if not mats:
            return None
        if self._keep is None or len(self._keep[0]) != len(mats) or any(a is not b for a, b in zip(self._keep[0], mats, strict=True)):
            prims = [self._pr.Primitive(positions=np.zeros((3, 3), np.float32), normals=np.tile([0, 0, 1.0], (3, 1)),
                                        texcoord_0=np.zeros((3, 2), np.float32), material=m) for m in mats]  # fmt: skip
            self._keep = (mats, self._pr.Mesh(prims))
        return self._keep[1]

    def _primitives(self, vertices, faces, colors, roughness: float | np.ndarray = DEFAULT_ROUGHNESS,
                    texture=None, *, double_sided: bool = False) -> list:  # fmt: skip
        """Flat-shaded pyrender primitives with linear vertex colours, one per roughness (of each face's
        first vertex). ``texture``: a :class:`SurfaceTexture` on all faces (the vertex colours multiply
        it; ``colors`` may then be None), or a sequence of them each on its ``faces`` (a model's
        textured parts: there the texture replaces the vertex colours, which draw the other faces).
        (``Mesh.from_trimesh`` with a material would drop the vertex colours.)"""
        if texture is not None and not isinstance(texture, SurfaceTexture):
            f = np.asarray(faces)
            rest = np.ones(len(f), bool)
            prims = []
            for t in texture:
                if t.faces is None:
                    raise ValueError("a texture in a sequence of part textures needs its faces")
                rest[t.faces] = False
                # the same texture object every frame, so that it stays uploaded (its uv are its faces')
                prims += self._primitives(vertices, f[t.faces], None, roughness, t, double_sided=double_sided)
            if rest.any():
                prims += self._primitives(vertices, f[rest], colors, roughness, double_sided=double_sided)
            return prims
        f = np.asarray(faces)
        v = np.asarray(vertices, np.float32)[f]  # (F, 3, 3)
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        lin = gamma_to_linear_rgba(colors)[f] if colors is not None else None  # (F, 3, 4)
        if texture is not None:
            uv = np.asarray(texture.uv, np.float32)
            if uv.shape != (len(f), 3, 2):
                raise ValueError(f"texture uv must be (F, 3, 2) = ({len(f)}, 3, 2), got {uv.shape}")
        rough = np.broadcast_to(np.asarray(roughness, np.float64), (len(vertices),))[f[:, 0]]
        prims = []
        for r in np.unique(rough):
            sel = rough == r
            kw = {}
            if lin is not None:
                kw["color_0"] = lin[sel].reshape(-1, 4)
            if texture is not None:
                kw["texcoord_0"] = uv[sel].reshape(-1, 2)
                mat = self._texture_material(texture, r, double_sided)
            else:
                mat = self._material(r, double_sided)
            prims.append(self._pr.Primitive(positions=v[sel].reshape(-1, 3), normals=np.repeat(n[sel], 3, axis=0),
                                            material=mat, **kw))  # fmt: skip
        return prims

    def _silhouette(self, vertices, faces, *, both_sides: bool = False):
        """The mesh's triangles alone (positions), for the segmentation passes (which cull back faces:
        ``both_sides`` adds each triangle reversed, for meshes without a consistent winding)."""
        f = np.asarray(faces)
        if both_sides:
            f = np.concatenate([f, f[:, ::-1]])
        positions = np.asarray(vertices, np.float32)[f].reshape(-1, 3)
        return self._pr.Mesh([self._pr.Primitive(positions=positions, material=self._material(DEFAULT_ROUGHNESS))])

    def _add_lights(self, scene, lighting: Lighting) -> None:
        for k in lighting.keys:
            if k.intensity > 0:
                scene.add(self._pr.DirectionalLight(color=np.asarray(k.color, float), intensity=k.intensity),
                          pose=_light_pose(k.direction))  # fmt: skip

    def _scene(self, mesh, lighting: Lighting, pose: np.ndarray | None = None):
        """A colour-pass scene of one ``mesh`` (a pyrender Mesh, or a list of primitives), placed by
        ``pose`` (4x4, its frame to the camera's; default: it is in the camera frame)."""
        pr = self._pr
        scene = pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=lighting.ambient_rgb)
        scene.add(mesh if isinstance(mesh, pr.Mesh) else pr.Mesh(mesh), pose=pose)
        keep = self._keep_alive()
        if keep is not None:
            scene.add(keep)
        scene.add(self._cam, pose=_GL_FROM_CV)
        self._add_lights(scene, lighting)
        return scene

    def _seg_scene(self):
        scene = self._pr.Scene()
        keep = self._keep_alive()
        if keep is not None:
            scene.add(keep)
        scene.add(self._cam, pose=_GL_FROM_CV)
        return scene

    # ---------------------------------------------------------------- the room, once per view
    def _room_meshes(self, parts: list[RoomPart]) -> tuple:
        """(colour mesh, floor silhouette, the rest's silhouette, the furniture's silhouette; None where
        there are no such parts) of the room ``parts``."""
        prims = []
        for p in parts:
            prims += self._primitives(p.vertices, p.faces, p.colors, p.roughness, p.texture, double_sided=p.double_sided)
        floor_parts = [p for p in parts if p.kind == "floor"]
        rest = [p for p in parts if p.kind != "floor"]
        furniture = [p for p in parts if p.kind == "furniture"]
        return (self._pr.Mesh(prims),  # one mesh for both colour passes (a primitive binds to one mesh)
                self._silhouette(*_concat(floor_parts)) if floor_parts else None,
                self._silhouette(*_concat(rest), both_sides=True) if rest else None,
                self._silhouette(*_concat(furniture), both_sides=True) if furniture else None)  # fmt: skip

    def render_room(self, parts: list[RoomPart], *, lighting: Lighting, floor_point: np.ndarray,
                    floor_normal: np.ndarray, pose: np.ndarray | None = None) -> RoomView:  # fmt: skip
        """Render the room ``parts`` (:class:`~intertrack.synth.room.RoomPart`) for this camera: colour
        under ``lighting`` and without its first key light, the floor's pixels, and the depth of the
        furniture. ``floor_point`` / ``floor_normal``: the floor plane, camera frame.

        Without ``pose`` the parts are in the camera frame (a still camera: rendered once per view;
        the room's textures are not kept). With ``pose`` (4x4, world -> camera, OpenCV axes) they are
        in the world frame, and their meshes are built and their textures uploaded once for as long
        as the same ``parts`` list comes back, so that a camera moving every frame only re-places
        them."""
        pr = self._pr
        cached = set(self._textures)
        if pose is not None and self._room is not None and self._room[0] is parts:
            meshes = self._room[1]
        else:
            meshes = self._room_meshes(parts)
            if pose is not None:
                self._room = (parts, meshes)
        mesh, floor_sil, rest_sil, furniture_sil = meshes
        colors = []
        for light in (lighting, lighting.without_first_key()):
            scene = self._scene(mesh, light, pose)
            color, _ = self._renderer.render(scene, flags=pr.RenderFlags.RGBA)
            colors.append(color[..., :3].astype(np.float32))
        # which pixels show the floor: the floor and everything else in one segmentation pass
        seg = self._seg_scene()
        nodes = {}
        if floor_sil is not None:
            nodes[seg.add(floor_sil, pose=pose)] = (255, 0, 0)
        if rest_sil is not None:
            nodes[seg.add(rest_sil, pose=pose)] = (0, 255, 0)
        h, w = self.camera.height, self.camera.width
        floor = np.zeros((h, w), bool)
        if nodes:
            s, _ = self._renderer.render(seg, flags=pr.RenderFlags.SEG, seg_node_map=nodes)
            floor = s[..., 0] > 127
        occluder = np.zeros((h, w), np.float32)
        if furniture_sil is not None:
            seg = self._seg_scene()
            node = seg.add(furniture_sil, pose=pose)
            _, occluder = self._renderer.render(seg, flags=pr.RenderFlags.SEG, seg_node_map={node: (255, 255, 255)})
        if pose is None:
            for key in set(self._textures) - cached:  # the room's textures are not drawn again: do not keep them
                del self._textures[key]
        return RoomView(colors[0], colors[1], floor, occluder.astype(np.float32), np.asarray(floor_point, float),
                        np.asarray(floor_normal, float) / np.linalg.norm(floor_normal))  # fmt: skip

    # ---------------------------------------------------------------- one frame
    def render(
        self,
        human: tuple,
        obj: tuple,
        *,
        lighting: Lighting,
        background: np.ndarray | None = None,
        room: RoomView | None = None,
    ) -> RenderedFrame:
        """``human`` / ``obj``: (vertices (V, 3) camera frame, faces (F, 3), sRGB vertex colours (V, 3 or 4)
        uint8 or None[, roughness: one, or (V,) per vertex; default :data:`DEFAULT_ROUGHNESS`[, a
        :class:`~intertrack.synth.shading.SurfaceTexture` or None]]). ``background``: (H, W, 3) uint8,
        composited behind with the anti-aliased coverage (black if None); ``room``: a
        :class:`RoomView` of this camera instead (with occlusion by its furniture and floor shadows).

        Each pass draws one mesh node (pyrender orders equally distant nodes by a set, so two nodes
        would be drawn in a varying order, and where the surfaces meet at equal depth the winner
        would vary): the colour pass one mesh of the object's then the human's primitives, the human
        and the object alone in the segmentation passes, whose depths decide the visible masks, the
        object winning ties as in the colour pass. Same input, same bytes."""
        pr = self._pr
        hv, hf, hc, hr, ht = _mesh_parts(human)
        ov, of, oc, orough, ot = _mesh_parts(obj)
        scene = self._scene(self._primitives(ov, of, oc, orough, ot) + self._primitives(hv, hf, hc, hr, ht), lighting)
        flags = pr.RenderFlags.RGBA
        if lighting.shadows and lighting.intensity > 0:
            flags |= pr.RenderFlags.SHADOWS_DIRECTIONAL
        color, depth_c = self._renderer.render(scene, flags=flags)  # 4x MSAA: alpha = coverage
        # masks and depth from single-sample segmentation passes (pixel centres, as the GT projects)
        seg_scene = self._seg_scene()
        hn = seg_scene.add(self._silhouette(hv, hf))
        on = seg_scene.add(self._silhouette(ov, of))
        seg_h, depth_h = self._renderer.render(seg_scene, flags=pr.RenderFlags.SEG, seg_node_map={hn: (255, 0, 0)})
        seg_o, depth_o = self._renderer.render(seg_scene, flags=pr.RenderFlags.SEG, seg_node_map={on: (0, 255, 0)})
        human_cover, object_full = seg_h[..., 0] > 127, seg_o[..., 1] > 127
        object_front = object_full & (~human_cover | (depth_o <= depth_h))  # the object where it hides the human
        object_mask, human_mask = object_front, human_cover & ~object_front
        rgb = color[..., :3].astype(np.float32)  # premultiplied by the coverage alpha
        alpha = color[..., 3:].astype(np.float32) / 255.0
        if room is not None:
            occ = room.occluder_depth
            has = occ > 0
            object_mask = object_mask & ~(has & (occ < depth_o))
            human_mask = human_mask & ~(has & (occ < depth_h))
            back = self._room_with_shadows(room, lighting, (hv, hf), (ov, of))
            in_front = has & ((depth_c <= 0) | (occ < depth_c))  # furniture nearer than the foreground
            rgb = np.where(in_front[..., None], back, rgb + (1.0 - alpha) * back)
        elif background is not None:
            rgb = rgb + (1.0 - alpha) * background
        depth = np.where(object_mask, depth_o, np.where(human_mask, depth_h, 0.0))
        return RenderedFrame(
            rgb=np.clip(np.round(rgb), 0, 255).astype(np.uint8),
            depth=depth.astype(np.float32),
            human_mask=human_mask,
            object_mask=object_mask,
            object_full_mask=object_full,
        )

    def _room_with_shadows(self, room: RoomView, lighting: Lighting, *meshes: tuple) -> np.ndarray:
        """The room's colour with this frame's floor shadows: the meshes projected along the first key
        light onto the floor plane (where that light is blocked, the floor shows ``rgb_unlit``) and an
        ambient-occlusion blob under what is near the floor (darker)."""
        n, p0 = room.floor_normal, room.floor_point
        pts = np.concatenate([np.asarray(m[0], np.float64) for m in meshes])
        offsets = np.cumsum([0, *[len(m[0]) for m in meshes[:-1]]])
        faces = np.concatenate([np.asarray(m[1]) + off for m, off in zip(meshes, offsets, strict=True)])
        height = (pts - p0) @ n  # above the floor
        K, (h, w) = self.camera.K, (self.camera.height, self.camera.width)
        z_mid = float(np.median(pts[:, 2]))
        px_per_m = K[0, 0] / max(z_mid, 0.3)
        shadow = np.zeros((h, w), np.float32)
        d = np.asarray(lighting.direction, float)
        if lighting.intensity > 0 and d @ n < -0.15:  # the key light comes from above
            proj = pts - np.outer(height, d / (d @ n))  # along the light onto the floor
            proj = proj + 0.002 * n  # a hair above the floor, for the depth test below
            seg = self._seg_scene()
            node = seg.add(self._silhouette(proj, faces, both_sides=True))
            s, _ = self._renderer.render(seg, flags=self._pr.RenderFlags.SEG, seg_node_map={node: (255, 0, 0)})
            hit = (s[..., 0] > 127) & room.floor
            # penumbra grows with the distance to the caster: one blur at a typical contact width
            sigma = max(0.6, 0.025 * px_per_m)
            shadow = gaussian_blur_support(hit.astype(np.float32), sigma) * room.floor
        # ambient occlusion: the parts within 12 cm of the floor, straight down, soft
        ao = np.zeros((h, w), np.float32)
        near = height < 0.12
        if near.any():
            q = pts[near] - np.outer(height[near], n)
            z = q[:, 2]
            ok = z > 0.05
            uv = (q[ok] @ K.T)[:, :2] / z[ok, None]
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            wgt = (1.0 - height[near][ok] / 0.12)[inside]
            np.add.at(ao, (v[inside], u[inside]), wgt.astype(np.float32))
            ao = gaussian_blur_support(ao, max(1.0, 0.05 * px_per_m))
            ao = np.clip(ao / max(ao.max(), 1e-6), 0, 1) * room.floor
        # compose only inside the box of the shadowed pixels (outside it the result is ``lit`` exactly)
        lit, unlit = room.rgb, room.rgb_unlit
        out = np.array(lit, dtype=np.result_type(lit, unlit, np.float32), copy=True)
        box = _support_box(np.maximum(shadow, ao), 0)
        if box is not None:
            sl = (slice(box[0], box[1]), slice(box[2], box[3]))
            lb, sb = lit[sl], shadow[sl][..., None]
            out[sl] = (lb + sb * (unlit[sl] - lb)) * (1.0 - 0.35 * ao[sl][..., None])
        return out


def _support_box(img: np.ndarray, pad: int) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1): the box of the non-zero pixels of ``img`` (H, W) grown by ``pad`` and clipped
    to the image, or None when it has none."""
    rows = np.flatnonzero(img.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(img[rows[0] : rows[-1] + 1].any(axis=0))
    h, w = img.shape
    return max(int(rows[0]) - pad, 0), min(int(rows[-1]) + pad + 1, h), max(int(cols[0]) - pad, 0), min(int(cols[-1]) + pad + 1, w)


def gaussian_blur_support(img: np.ndarray, sigma: float, truncate: float = 4.0) -> np.ndarray:
    """``scipy.ndimage.gaussian_filter(img, sigma, truncate=truncate)`` of a (H, W) image that is
    zero outside a small region (a floor shadow), computed on that region grown by twice the
    kernel's radius: the same values to the bit (the kernel never reaches the region's edge, and
    where the region meets the image's border that border reflects as before), at the region's
    cost instead of the frame's."""
    from scipy import ndimage

    box = _support_box(img, 2 * int(truncate * float(sigma) + 0.5) + 1)
    out = np.zeros_like(img)
    if box is not None:
        y0, y1, x0, x1 = box
        out[y0:y1, x0:x1] = ndimage.gaussian_filter(img[y0:y1, x0:x1], sigma, truncate=truncate)
    return out


def _concat(parts: list) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of several room parts as one mesh."""
    vs, fs, off = [], [], 0
    for p in parts:
        vs.append(np.asarray(p.vertices, np.float32))
        fs.append(np.asarray(p.faces) + off)
        off += len(p.vertices)
    return np.concatenate(vs), np.concatenate(fs)
