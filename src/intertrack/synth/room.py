"""Rooms around a synthetic interaction: a textured floor, painted walls with skirting boards, a
ceiling, furniture from the SweetHome3D catalogs along the walls and, on a share of views, one piece
between the camera and the person.

The room is fixed in the world (Y up, the floor at ``floor_y``) and shared by every view of an
interaction; an occluder belongs to one view (it stands between that camera and the person). Room
frame: ``a`` points from the interaction towards the cameras' side (the person's front, turned by
up to 15 degrees), ``b`` across; the back wall is behind the person, the side and front walls lie
beyond every place a camera can take (:data:`intertrack.synth.camera.MAX_DISTANCE` within the front
arc), so any number of views fits in the same room and no furniture stands where a camera may be.
Nothing ever intersects the person or the object: every piece's footprint keeps a margin from the
convex hull of all frames' vertices (seen from above).

Assets (all in Debian's ``sweethome3d-furniture``, read from the ``.sh3f`` zips): floor textures
from the model folders (wood, oak, marble, granite, fabric, tatami), laid as planks, tiles or carpet
at real-world scale; furniture models (sofas, shelves, cabinets, plants, lamps, desks ...; never a
category the generator hands to the person, so no test-split instance appears in the background).
Every asset used is listed in :attr:`Room.credits` with its licence and attribution.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from intertrack.ops.rotations import wrap_angle
from intertrack.synth.camera import FRONT_ARC_DEG, MAX_DISTANCE, world_to_camera
from intertrack.synth.objects.sweethome3d import (
    SH3D_DIR,
    CatalogEntry,
    _category_of,
    _extract,
    _parse_properties,
    part_appearance,
    read_catalog_image,
)
from intertrack.synth.shading import SurfaceTexture

__all__ = ["FLOOR_SOURCES", "FurnitureLibrary", "Room", "RoomPart", "build_room", "catalog_licence", "floor_texture",
           "place_occluder"]  # fmt: skip

log = logging.getLogger(__name__)

FLOOR_SOURCES: tuple[tuple[str, str, str], ...] = (
    # (catalog, file inside the .sh3f, how it is laid)
    ("BlendSwap-CC-0", "blendswap-cc-0/upperCabinet/american_oak.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/oakChair/oak.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/table/Wood_013_COLOR.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/wardrobeWithSlidingDoors/wood12.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/bookcase/wood11.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/bedWithTexture/wood10.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/televisionCabinet/wood9.jpg", "planks"),
    ("BlendSwap-CC-0", "blendswap-cc-0/antiqueChair/cherry.jpg", "planks"),
    ("BlendSwap-CC-BY", "blendswap-cc-by/wardrobe/Wood1.jpg", "planks"),
    ("BlendSwap-CC-BY", "blendswap-cc-by/workbench/beech.jpg", "planks"),
    ("BlendSwap-CC-BY", "blendswap-cc-by/plaidChair/pine.jpg", "planks"),
    ("Scopia", "scopia/contemp_living_room/big_brown_wood_tile.jpg", "planks"),
    ("Scopia", "scopia/dining_room/butcherblock_tileable.jpg", "planks"),
    ("Scopia", "scopia/wooden_office_alder_table/alder_tileable.jpg", "planks"),
    ("Scopia", "scopia/round-table/oaktexture.jpg", "planks"),
    ("Scopia", "scopia/captains-bed/woodtexture.jpg", "planks"),
    ("Scopia", "scopia/silla_teca/teca_tileable.jpg", "planks"),
    ("Scopia", "scopia/jacuzzi/paneling-for-interior.jpg", "as-is"),
    ("BlendSwap-CC-0", "blendswap-cc-0/lowerCabinet/marble_14.jpg", "tiles"),
    ("BlendSwap-CC-BY", "blendswap-cc-by/fountain/white-marble.jpg", "tiles"),
    ("Scopia", "scopia/aquarium/granite.jpg", "tiles"),
    ("Scopia", "scopia/bathroom_vanity/marble_public_dom_clair.jpg", "tiles"),
    ("BlendSwap-CC-0", "blendswap-cc-0/couch2/Fabric_011_COLOR.jpg", "carpet"),
    ("BlendSwap-CC-0", "blendswap-cc-0/couch/Plain001.jpg", "carpet"),
    ("BlendSwap-CC-0", "blendswap-cc-0/tatami/tatami.jpg", "carpet"),
    ("BlendSwap-CC-BY", "blendswap-cc-by/cornerSofa/Fabric_04.jpg", "carpet"),
)
"""Floor textures (checked by eye: tileable wood, stone and fabric; no icons, labels or atlases)."""

PAINTS = np.array([[236, 232, 222], [242, 240, 234], [228, 222, 208], [222, 216, 200], [214, 214, 210], [200, 204, 204],
                   [226, 218, 196], [206, 214, 220], [214, 222, 206], [232, 214, 196], [186, 190, 186], [240, 226, 200],
                   [196, 206, 214], [222, 200, 188]])  # fmt: skip
"""Wall paints (sRGB): whites, creams, greys and a few pale tints."""

FURNITURE_CATEGORIES = ("Living room", "Bedroom", "Office", "Kitchen", "Lights")
"""SweetHome3D catalog categories the room furniture comes from."""
EXCLUDED_NAMES = (r"apple imac.*|mixer|coffee machine|small oven|knife stand|range hood|propane stove|suit|broom|"
                  r"electric guitar|desk lamp|little lamp|shopping basket|doll house|rocking horse|baby.*|changing table")
"""Catalog pieces that belong on a table or in a child's room, not along a wall."""
CATEGORY_WORDS = {"chair": r"chair|seat|armchair", "table": r"table|desk", "stool": r"stool|bench", "box": r"box|crate|chest",
                  "monitor": r"tv|monitor|imac|screen|television", "backpack": r"backpack|bag", "suitcase": r"suitcase|case",
                  "trashbin": r"trash|bin", "ball": r"ball", "toolbox": r"tool|box"}  # fmt: skip
"""Words in a catalog name that make a piece look like the sequence's own category (left out of its room)."""
MARGIN = 0.25
"""Clearance (m) between a wall piece's footprint and the interaction's."""
OCCLUDER_MARGIN = 0.15
"""Clearance (m) between an occluder's footprint and the interaction's."""
PX_PER_M = 256
"""Resolution of the floor and wall textures (texels per metre)."""


def catalog_licence(catalog: str) -> str:
    """Licence of a SweetHome3D catalog (Debian's copyright file for sweethome3d-furniture)."""
    if catalog == "BlendSwap-CC-0":
        return "CC0-1.0"
    if catalog in ("KatorLegaz", "Reallusion"):
        return "CC-BY-3.0-US"
    return "CC-BY-3.0"


@functools.lru_cache(maxsize=8)
def _catalog(folder: Path, catalog: str) -> dict[str, str]:
    with zipfile.ZipFile(folder / f"{catalog}.sh3f") as z:
        return _parse_properties(z.read("PluginFurnitureCatalog.properties").decode("latin-1"))


def _prop(props: dict[str, str], i: int, key: str) -> str | None:
    return props.get(f"{key}#{i}")



def texture_credit(catalog: str, member: str, folder: Path = SH3D_DIR) -> dict:
    """Source, licence and attribution of a texture inside a catalog: the creator of the model whose
    folder holds it."""
    props = _catalog(folder, catalog)
    model_dir = member.rsplit("/", 1)[0] + "/"
    creator, name = props.get("provider", ""), ""
    for k, v in props.items():
        if k.startswith("model#") and v.lstrip("/").startswith(model_dir):
            i = k.split("#")[1]
            creator, name = props.get(f"creator#{i}", creator), props.get(f"name#{i}", "")
            break
    lic = catalog_licence(catalog)
    return {"source": f"sweethome3d-furniture:{catalog}/{member}", "licence": lic,
            "attribution": f'texture of "{name}" by {creator} (SweetHome3D catalog {catalog}), {lic}'}  # fmt: skip


# ------------------------------------------------------------------------------------------ textures
def _grain_along_x(img: np.ndarray) -> np.ndarray:
    """The image turned so that its wood grain runs along x (rows)."""
    g = img.astype(np.float32).mean(-1)
    return img if np.abs(np.diff(g, axis=0)).mean() < np.abs(np.diff(g, axis=1)).mean() else np.ascontiguousarray(np.swapaxes(img, 0, 1))


def _resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((max(1, w), max(1, h)), Image.BILINEAR))


def _scaled_source(img: np.ndarray, metres: float) -> np.ndarray:
    """The source image resized so that its width spans ``metres`` at :data:`PX_PER_M`, tiled 3 x 3."""
    h, w = img.shape[:2]
    s = _resize(img, round(metres * PX_PER_M), round(metres * PX_PER_M * h / w))
    return np.tile(s, (3, 3, 1))


def _crop(src: np.ndarray, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    if src.shape[0] < h or src.shape[1] < w:
        reps = (h // src.shape[0] + 1, w // src.shape[1] + 1, 1)
        src = np.tile(src, reps)
    y, x = rng.integers(0, src.shape[0] - h + 1), rng.integers(0, src.shape[1] - w + 1)
    return src[y : y + h, x : x + w]


def _planks(img: np.ndarray, rng: np.random.Generator, size_m: float) -> tuple[np.ndarray, dict]:
    """A seamless ``size_m`` square of floor boards cut from a wood texture: rows of planks of one
    width, random lengths and offsets, a brightness per plank and dark joints."""
    n = round(size_m * PX_PER_M)
    rows = max(2, round(size_m / rng.uniform(0.1, 0.22)))
    src = _scaled_source(_grain_along_x(img), rng.uniform(0.5, 0.9))
    out = np.zeros((n, n, 3), np.float32)
    edges = np.linspace(0, n, rows + 1).round().astype(int)
    length = rng.uniform(0.6, 1.6)
    for r in range(rows):
        y0, y1 = edges[r], edges[r + 1]
        x = int(rng.integers(0, n))
        cuts = [x]
        while cuts[-1] - x < n:
            cuts.append(cuts[-1] + max(16, round(length * PX_PER_M * rng.uniform(0.7, 1.3))))
        cuts[-1] = x + n  # wrap round: the last board ends where the first begins
        for c0, c1 in itertools.pairwise(cuts):
            plank = _crop(src, rng, y1 - y0, c1 - c0).astype(np.float32) * rng.uniform(0.86, 1.12) * rng.uniform(0.97, 1.03, 3)
            plank[:, :1] *= 0.55  # the joint at the board's end
            cols = np.arange(c0, c1) % n
            out[y0:y1, cols] = plank
        out[y0] *= 0.6  # the joint along the row
    return np.clip(out, 0, 255).astype(np.uint8), {"boards_per_m": rows / size_m, "board_length_m": round(length, 3)}


def _tiles(img: np.ndarray, rng: np.random.Generator, size_m: float) -> tuple[np.ndarray, dict]:
    """A seamless square of stone tiles with grout lines, each tile a random crop of the texture."""
    tile = float(rng.choice([0.3, 0.4, 0.5, 0.6]))
    k = max(1, round(size_m / tile))
    n = round(size_m * PX_PER_M)
    edges = np.linspace(0, n, k + 1).round().astype(int)
    src = _scaled_source(img, rng.uniform(0.5, 1.0))
    grout = np.array([200, 196, 188]) if rng.random() < 0.6 else np.array([96, 92, 88])
    out = np.zeros((n, n, 3), np.float32)
    for i in range(k):
        for j in range(k):
            y0, y1, x0, x1 = edges[i], edges[i + 1], edges[j], edges[j + 1]
            out[y0:y1, x0:x1] = _crop(src, rng, y1 - y0, x1 - x0) * rng.uniform(0.95, 1.05)
    g = max(1, round(0.004 * PX_PER_M))
    for e in edges[:-1]:
        out[e : e + g] = grout
        out[:, e : e + g] = grout
    return np.clip(out, 0, 255).astype(np.uint8), {"tile_m": tile}


def _carpet(img: np.ndarray, rng: np.random.Generator, size_m: float) -> tuple[np.ndarray, dict]:
    """The fabric texture repeated every 0.3-0.8 m, with a faint low-frequency mottle."""
    n = round(size_m * PX_PER_M)
    rep = size_m / max(1, round(size_m / rng.uniform(0.3, 0.8)))
    src = _resize(img, round(rep * PX_PER_M), round(rep * PX_PER_M))
    out = np.tile(src, (n // src.shape[0] + 1, n // src.shape[1] + 1, 1))[:n, :n].astype(np.float32)
    mottle = _resize(np.clip(128 + rng.normal(0, 40, (8, 8)), 0, 255).astype(np.uint8), n, n).astype(np.float32)
    out *= 1 + 0.06 * (mottle[..., None] - 128) / 40
    return np.clip(out, 0, 255).astype(np.uint8), {"repeat_m": round(rep, 3)}


def floor_texture(rng: np.random.Generator, folder: Path = SH3D_DIR) -> tuple[np.ndarray, float, dict]:
    """(image (N, N, 3) uint8 sRGB, metres it spans, its credit) of a random floor."""
    catalog, member, style = FLOOR_SOURCES[int(rng.integers(len(FLOOR_SOURCES)))]
    img = read_catalog_image(catalog, member, folder)
    if style == "planks":
        size, (out, info) = 2.0, _planks(img, rng, 2.0)
    elif style == "tiles":
        size, (out, info) = 2.4, _tiles(img, rng, 2.4)
    elif style == "carpet":
        size, (out, info) = 2.0, _carpet(img, rng, 2.0)
    else:  # already boards: one repeat is 1.2 m
        size, out, info = 1.2, _resize(img, round(1.2 * PX_PER_M), round(1.2 * PX_PER_M)), {}
    tint = rng.uniform(0.92, 1.06, 3) * rng.uniform(0.85, 1.1)
    out = np.clip(out.astype(np.float32) * tint, 0, 255).astype(np.uint8)
    return out, size, {**texture_credit(catalog, member, folder), "style": style, "repeat_m": size, **info}


def wall_texture(rng: np.random.Generator, paint: np.ndarray) -> np.ndarray:
    """One metre of painted plaster: the paint with fine grain and a faint mottle (256 x 256, seamless)."""
    n = PX_PER_M
    grain = rng.normal(0, 1, (n, n))
    from scipy import ndimage

    fine = ndimage.gaussian_filter(grain, 0.8, mode="wrap")
    coarse = ndimage.gaussian_filter(rng.normal(0, 1, (n, n)), 12, mode="wrap")
    f = 1 + 0.012 * fine / fine.std() + 0.01 * coarse / coarse.std()
    return np.clip(paint[None, None, :] * f[..., None], 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ geometry
class RoomPart(NamedTuple):
    """One mesh of a room, in the world frame (or a camera's, after :meth:`Room.parts_in_camera`)."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    colors: np.ndarray | None  # (V, 3 or 4) uint8 sRGB, or None with a texture
    roughness: float
    texture: SurfaceTexture | None
    kind: str  # "floor", "wall", "ceiling", "trim" or "furniture"
    double_sided: bool = False


def _quad(corners: np.ndarray, inward: np.ndarray) -> np.ndarray:
    """Faces (2, 3) of the quad ``corners`` (4, 3) (in order round it), wound counter-clockwise seen
    from the side ``inward`` points to (pyrender culls back faces)."""
    f = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    return f if n @ inward > 0 else f[:, ::-1].copy()


def _uv(faces: np.ndarray, uv_vertices: np.ndarray) -> np.ndarray:
    return uv_vertices[faces].astype(np.float32)


def _rot_y(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _convex_overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Whether the convex polygons ``p`` (N, 2) and ``q`` (M, 2) (vertices in order) overlap
    (separating-axis test)."""
    for poly in (p, q):
        e = np.roll(poly, -1, 0) - poly
        for ax in np.stack([-e[:, 1], e[:, 0]], 1):
            a, b = p @ ax, q @ ax
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True


def _rect(centre: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Corners (4, 2) in world (x, z) of a footprint of half extents ``half`` (x, z) turned by ``yaw`` about +Y."""
    R = _rot_y(yaw)[[0, 2]][:, [0, 2]]
    c = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    return centre + c @ R.T


@dataclass(frozen=True)
class FurnitureEntry:
    entry: CatalogEntry
    size: tuple[float, float, float]  # width (x), height (y), depth (z), metres


class FurnitureLibrary:
    """Room furniture from the SweetHome3D catalogs: floor-standing pieces of
    :data:`FURNITURE_CATEGORIES` between 0.4 and 2.3 m high and at most 2.6 x 1.2 m, none of a
    category the generator hands to the person; models loaded on first use and kept."""

    def __init__(self, folder: Path = SH3D_DIR, *, max_model_mb: float = 6.0):
        self.folder = folder
        self.entries: list[FurnitureEntry] = []
        self._cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        if not folder.is_dir():
            log.warning("%s not found (apt install sweethome3d-furniture): rooms have no furniture", folder)
            return
        for sh3f in sorted(folder.glob("*.sh3f")):
            catalog = sh3f.stem
            props = _catalog(folder, catalog)
            with zipfile.ZipFile(sh3f) as z:
                sizes = {i.filename: i.file_size for i in z.infolist()}
            for i in sorted({int(k.split("#")[1]) for k in props if k.startswith("name#")}):
                g = functools.partial(_prop, props, i)
                if g("category") not in FURNITURE_CATEGORIES or g("doorOrWindow") == "true" or not g("model"):
                    continue
                name = g("name") or ""
                if float(g("elevation") or 0) > 0 or _category_of(name) is not None or re.fullmatch(EXCLUDED_NAMES, name.lower()):
                    continue
                w, h, d = (float(g(k)) / 100 for k in ("width", "height", "depth"))
                if not (0.4 <= h <= 2.3 and w <= 2.6 and d <= 1.2 and max(w, d) >= 0.3):
                    continue
                model = g("model").lstrip("/")
                if sizes.get(model, 0) > max_model_mb * 1e6:
                    continue
                rot = g("modelRotation")
                e = CatalogEntry(catalog=catalog, index=i, name=g("name"), category=f"room:{g('category')}", model_path=model,
                                 size_m=(w, h, d), rotation=tuple(float(x) for x in rot.split()) if rot else None,
                                 creator=g("creator") or props.get("provider", ""), licence=catalog_licence(catalog))  # fmt: skip
                self.entries.append(FurnitureEntry(e, (w, h, d)))

    def mesh(self, fe: FurnitureEntry) -> list[tuple]:
        """The model's parts, each (vertices, faces, sRGB colours or None, texture image or None, per-vertex
        uv or None): turned by the catalog's model rotation, scaled to its real size, the footprint
        centred at x = z = 0 and the base at y = 0. Each part keeps its material: its texture (drawn as a
        texture) or its diffuse colour. Raises ValueError for a model with see-through textures (leaves
        cut out by alpha would render as opaque cards)."""
        key = fe.entry.instance_id
        if key not in self._cache:
            try:
                self._cache[key] = _load_model(fe.entry, self.folder)
            except Exception as e:
                self._cache[key] = e
        got = self._cache[key]
        if isinstance(got, Exception):
            raise ValueError(f"{fe.entry.instance_id} ({fe.entry.name}): {got}")
        return got

    def pool(self, category: str | None = None) -> list[FurnitureEntry]:
        """The entries that do not look like ``category`` (:data:`CATEGORY_WORDS`)."""
        words = CATEGORY_WORDS.get(category or "")
        return [fe for fe in self.entries if not (words and re.search(words, fe.entry.name.lower()))]

    def credit(self, fe: FurnitureEntry) -> dict:
        e = fe.entry
        return {"id": e.instance_id, "name": e.name, "source": f"sweethome3d-furniture:{e.catalog}/{e.model_path}",
                "licence": e.licence, "attribution": f'"{e.name}" by {e.creator} (SweetHome3D catalog {e.catalog}), {e.licence}'}  # fmt: skip


@dataclass
class Room:
    """A room in the world frame (Y up): its meshes and what they are made of."""

    parts: list[RoomPart]
    floor_y: float
    credits: dict
    """``floor`` (texture credit), ``walls`` (paints), ``furniture`` (list: id, name, licence,
    attribution, role, centre, yaw, size), ``occluder`` (one of the furniture or None)."""
    footprints: list[np.ndarray]
    """(4, 2) world (x, z) corners of each piece of furniture."""

    def parts_in_camera(self, R_cam_from_world: np.ndarray, eye: np.ndarray) -> list[RoomPart]:
        """The parts moved into the camera frame (:func:`~intertrack.synth.camera.world_to_camera`)."""
        M = world_to_camera(R_cam_from_world, eye)
        return [p._replace(vertices=np.asarray(p.vertices, float) @ M[:3, :3].T + M[:3, 3]) for p in self.parts]

    def floor_plane_in_camera(self, R_cam_from_world: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(a point, the up normal) of the floor in the camera frame."""
        R = np.asarray(R_cam_from_world, float)
        return R @ (np.array([0.0, self.floor_y, 0.0]) - eye), R @ np.array([0.0, 1.0, 0.0])

    def licences(self) -> list[dict]:
        """Every asset with its licence and attribution."""
        out = [{k: self.credits["floor"][k] for k in ("source", "licence", "attribution")}]
        out += [{k: f[k] for k in ("source", "licence", "attribution")} for f in self.credits["furniture"]]
        return out


def _hull(points_xz: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    pts = np.asarray(points_xz, float)
    return pts[ConvexHull(pts).vertices]


def _load_model(entry: CatalogEntry, folder: Path) -> list[tuple]:
    import trimesh

    loaded = trimesh.load(_extract(entry, folder), process=False)
    geoms = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    geoms = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise ValueError("model has no triangles")
    R = np.asarray(entry.rotation, float).reshape(3, 3) if entry.rotation else np.eye(3)
    allv = np.concatenate([np.asarray(g.vertices, float) for g in geoms]) @ R.T
    lo, hi = allv.min(0), allv.max(0)
    if np.any(hi - lo <= 0):
        raise ValueError("model is flat along an axis")
    scale = np.asarray(entry.size_m, float) / (hi - lo)
    shift = -np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2]) * scale
    parts = []
    for g in geoms:
        v = (np.asarray(g.vertices, float) @ R.T) * scale + shift
        f = np.asarray(g.faces)
        look = part_appearance(g)
        if look.see_through:
            raise ValueError("see-through texture")
        if look.image is not None:
            parts.append((v, f, None, np.asarray(look.image.convert("RGB")), look.uv))
        else:
            parts.append((v, f, look.colors[:, :3], None, None))
    return parts


def _furniture_part(lib: FurnitureLibrary, fe: FurnitureEntry, centre_xz: np.ndarray, yaw: float, floor_y: float) -> list[RoomPart]:
    out = []
    for v, f, c, image, uv in lib.mesh(fe):
        w = v @ _rot_y(yaw).T + np.array([centre_xz[0], floor_y, centre_xz[1]])
        tex = SurfaceTexture(uv[f], image) if image is not None else None
        out.append(RoomPart(w, f, c, 0.7, tex, "furniture", True))
    return out


def build_room(rng: np.random.Generator, library: FurnitureLibrary, points_world: np.ndarray, centre: np.ndarray,
               facing: float, *, floor_y: float = 0.0, pieces: tuple[int, int] = (2, 5),
               category: str | None = None) -> Room:  # fmt: skip
    """A room around the interaction whose vertices over all frames are ``points_world`` (N, 3):
    ``centre`` (3,) and ``facing`` (heading about +Y of the person's front, radians) as the cameras
    use them; ``pieces``: how many pieces of furniture to try to place along the walls; none looks
    like ``category`` (the sequence's object)."""
    theta = facing + np.deg2rad(rng.uniform(-15, 15))
    a_hat, b_hat = np.array([np.sin(theta), np.cos(theta)]), np.array([np.cos(theta), -np.sin(theta)])
    o = np.asarray(centre, float)[[0, 2]]
    hull = _hull(np.asarray(points_world)[:, [0, 2]])
    rel = hull - o
    fa, fb = rel @ a_hat, rel @ b_hat
    # where cameras can be (the front arc out to MAX_DISTANCE), in room coordinates
    az = np.deg2rad(np.linspace(-FRONT_ARC_DEG, FRONT_ARC_DEG, 81)) + facing
    cams = np.concatenate([[[0.0, 0.0]], MAX_DISTANCE * np.stack([np.sin(az), np.cos(az)], 1)]) + o
    ca, cb = (cams - o) @ a_hat, (cams - o) @ b_hat
    a0 = min(fa.min(), ca.min()) - rng.uniform(0.9, 2.2)  # back wall: behind the person
    a1 = max(fa.max(), ca.max()) + rng.uniform(0.4, 1.2)
    b0 = min(fb.min(), cb.min()) - rng.uniform(0.3, 1.0)
    b1 = max(fb.max(), cb.max()) + rng.uniform(0.3, 1.0)
    height = rng.uniform(2.5, 3.0)
    y0 = floor_y

    def world(a, b, y):
        xz = o + a * a_hat + b * b_hat
        return np.array([xz[0], y, xz[1]])

    corners = [(a0, b0), (a0, b1), (a1, b1), (a1, b0)]  # round the room
    parts = []
    # floor
    img, tile_m, floor_credit = floor_texture(rng, library.folder)
    fc = np.array([world(a, b, y0) for a, b in corners])
    ff = _quad(fc, np.array([0.0, 1.0, 0.0]))
    turn = rng.random() < 0.5  # boards along a or along b
    off = rng.uniform(0, 1, 2)
    uvv = np.array([[b / tile_m, a / tile_m] if turn else [a / tile_m, b / tile_m] for a, b in corners]) + off
    parts.append(RoomPart(fc, ff, None, float(rng.uniform(0.5, 0.85)), SurfaceTexture(_uv(ff, uvv), img,
                                                                                      (floor_credit["attribution"],)), "floor"))  # fmt: skip
    # walls: one paint, each wall slightly different; skirting boards; the ceiling
    paint = PAINTS[int(rng.integers(len(PAINTS)))] * rng.uniform(0.9, 1.03)
    trim = np.array([245, 245, 240]) if rng.random() < 0.6 else img.reshape(-1, 3).mean(0) * 0.8
    paints = []
    th = rng.uniform(0.06, 0.12)  # skirting-board height
    for k in range(4):
        (pa, pb), (qa, qb) = corners[k], corners[(k + 1) % 4]
        p_paint = np.clip(paint * rng.uniform(0.97, 1.03, 3) * rng.uniform(0.96, 1.02), 0, 255)
        paints.append(np.round(p_paint).astype(int).tolist())
        wc = np.array([world(pa, pb, y0), world(qa, qb, y0), world(qa, qb, y0 + height), world(pa, pb, y0 + height)])
        mid = world((pa + qa) / 2, (pb + qb) / 2, y0)
        inward = world(0.5 * (a0 + a1), 0.5 * (b0 + b1), y0) - mid
        wf = _quad(wc, inward)
        length = np.hypot(qa - pa, qb - pb)
        uvw = np.array([[0, 0], [length, 0], [length, height], [0, height]]) + rng.uniform(0, 1, 2)
        parts.append(RoomPart(wc, wf, None, 0.9, SurfaceTexture(_uv(wf, uvw), wall_texture(rng, p_paint)), "wall"))
        # skirting board, 1 cm in front of the wall
        n_in = inward / np.linalg.norm(inward)
        sc = np.array([wc[0], wc[1], wc[1] + [0, th, 0], wc[0] + [0, th, 0]]) + 0.01 * n_in
        parts.append(RoomPart(sc, _quad(sc, n_in), np.tile(np.round(trim).astype(np.uint8), (4, 1)), 0.5, None, "trim"))
    cc = np.array([world(a, b, y0 + height) for a, b in corners])
    ceil = np.array([246, 246, 242]) * rng.uniform(0.95, 1.0)
    parts.append(RoomPart(cc, _quad(cc, np.array([0.0, -1.0, 0.0])), np.tile(np.round(ceil).astype(np.uint8), (4, 1)), 0.9,
                          None, "ceiling"))  # fmt: skip
    room = Room(parts, float(y0), {"floor": floor_credit, "walls": {"paints": paints, "height_m": round(height, 3),
                                                                   "size_m": [round(a1 - a0, 3), round(b1 - b0, 3)]},
                                   "furniture": [], "occluder": None}, [])  # fmt: skip
    # furniture along the back and side walls, outside where cameras can be and clear of the interaction
    pool = library.pool(category)
    if not pool:
        return room
    want = int(rng.integers(pieces[0], pieces[1] + 1))
    cam_a = ca.max() + 0.3  # the camera region's extent (with room for the camera body)
    for _ in range(12 * want):
        if len(room.footprints) >= want:
            break
        fe = pool[int(rng.integers(len(pool)))]
        w, _, d = fe.size
        wall = int(rng.choice(3, p=[0.5, 0.25, 0.25]))  # back, left (b0), right (b1)
        gap = rng.uniform(0.02, 0.08)
        if wall == 0:
            a, b = a0 + gap + d / 2, rng.uniform(b0 + w / 2, b1 - w / 2)
            yaw = theta
        else:
            a = rng.uniform(a0 + w / 2, min(a1, cam_a) - w / 2)
            b = b0 + gap + d / 2 if wall == 1 else b1 - gap - d / 2
            yaw = theta + (np.pi / 2 if wall == 1 else -np.pi / 2)
        c_xz = o + a * a_hat + b * b_hat
        rect = _rect(c_xz, np.array([w / 2, d / 2]), yaw)
        if _convex_overlap(_rect(c_xz, np.array([w / 2 + MARGIN, d / 2 + MARGIN]), yaw), hull):
            continue
        if any(_convex_overlap(rect, r) for r in room.footprints):
            continue
        if _in_camera_region(rect, o, facing):
            continue
        try:
            part = _furniture_part(library, fe, c_xz, yaw, y0)
        except Exception as e:  # a model that does not load is skipped
            log.debug("room furniture %s: %s", fe.entry.instance_id, e)
            continue
        room.parts.extend(part)
        room.footprints.append(rect)
        room.credits["furniture"].append({**library.credit(fe), "role": "wall", "centre_xz": np.round(c_xz, 4).tolist(),
                                          "yaw": round(float(yaw), 4), "size_m": [round(s, 3) for s in fe.size]})  # fmt: skip
    return room


def _in_camera_region(rect: np.ndarray, o: np.ndarray, facing: float, pad: float = 0.35) -> bool:
    """Whether a footprint reaches into where a camera can stand (within MAX_DISTANCE + ``pad`` of
    the centre and the front arc widened by ~12 degrees)."""
    t = np.linspace(0, 1, 5)
    pts = np.concatenate([rect[k] + t[:, None] * (rect[(k + 1) % 4] - rect[k]) for k in range(4)] + [rect.mean(0, keepdims=True)])
    d = pts - o
    dist = np.linalg.norm(d, axis=1)
    rel = wrap_angle(np.arctan2(d[:, 0], d[:, 1]) - facing)
    return bool(np.any((dist <= MAX_DISTANCE + pad) & (np.abs(rel) <= np.deg2rad(FRONT_ARC_DEG + 12))))


OCCLUDER_SHOW = 0.05
"""metres by which the sight line to an object's upper part must clear an occluder's top."""


def place_occluder(room: Room, rng: np.random.Generator, library: FurnitureLibrary, eye: np.ndarray,
                   points_world: np.ndarray, object_points_world: np.ndarray, *, category: str | None = None) -> Room:  # fmt: skip
    """A copy of ``room`` with one piece of furniture (0.55-1.5 m high) between the camera at ``eye``
    and the interaction, clear of the interaction over all frames, placed so that its top meets the
    sight line to a height 20-80 % of the way from the object's mean position to its upper part
    (where there is room for that, else nearer the camera, which hides less): it hides the lower part
    of the object and of the person's lower body. Shifted sideways by up to half its width, so that it hides only part. Candidates
    whose top would also hide the object's upper part (the sight line to the 90th height percentile
    of its points must pass :data:`OCCLUDER_SHOW` above the top) are dropped; of 16 drawn candidates
    the first that hides the object's centre is taken, else the one that comes closest; ``room``
    unchanged if none fits."""
    cands = [fe for fe in library.pool(category) if 0.55 <= fe.size[1] <= 1.5 and max(fe.size[0], fe.size[2]) <= 1.6]
    if not cands:
        return room
    hull = _hull(np.asarray(points_world)[:, [0, 2]])
    target = np.asarray(object_points_world, float).mean(0)
    e_xz, t_xz = np.asarray(eye, float)[[0, 2]], target[[0, 2]]
    D = float(np.linalg.norm(t_xz - e_xz))
    u = (t_xz - e_xz) / max(D, 1e-6)
    perp = np.array([u[1], -u[0]])
    h_c, h_o = float(eye[1]) - room.floor_y, float(target[1]) - room.floor_y
    h_hi = float(np.percentile(np.asarray(object_points_world, float)[:, 1], 90)) - room.floor_y  # the object's upper part
    best = None  # (how far the top reaches above the sight line, placement)
    for _ in range(16):
        fe = cands[int(rng.integers(len(cands)))]
        w, h_t, d = fe.size
        # where its top meets the sight line to a height between the object's centre and its upper part,
        # so that it hides the object's lower part and leaves the upper part in view
        h_mid = h_o + rng.uniform(0.2, 0.8) * max(h_hi - h_o, 0.0)
        if h_c - h_mid <= 0.05 or h_t >= h_c - 0.05:
            continue
        x_want = D * (h_c - h_t) / (h_c - h_mid)
        yaw = float(np.arctan2(-u[0], -u[1]) + np.deg2rad(rng.uniform(-30, 30)))  # its front towards the camera
        side = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.45) * w
        radius = 0.5 * np.hypot(w, d)
        x = min(x_want, D - 0.2)
        while x - radius >= 0.45:  # pull it towards the camera until it is clear of the interaction
            c_xz = e_xz + x * u + side * perp
            rect = _rect(c_xz, np.array([w / 2 + OCCLUDER_MARGIN, d / 2 + OCCLUDER_MARGIN]), yaw)
            if not _convex_overlap(rect, hull) and not any(_convex_overlap(rect, r) for r in room.footprints):
                break
            x -= 0.1
        else:
            continue
        reach = h_t - (h_c + (h_o - h_c) * x / D)  # > 0: the top is above the sight line to the object
        if h_c + (h_hi - h_c) * x / D - h_t < OCCLUDER_SHOW:  # it would hide the object's upper part too
            continue
        if best is None or reach > best[0]:
            best = (reach, fe, c_xz, yaw)
        if reach > 0:
            break
    if best is None:
        return room
    _, fe, c_xz, yaw = best
    w, _, d = fe.size
    try:
        part = _furniture_part(library, fe, c_xz, yaw, room.floor_y)
    except Exception as e:
        log.debug("occluder %s: %s", fe.entry.instance_id, e)
        return room
    credit = {**library.credit(fe), "role": "occluder", "centre_xz": np.round(c_xz, 4).tolist(), "yaw": round(yaw, 4),
              "size_m": [round(s, 3) for s in fe.size]}  # fmt: skip
    credits = {**room.credits, "furniture": [*room.credits["furniture"], credit], "occluder": credit}
    return dataclasses.replace(room, parts=[*room.parts, *part], credits=credits,
                               footprints=[*room.footprints, _rect(c_xz, np.array([w / 2, d / 2]), yaw)])  # fmt: skip
