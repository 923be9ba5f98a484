"""Painted textures for the synthetic person: skin, hair, shirt, trousers or shorts and shoes in
MakeHuman's UV layout, which Anny's ``full`` topology carries.

Anny's full mesh is MakeHuman's base mesh (``anny/data/mpfb2/3dobjs/base.obj``, CC0): its body
quads triangulated, the eyes and tongue kept, 14 quads re-made by Anny's nudity edits. Anny keeps the
texture coordinates of base.obj (``texture_coordinates``, 21,334 ``vt``) and the ``vt`` index of every
triangle corner (``face_texture_coordinate_indices``); every triangle's corners carry the ``vt`` of a
base.obj face on the same vertices (checked in ``tests/test_synth_appearance.py``).

:func:`uv_atlas` rasterises the mesh once per model into texture space: which triangle covers each
texel and the rest-mesh (mean shape, zero pose) point under it. Clothing regions are then decided
per texel by the same rules on the rest mesh as the per-vertex colours of
:func:`intertrack.synth.appearance.body_appearance` (:func:`region_labels`), so their borders are
straight on the body, not the mesh's zig-zag. :func:`paint_body_texture` fills the regions: skin
tone times MakeHuman's skin-detail map (``sss.png``) with lips, nails and eyelids from the MakeHuman
masks; fabric tiles cut from the SweetHome3D furniture catalogs (Reallusion clothing atlases,
BlendSwap and Scopia fabrics) or drawn (stripes, gingham, plaid, heather, twill), hue-shifted, with
fold shading from 3D noise on the rest mesh (continuous across UV seams). Empty texels take the
colour of the nearest covered texel, so filtering does not bleed black into the seams.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from intertrack.body.base import BodyModel
from intertrack.synth.shading import SurfaceTexture

__all__ = [
    "FABRICS",
    "HAIR",
    "LEGS",
    "REALLUSION_ATLASES",
    "SHIRT",
    "SHOES",
    "SKIN",
    "SKIN_TONES",
    "ClothingLayout",
    "UVAtlas",
    "anny_data_dir",
    "body_texture",
    "paint_body_texture",
    "random_skin",
    "region_labels",
    "uv_atlas",
    "vertex_colors",
]  # fmt: skip

SKIN, SHIRT, LEGS, SHOES, HAIR = 0, 1, 2, 3, 4
"""Region labels."""
SKIN_TONES = np.array([[255, 224, 196], [241, 194, 125], [224, 172, 105], [198, 134, 66], [141, 85, 36], [92, 56, 30]])
"""sRGB skin tones the synthetic people are drawn from (light to dark)."""
_EYE, _MOUTH = 1, 2  # parts of the mesh other than the skin (texel ``part``)

SH3D_DIR = Path("/usr/share/sweethome3d/furniture")
_CATALOG_LICENCE = {
    "Reallusion": "CC-BY-3.0-US, (c) 2008-2011 Reallusion",
    "KatorLegaz": "CC-BY-3.0-US, (c) Andrew Kator & Jennifer Legaz",
    "Scopia": "CC-BY-3.0, (c) Scopia Visual Interfaces Systems s.l.",
    "BlendSwap-CC-BY": "CC-BY-3.0",
    "BlendSwap-CC-0": "CC0-1.0",
}

REALLUSION_ATLASES = tuple(f"reallusion/{p}.jpg" for p in (
    "female01/female01_1", "female02/female02_1", "female03/female03_1", "holdingFemale01/Dress04_58",
    "holdingFemale02/Dress03_54", "holdingFemale03/Suit03_12", "holdingMale01/MCasual03_76",
    "lyingDownFemale01/Dress01_46", "lyingDownMale02/Casual02_72", "male01/male01_1", "male02/male02_1",
    "male03/male03_1", "sitFemale01/Casual01_24", "sitFemale02/Casual03_36", "sitFemale03/Career01_4",
    "sitMale01/Suit01_108", "sitMale02/MCasual04_80", "sitMale03/MCasual05_84"))  # fmt: skip
"""Reallusion's 512x512 clothing atlases of the adults (shirt front top left, trousers bottom left,
with baked folds): shirt and trouser fabric is cut from them."""
_ATLAS_CROPS = {SHIRT: (0.62, 0.08, 0.95, 0.42), LEGS: (0.06, 0.62, 0.26, 0.88)}  # (x0, y0, x1, y1) fractions
"""Plain fabric with folds in the atlases: the shirt's back or sleeve (top right), one trouser leg."""
_ATLAS_TILE_M = {SHIRT: (0.14, 0.22), LEGS: (0.12, 0.2)}  # width of a crop on the body

FABRICS: dict[str, tuple[str, str, tuple[int, ...], tuple[float, float]]] = {
    # path in the catalog: (catalog, attribution, regions, tile size on the body in metres)
    "blendswap-cc-0/tableWithTablecloth/red_checked.jpg": ("BlendSwap-CC-0", '"Simple round tables" by sizzler', (SHIRT,), (0.12, 0.25)),
    "blendswap-cc-0/couch2/Fabric_011_COLOR.jpg": ("BlendSwap-CC-0", "couch by Karagez", (SHIRT, LEGS), (0.15, 0.3)),
    "blendswap-cc-0/chairWithCushion/Denim_001_COLOR.jpg": ("BlendSwap-CC-0", "table by MZiemys", (LEGS, SHIRT), (0.10, 0.2)),
    "blendswap-cc-by/plaidChair/cloth-texture-19.jpg": ("BlendSwap-CC-BY", '"plaid chair" by Cezar (Blend Swap 77791)', (SHIRT, LEGS), (0.15, 0.3)),
    "blendswap-cc-by/cornerSofa/Fabric_04.jpg": ("BlendSwap-CC-BY", '"sofa+table+pillow" by nikitron (Blend Swap 6605)', (SHIRT, LEGS), (0.15, 0.3)),
    "blendswap-cc-by/sofa3/dark-brown_leather.jpg": ("BlendSwap-CC-BY", '"sofa e almofadas" (Blend Swap 80671), texture by Emmanuel Puybaret / eTeks', (SHOES,), (0.10, 0.2)),
    "scopia/convertible-sofa-BZ-closed/texturefabric.jpg": ("Scopia", "Scopia", (SHIRT,), (0.2, 0.35)),
    "scopia/ryokanChair/fabricTexture.jpg": ("Scopia", "Scopia", (SHIRT, LEGS), (0.1, 0.2)),
    "scopia/folded_clothes/blue-fabric.jpg": ("Scopia", "Scopia", (SHIRT, LEGS), (0.15, 0.3)),
    "scopia/curtain/beige_pattern.jpg": ("Scopia", "Scopia", (SHIRT, LEGS), (0.15, 0.3)),
    "scopia/hammock/fabricTexture.jpg": ("Scopia", "Scopia", (SHIRT, LEGS), (0.12, 0.25)),
    "scopia/round-carpet/round-carpet-texture.jpg": ("Scopia", "Scopia", (SHIRT,), (0.25, 0.45)),
}  # fmt: skip
"""Fabric and leather textures from the SweetHome3D furniture catalogs that can be tiled on clothes."""

_MAKEHUMAN_CREDIT = "MakeHuman base mesh UVs, skin detail and masks (anny wheel, data/mpfb2), CC0-1.0"
_PALETTE = np.array([
    [20, 20, 22], [235, 235, 230], [120, 120, 124], [30, 40, 70], [60, 80, 120], [150, 30, 40], [90, 100, 60],
    [180, 160, 120], [200, 120, 40], [40, 90, 60], [110, 60, 40], [70, 30, 80], [200, 190, 170], [50, 110, 160],
    [160, 170, 180], [230, 200, 80], [200, 80, 100], [60, 60, 60]], float)  # fmt: skip
"""Common clothing colours (sRGB); mixed with random hues."""
_HAIR = np.array([[25, 20, 18], [50, 35, 25], [90, 60, 35], [150, 110, 65], [200, 170, 120], [120, 115, 110], [70, 40, 25]], float)  # fmt: skip


def anny_data_dir() -> Path:
    import anny

    return Path(anny.__file__).parent / "data"


@dataclass(frozen=True)
class ClothingLayout:
    """Where clothes end, as fractions of the rest body (drawn per person)."""

    sleeve: float = 0.5
    """shirt sleeve: 0 at the shoulder, 1 at the wrist."""
    shorts: bool = False
    """trousers end above the knee instead of at the ankle."""
    hair: float | None = 0.05
    """hairline height above the ``head`` joint in metres (None: bald)."""

    @classmethod
    def random(cls, rng: np.random.Generator) -> ClothingLayout:
        sleeve = float(rng.uniform(0.15, 1.0))
        shorts = bool(rng.random() >= 0.7)
        return cls(sleeve, shorts, float(rng.uniform(-0.02, 0.08)) if rng.random() < 0.85 else None)


def region_labels(points: np.ndarray, joints: dict[str, np.ndarray], layout: ClothingLayout, *,
                  face: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """(N,) uint8 region of each rest-mesh point (N, 3) (canonical frame, Y up, +Z front): the shirt on
    the trunk and the arms out to the sleeve length, trousers or shorts from the waist down, shoes on
    the feet, skin elsewhere; hair above the hairline where ``face`` (N,) (the MakeHuman face mask,
    in [0, 1]) is low (no hair without it)."""
    p = np.asarray(points, np.float64)
    x, y = p[:, 0], p[:, 1]
    pelvis_y, neck_y = joints["pelvis"][1], joints["neck"][1]
    shoulder_x, wrist_x = abs(joints["left_shoulder"][0]), abs(joints["left_wrist"][0])
    arm_limit = shoulder_x + layout.sleeve * (wrist_x - shoulder_x)
    knee_y, ankle_y = joints["left_knee"][1], joints["left_ankle"][1]
    leg_end = knee_y + 0.05 if layout.shorts else ankle_y + 0.05
    out = np.full(len(p), SKIN, np.uint8)
    out[(y > pelvis_y - 0.05) & (y < neck_y + 0.01) & (np.abs(x) < arm_limit)] = SHIRT
    out[(y <= pelvis_y - 0.05) & (y > leg_end)] = LEGS
    out[y < ankle_y + 0.04] = SHOES
    if layout.hair is not None and face is not None:
        head_y = joints["head"][1]
        # the hairline rises towards the face (front, +z) and drops at the back of the neck
        z_rel = p[:, 2] - joints["head"][2]
        line = head_y + layout.hair + np.clip(z_rel, -0.1, 0.1) * 0.9
        out[(y > line) & (face < 0.5) & (y > neck_y + 0.03)] = HAIR
    return out


@dataclass(frozen=True)
class UVAtlas:
    """A model's mesh rasterised into its texture space (image rows top down: row 0 is v = 1)."""

    size: int
    uv: np.ndarray
    """(F, 3, 2) float32 texture coordinates of the face corners."""
    rows: np.ndarray
    """(N,) int32 row of each covered texel."""
    cols: np.ndarray
    """(N,) int32 column."""
    face: np.ndarray
    """(N,) int32 triangle under each covered texel."""
    position: np.ndarray
    """(N, 3) float32 rest-mesh point under each covered texel."""
    part: np.ndarray
    """(N,) uint8: 0 skin/body, 1 eye, 2 tongue."""
    nearest: np.ndarray
    """(size * size,) int32: the covered texel (index into rows/cols) nearest to each texel."""
    joints: dict
    """rest joints by name."""
    metres_per_texel: float
    """median edge length on the body over its length in texels (the UV scale of the trunk)."""
    masks: dict
    """(N,) float32 MakeHuman masks at the covered texels: detail (sss.png, mean 1), lips, nails,
    eyelids, face, ears, mouth."""
    vertex_corner: np.ndarray
    """(F * 3,) int64 vertex of each face corner (to average the texture per vertex)."""
    rest_vertices: np.ndarray
    """(V, 3) float32 rest mesh."""
    texel_vertices: np.ndarray
    """(N, 3) int32 vertices of the triangle under each covered texel."""
    barycentric: np.ndarray
    """(N, 3) float32 barycentric coordinates of the texel in that triangle."""

    @property
    def num_vertices(self) -> int:
        return len(self.rest_vertices)

    def interpolate(self, values: np.ndarray) -> np.ndarray:
        """Per-vertex ``values`` (V, ...) interpolated at the covered texels (N, ...)."""
        v = np.asarray(values)[self.texel_vertices]  # (N, 3, ...)
        b = self.barycentric.reshape(self.barycentric.shape + (1,) * (v.ndim - 2))
        return (v * b).sum(1)


def _parse_obj_groups(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """base.obj: vertex positions (V, 3) and, per group, the vertex ids its faces use."""
    verts, groups, g = [], {}, None
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append(line.split()[1:4])
        elif line.startswith("g "):
            g = line.split()[1]
        elif line.startswith("f "):
            groups.setdefault(g, []).extend(int(c.split("/")[0]) - 1 for c in line.split()[1:])
    return np.asarray(verts, float), {k: np.unique(v) for k, v in groups.items()}


def _model_uv(model: BodyModel) -> np.ndarray:
    """(F, 3, 2) texture coordinates of the model's face corners (Anny full topology)."""
    anny = getattr(model, "anny", None)
    if anny is None or not hasattr(anny, "face_texture_coordinate_indices"):
        raise ValueError("body textures need Anny's full topology (MakeHuman UVs)")
    tc = anny.texture_coordinates.detach().cpu().numpy().astype(np.float32)
    fti = anny.face_texture_coordinate_indices.detach().cpu().numpy()
    if fti.shape != tuple(model.faces.shape):
        raise ValueError(f"texture indices {fti.shape} do not match the faces {tuple(model.faces.shape)}")
    return tc[fti]


def _rasterise(uv: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Texel centres inside each UV triangle: (rows, cols, face, barycentric (N, 3)); a texel inside
    two triangles (none in a valid layout, but at shared edges) keeps the first."""
    px = np.stack([uv[..., 0] * size - 0.5, (1.0 - uv[..., 1]) * size - 0.5], -1).astype(np.float64)  # (F,3,2) col,row
    lo = np.clip(np.floor(px.min(1)), 0, size - 1).astype(np.int64)
    hi = np.clip(np.ceil(px.max(1)), 0, size - 1).astype(np.int64)
    w, h = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    n = w * h
    f = np.repeat(np.arange(len(uv)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    c = lo[f, 0] + k % w[f]
    r = lo[f, 1] + k // w[f]
    a, b, d = px[f, 0], px[f, 1], px[f, 2]
    e0, e1, q = b - a, d - a, np.stack([c, r], -1) - a
    den = e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    l1 = (q[:, 0] * e1[:, 1] - q[:, 1] * e1[:, 0]) / den
    l2 = (e0[:, 0] * q[:, 1] - e0[:, 1] * q[:, 0]) / den
    l0 = 1 - l1 - l2
    eps = -1e-6
    inside = ok & (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    r, c, f, bary = r[inside], c[inside], f[inside], np.stack([l0, l1, l2], -1)[inside]
    flat = r * size + c
    _, first = np.unique(flat, return_index=True)
    return r[first].astype(np.int32), c[first].astype(np.int32), f[first].astype(np.int32), bary[first]


def _load_gray(path: Path, size: int) -> np.ndarray:
    from PIL import Image

    im = Image.open(path).convert("L")
    if im.size != (size, size):
        im = im.resize((size, size), Image.BILINEAR)
    return np.asarray(im, np.float32) / 255.0


@functools.lru_cache(maxsize=4)
def uv_atlas(model: BodyModel, size: int = 1024) -> UVAtlas:
    """The model's mesh rasterised into a ``size`` x ``size`` texture (cached per model and size;
    about a second)."""
    from scipy import ndimage

    uv = _model_uv(model)
    faces = model.faces.detach().cpu().numpy()
    with torch.no_grad():
        out = model(model.rest_params(1))
    v, j = out.vertices[0].detach().cpu().numpy().astype(np.float64), out.joints[0].detach().cpu().numpy()
    joints = {n: j[i].astype(np.float64) for i, n in enumerate(model.joint_names)}
    rows, cols, face, bary = _rasterise(uv, size)
    position = np.einsum("nk,nkd->nd", bary, v[faces[face]]).astype(np.float32)
    # eyes and tongue, from base.obj's groups through Anny's base-mesh vertex indices
    data = anny_data_dir()
    _, groups = _parse_obj_groups(data / "mpfb2" / "3dobjs" / "base.obj")
    base_idx = model.anny.base_mesh_vertex_indices.detach().cpu().numpy()
    vpart = np.zeros(len(v), np.uint8)
    vpart[np.isin(base_idx, np.concatenate([groups.get("helper-l-eye", []), groups.get("helper-r-eye", [])]))] = _EYE
    vpart[np.isin(base_idx, groups.get("helper-tongue", []))] = _MOUTH
    fpart = vpart[faces].max(1)
    covered = np.zeros((size, size), bool)
    covered[rows, cols] = True
    index = np.full((size, size), -1, np.int32)
    index[rows, cols] = np.arange(len(rows), dtype=np.int32)
    _, (nr, nc) = ndimage.distance_transform_edt(~covered, return_indices=True)
    nearest = index[nr, nc].reshape(-1)
    # UV scale on the trunk: 3D edge length over UV edge length
    trunk = (v[faces[:, 0], 1] > joints["pelvis"][1]) & (v[faces[:, 0], 1] < joints["neck"][1]) & (np.abs(v[faces[:, 0], 0]) < 0.15)
    e3 = np.linalg.norm(v[faces[trunk, 1]] - v[faces[trunk, 0]], axis=-1)
    e2 = np.linalg.norm(uv[trunk, 1] - uv[trunk, 0], axis=-1) * size
    mpt = float(np.median(e3 / np.maximum(e2, 1e-9)))
    tex = data / "mpfb2" / "textures"
    full = {"detail": "sss.png", "lips": "mpfb_lips.jpg", "nails": "mpfb_fingernails.jpg", "toenails": "mpfb_toenails.jpg",
            "eyelids": "mpfb_eyelids.jpg", "face": "mpfb_face.jpg", "ears": "mpfb_ears.jpg", "mouth": "mpfb_inside-mouth.jpg"}  # fmt: skip
    masks = {}
    for k, name in full.items():
        m = _load_gray(tex / name, size)[rows, cols]
        masks[k] = (m / max(float(m.mean()), 1e-6)).astype(np.float32) if k == "detail" else m
    masks["nails"] = np.maximum(masks["nails"], masks.pop("toenails"))
    return UVAtlas(size, uv, rows, cols, face, position, fpart[face], nearest, joints, mpt, masks,
                   faces.reshape(-1).astype(np.int64), v.astype(np.float32), faces[face].astype(np.int32),
                   bary.astype(np.float32))  # fmt: skip


# ----------------------------------------------------------------------------------------------
# fabric tiles (float sRGB in [0, 1], (h, w, 3))


@functools.lru_cache(maxsize=64)
def _catalog_image(catalog: str, path: str) -> np.ndarray:
    """A catalog image as read-only float sRGB in [0, 1] (cached)."""
    from intertrack.synth.objects.sweethome3d import read_catalog_image

    a = read_catalog_image(catalog, path).astype(np.float32) / 255.0
    a.setflags(write=False)
    return a


def _resize(a: np.ndarray, w: int, h: int) -> np.ndarray:
    from PIL import Image

    im = Image.fromarray(np.clip(a * 255 + 0.5, 0, 255).astype(np.uint8))
    return np.asarray(im.resize((max(2, w), max(2, h)), Image.BILINEAR), np.float32) / 255.0


def _recolor(a: np.ndarray, rng: np.random.Generator, *, hue: float, sat: tuple[float, float], val: tuple[float, float]) -> np.ndarray:
    """Rotate the hue by up to ``hue`` radians (in YIQ), scale chroma and brightness."""
    m = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    yiq = a @ m.T
    t = rng.uniform(-hue, hue)
    c, s = np.cos(t), np.sin(t)
    k = rng.uniform(*sat)
    iq = yiq[..., 1:] @ np.array([[c, s], [-s, c]]) * k
    out = np.concatenate([yiq[..., :1] * rng.uniform(*val), iq], -1) @ np.linalg.inv(m).T
    return np.clip(out, 0, 1)


def _color(rng: np.random.Generator) -> np.ndarray:
    """A clothing colour (sRGB in [0, 1]): a common one, or a random hue of moderate saturation."""
    if rng.random() < 0.6:
        c = _PALETTE[rng.integers(len(_PALETTE))] * rng.uniform(0.85, 1.1) + rng.normal(0, 8, 3)
    else:
        import colorsys

        c = np.array(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.15, 0.8), rng.uniform(0.2, 0.9))) * 255
    return np.clip(c, 0, 255) / 255.0


def _smooth_noise(rng: np.random.Generator, h: int, w: int, sigma: float) -> np.ndarray:
    from scipy import ndimage

    n = ndimage.gaussian_filter(rng.normal(size=(h, w)), sigma, mode="wrap")
    return n / max(float(n.std()), 1e-9)


def _procedural(rng: np.random.Generator, region: int) -> tuple[np.ndarray, float, str]:
    """A drawn fabric tile of ~128 px: (tile, its size on the body in metres, the kind)."""
    n = 128
    kind = str(rng.choice(["stripes", "gingham", "plaid", "heather", "twill"] if region == SHIRT else
                          ["heather", "twill", "twill", "gingham", "plaid"]))  # fmt: skip
    c1, c2 = _color(rng), _color(rng) if rng.random() < 0.6 else np.array([0.92, 0.92, 0.9])
    yy, xx = np.mgrid[0:n, 0:n]
    if kind == "stripes":
        period = int(rng.choice([8, 16, 32, 64]))
        duty = rng.uniform(0.2, 0.6)
        band = ((yy % period) < duty * period)[..., None]
        tile, size = np.where(band, c2, c1), rng.uniform(0.1, 0.3)
    elif kind == "gingham":
        period = int(rng.choice([8, 16, 32]))
        hb = ((yy % period) < period // 2).astype(float)
        vb = ((xx % period) < period // 2).astype(float)
        a = (0.5 * (hb + vb))[..., None]
        tile, size = c2 * (1 - a) + (c1 * 0.8 + c2 * 0.2) * a, rng.uniform(0.06, 0.2)
        tile = np.where((hb * vb)[..., None] > 0, c1, tile)
    elif kind == "plaid":
        tile = np.broadcast_to(c1, (n, n, 3)).copy()
        for _ in range(int(rng.integers(2, 5))):
            col, width, pos = _color(rng), int(rng.integers(2, 14)), int(rng.integers(0, n))
            alpha = rng.uniform(0.35, 0.8)
            hm = (((yy - pos) % n) < width)[..., None]
            vm = (((xx - pos) % n) < width)[..., None]
            tile = np.where(hm, tile * (1 - alpha) + col * alpha, tile)
            tile = np.where(vm, tile * (1 - alpha) + col * alpha, tile)
        size = rng.uniform(0.12, 0.3)
    elif kind == "heather":
        fine = rng.normal(0, 1, (n, n))
        tile = c1 * (1 + rng.uniform(0.06, 0.15) * fine[..., None]) + 0.05 * (_smooth_noise(rng, n, n, 6.0)[..., None]) * c1
        size = rng.uniform(0.05, 0.12)
    else:  # twill: diagonal weave
        wave = np.sin(2 * np.pi * (xx + yy) / 4.0) + 0.5 * rng.normal(0, 1, (n, n))
        tile = c1 * (1 + rng.uniform(0.04, 0.12) * wave[..., None])
        size = rng.uniform(0.04, 0.1)
    return np.clip(tile, 0, 1), float(size), kind


def _fabric(rng: np.random.Generator, region: int) -> tuple[np.ndarray, float, str]:
    """A fabric tile for ``region``: (tile, size on the body in metres, credit)."""
    u = rng.random()
    if region in _ATLAS_CROPS and u < 0.4:
        path = REALLUSION_ATLASES[rng.integers(len(REALLUSION_ATLASES))]
        img = _catalog_image("Reallusion", path)
        h, w = img.shape[:2]
        x0, y0, x1, y1 = _ATLAS_CROPS[region]
        tile = img[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w)]
        if rng.random() < 0.5:
            tile = _recolor(tile, rng, hue=np.pi, sat=(0.6, 1.3), val=(0.8, 1.15))
        else:
            tile = _recolor(tile, rng, hue=0.1, sat=(0.9, 1.1), val=(0.9, 1.1))
        return tile, float(rng.uniform(*_ATLAS_TILE_M[region])), f"{path} (SweetHome3D furniture catalog Reallusion, {_CATALOG_LICENCE['Reallusion']})"
    if region == SHOES and u < 0.35:
        fabrics = [k for k, v in FABRICS.items() if SHOES in v[2]]
    elif region != SHOES and u < 0.7:
        fabrics = [k for k, v in FABRICS.items() if region in v[2]]
    else:
        fabrics = []
    if fabrics:
        path = fabrics[rng.integers(len(fabrics))]
        catalog, attribution, _, tile_m = FABRICS[path]
        tile = _catalog_image(catalog, path)
        denim = "Denim" in path or "blue-fabric" in path
        tile = _recolor(tile, rng, hue=0.3 if denim else np.pi, sat=(0.5, 1.3), val=(0.7, 1.2))
        return tile, float(rng.uniform(*tile_m)), f"{path}: {attribution} (SweetHome3D furniture catalog {catalog}, {_CATALOG_LICENCE[catalog]})"
    if region == SHOES:
        c = np.array([0.08, 0.07, 0.07]) if rng.random() < 0.4 else _color(rng)
        if rng.random() < 0.25:
            c = np.array([0.9, 0.9, 0.88])
        tile = c * (1 + 0.06 * rng.normal(0, 1, (32, 32, 1)))
        return np.clip(tile, 0, 1), 0.05, "procedural"
    tile, size, kind = _procedural(rng, region)
    return tile, size, f"procedural {kind}"


def _noise3(points: np.ndarray, rng: np.random.Generator, cell: float) -> np.ndarray:
    """Smooth value noise at ``points`` (N, 3) with a random lattice of spacing ``cell`` (about unit
    variance, trilinear)."""
    lo = points.min(0)
    g = (points - lo) / cell
    dims = np.floor(g.max(0)).astype(int) + 2
    lattice = rng.normal(size=tuple(dims))
    i = np.floor(g).astype(int)
    f = g - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(points))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w * lattice[i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz]
    return out * 1.6


def _tile_lookup(tile: np.ndarray, tile_m: float, atlas: UVAtlas, sel: np.ndarray, rng: np.random.Generator, *,
                 mirror: bool = False) -> np.ndarray:  # fmt: skip
    """Colours of the covered texels ``sel`` from ``tile`` repeated every ``tile_m`` metres on the body
    (``mirror``: every other copy flipped, so that a tile that does not wrap shows no seams)."""
    h, w = tile.shape[:2]
    px = max(4, round(tile_m / atlas.metres_per_texel))
    tw, th = px, max(4, round(px * h / w))
    t = _resize(tile, tw, th)
    if mirror:
        t = np.concatenate([t, t[::-1]], 0)
        t = np.concatenate([t, t[:, ::-1]], 1)
    r = (atlas.rows[sel] + rng.integers(t.shape[0])) % t.shape[0]
    c = (atlas.cols[sel] + rng.integers(t.shape[1])) % t.shape[1]
    return t[r, c]


def paint_body_texture(atlas: UVAtlas, rng: np.random.Generator, layout: ClothingLayout, skin: np.ndarray) -> SurfaceTexture:
    """Paint a texture for ``atlas`` (see the module doc): ``skin`` (3,) sRGB 0-255 tone, clothes
    where ``layout`` puts them; credits of every image painted in."""
    S = atlas.size
    m = atlas.masks
    labels = region_labels(atlas.position, atlas.joints, layout, face=np.maximum(m["face"], m["ears"]))
    body = atlas.part == 0
    labels[~body] = SKIN
    credits = [_MAKEHUMAN_CREDIT]
    # skin: tone x detail, with lips, nails and eyelids; a little blotchiness
    tone = (np.asarray(skin, float) / 255.0).astype(np.float32)
    # smooth 3D noise on the rest mesh: skin blotches, two scales of folds, hair
    noise = atlas.interpolate(np.stack([_noise3(atlas.rest_vertices, rng, c) for c in (0.05, 0.06, 0.02, 0.03)], -1).astype(np.float32))
    detail = m["detail"] ** np.float32(rng.uniform(0.4, 0.8))
    blotch = 1 + 0.03 * noise[:, 0]
    col = tone[None] * (detail * blotch)[:, None]
    lip = np.clip(m["lips"], 0, 1)[:, None] * rng.uniform(0.3, 0.6)
    col = col * (1 - lip) + lip * (tone * np.array([0.85, 0.55, 0.55]))
    nail = np.clip(m["nails"], 0, 1)[:, None] * 0.5
    col = col * (1 - nail) + nail * np.minimum(tone * 1.15 + 0.05, 1)
    col *= (1 - 0.25 * np.clip(m["eyelids"], 0, 1))[:, None]
    mouth = np.clip(m["mouth"], 0, 1)[:, None]
    col = col * (1 - mouth) + mouth * np.array([0.45, 0.15, 0.15])
    # eyes: sclera and a dark iris by the chart's position; tongue
    eye = atlas.part == _EYE
    if eye.any():
        col[eye] = np.array([0.85, 0.84, 0.8])
        p = atlas.position[eye]
        for side in (p[:, 0] > 0, p[:, 0] <= 0):
            if side.any():
                q = p[side]
                front = q[:, 2] > np.quantile(q[:, 2], 0.9)
                idx = np.flatnonzero(eye)[np.flatnonzero(side)[front]]
                col[idx] = _HAIR[rng.integers(len(_HAIR))] / 255.0 * 0.8
    col[atlas.part == _MOUTH] = np.array([0.6, 0.3, 0.3])
    # clothes with fold shading from 3D noise on the rest mesh
    folds = 1 + np.float32(rng.uniform(0.03, 0.08)) * noise[:, 1] + 0.04 * noise[:, 2]
    for region in (SHIRT, LEGS, SHOES):
        sel = np.flatnonzero(labels == region)
        if not len(sel):
            continue
        tile, tile_m, credit = _fabric(rng, region)
        credits.append(credit)
        col[sel] = _tile_lookup(tile, tile_m, atlas, sel, rng, mirror=credit.startswith("reallusion/")) * folds[sel, None]
    hair = np.flatnonzero(labels == HAIR)
    if len(hair):
        hc = _HAIR[rng.integers(len(_HAIR))] / 255.0 * rng.uniform(0.85, 1.15)
        streak = _smooth_noise(rng, 32, S // 2, 0.7)[atlas.rows[hair] % 32, atlas.cols[hair] // 2] * 0.1
        col[hair] = hc * (1 + streak + 0.08 * noise[hair, 3])[:, None]
    image = np.round(np.clip(col, 0, 1) * 255).astype(np.uint8)[atlas.nearest].reshape(S, S, 3)
    return SurfaceTexture(atlas.uv, image, tuple(dict.fromkeys(credits)))


def vertex_colors(atlas: UVAtlas, image: np.ndarray, *, blur: int = 16) -> np.ndarray:
    """(V, 3) uint8 per-vertex average of ``image`` (S, S, 3): the texture box-filtered to ``S/blur``
    texels, sampled at each face corner and averaged per vertex."""
    from PIL import Image

    k = max(1, atlas.size // blur)
    small = np.asarray(Image.fromarray(image).resize((k, k), Image.BOX), np.float64)
    uv = atlas.uv.reshape(-1, 2)
    c = np.clip((uv[:, 0] * k).astype(int), 0, k - 1)
    r = np.clip(((1 - uv[:, 1]) * k).astype(int), 0, k - 1)
    acc = np.zeros((atlas.num_vertices, 3))
    np.add.at(acc, atlas.vertex_corner, small[r, c])
    cnt = np.bincount(atlas.vertex_corner, minlength=atlas.num_vertices)[:, None]
    return np.clip(np.round(acc / np.maximum(cnt, 1)), 0, 255).astype(np.uint8)


def random_skin(rng: np.random.Generator) -> np.ndarray:
    """A skin colour (3,) in sRGB 0-255: one of :data:`SKIN_TONES`, brightened or darkened a little."""
    return np.clip(SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.9, 1.05), 0, 255)


def body_texture(model: BodyModel, rng: np.random.Generator, size: int = 1024, *, layout: ClothingLayout | None = None,
                 skin: np.ndarray | None = None) -> SurfaceTexture:  # fmt: skip
    """A painted ``size`` x ``size`` texture for Anny's full topology (``model``): random clothing
    layout and skin tone unless given."""
    atlas = uv_atlas(model, size)
    if layout is None:
        layout = ClothingLayout.random(rng)
    if skin is None:
        skin = random_skin(rng)
    return paint_body_texture(atlas, rng, layout, skin)
