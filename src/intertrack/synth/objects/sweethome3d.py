"""Real object meshes from Debian's ``sweethome3d-furniture`` (SweetHome3D's free catalogs).

Each ``.sh3f`` file is a zip with a ``PluginFurnitureCatalog.properties`` (Java properties) that
gives every model's name, real size (``width`` x ``height`` x ``depth`` in cm along the model's
x, y, z after its optional ``modelRotation``), creator and the catalog's licence. SweetHome3D
models are Y up with their front facing +Z, which is our canonical frame, so a model only needs
its rotation, its real size and centring. Models are extracted on first use into the user cache.

Licences: "Blend Swap CC-0" is public domain (CC0); the other catalogs are CC-BY 3.0 and every
use must credit the creator (``ObjectInstance.attribution``).
"""

from __future__ import annotations

import functools
import io
import logging
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh

from intertrack.body.cache import user_cache_dir
from intertrack.synth.objects.canonical import ObjectInstance, canonicalize_textured
from intertrack.synth.shading import SurfaceTexture

__all__ = ["CATEGORY_RULES", "SH3D_DIR", "CatalogEntry", "PartAppearance", "load_entry", "part_appearance", "read_catalogs",
           "to_textured_mesh"]

log = logging.getLogger(__name__)

SH3D_DIR = Path("/usr/share/sweethome3d/furniture")

CATEGORY_RULES: dict[str, tuple[str, ...]] = {
    # category: regular expressions on the model name (whole name, case-insensitive)
    "chair": (r"chair", r"(oak|osaka|cafe|teck|bar|child|folding) chair", r"chair with cushion"),
    "table": (r"table", r"(oak|round|wooden|cafe|coffee|bedside|glass|black|desk|folding|bar) table"),
    "stool": (r"stool", r"bar stool"),
    "box": (r"box", r"crate", r"bread box"),
    "monitor": (r"tv", r"tv 16:9"),
    "backpack": (r"backpack",),
    "suitcase": (r"suitcase", r"briefcase"),
    "trashbin": (r"dustbin", r"(park |residential |bullet )?trash ?can", r"recycling bin"),
    "ball": (r"basketball", r"soccer ball"),
}
"""Which catalog names belong to which category (toolboxes are procedural only)."""

MAX_SIZE_M = {"chair": 1.3, "table": 1.8, "stool": 1.2, "box": 1.1, "monitor": 0.9, "backpack": 0.6,
              "suitcase": 1.1, "trashbin": 0.9, "ball": 0.4}  # fmt: skip
"""Largest extent kept per category: a person must be able to handle the object."""

CC0_CATALOGS = {"BlendSwap-CC-0"}


@dataclass(frozen=True)
class CatalogEntry:
    catalog: str
    index: int
    name: str
    category: str
    model_path: str  # inside the zip, without the leading slash
    size_m: tuple[float, float, float]
    rotation: tuple[float, ...] | None
    creator: str
    licence: str

    @property
    def instance_id(self) -> str:
        return f"sh3d-{self.catalog.lower()}-{self.index}"


def _unescape(v: str) -> str:
    return re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), v).replace("\\:", ":").replace("\\=", "=")


def _parse_properties(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#!" or "=" not in line:
            continue
        k, v = line.split("=", 1)
        out[k.strip()] = _unescape(v.strip())
    return out


def _category_of(name: str) -> str | None:
    n = name.strip().lower()
    for cat, rules in CATEGORY_RULES.items():
        if any(re.fullmatch(r, n) for r in rules):
            return cat
    return None


def read_catalogs(folder: Path = SH3D_DIR) -> list[CatalogEntry]:
    """All catalog entries that map to one of our categories and are small enough to handle."""
    if not folder.is_dir():
        return []
    entries = []
    for sh3f in sorted(folder.glob("*.sh3f")):
        with zipfile.ZipFile(sh3f) as z:
            props = _parse_properties(z.read("PluginFurnitureCatalog.properties").decode("latin-1"))
        catalog = sh3f.stem
        licence = "CC0-1.0" if catalog in CC0_CATALOGS else "CC-BY-3.0"
        idx = sorted({int(k.split("#")[1]) for k in props if k.startswith("name#")})
        for i in idx:
            cat = _category_of(props[f"name#{i}"])
            if cat is None or f"model#{i}" not in props:
                continue
            size = tuple(float(props[f"{k}#{i}"]) / 100.0 for k in ("width", "height", "depth"))
            if max(size) > MAX_SIZE_M[cat]:
                continue
            rot = props.get(f"modelRotation#{i}")
            entries.append(CatalogEntry(
                catalog=catalog, index=i, name=props[f"name#{i}"], category=cat,
                model_path=props[f"model#{i}"].lstrip("/"), size_m=size,
                rotation=tuple(float(x) for x in rot.split()) if rot else None,
                creator=props.get(f"creator#{i}", props.get("provider", "")), licence=licence,
            ))  # fmt: skip
    return entries


def _extract(entry: CatalogEntry, folder: Path) -> Path:
    dest = user_cache_dir() / "assets" / "sweethome3d" / entry.catalog
    model = dest / entry.model_path
    if model.is_file():
        return model
    prefix = entry.model_path.rsplit("/", 1)[0] + "/"
    with zipfile.ZipFile(folder / f"{entry.catalog}.sh3f") as z:
        members = [m for m in z.namelist() if m.startswith(prefix)]
        tmp = dest.with_name(dest.name + ".partial")
        z.extractall(tmp, members)
    for m in members:  # move into place file by file (atomic per file)
        src = tmp / m
        if src.is_file():
            (dest / m).parent.mkdir(parents=True, exist_ok=True)
            src.replace(dest / m)
    return model


TEXTURE_MAX_SIZE = 512
"""Longest side of a part's texture as kept for rendering (larger catalog images are shrunk)."""


def to_textured_mesh(loaded) -> tuple[trimesh.Trimesh, tuple[SurfaceTexture, ...]]:
    """The model's triangles as one mesh with per-vertex colours (textures baked in, for what draws
    vertex colours), and the textures of its textured parts, each on the faces it covers
    (:attr:`SurfaceTexture.faces`; parts sharing an image share one texture). Parts keep their order,
    so the faces of part k follow those of parts 0..k-1."""
    geoms = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    geoms = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise ValueError("model has no triangles")
    parts, groups, offset = [], {}, 0
    for g in geoms:
        look = part_appearance(g)
        out = trimesh.Trimesh(g.vertices, g.faces, process=False)
        out.visual.vertex_colors = look.colors
        parts.append(out)
        if look.image is not None and not look.see_through:  # cut-out textures stay baked (no alpha here)
            key = id(look.image)
            uv = look.uv[np.asarray(g.faces)]
            faces = np.arange(offset, offset + len(g.faces))
            img, us, fs = groups.get(key, (look.image, [], []))
            groups[key] = (img, [*us, uv], [*fs, faces])
        offset += len(g.faces)
    mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    textures = tuple(SurfaceTexture(np.concatenate(us).astype(np.float32), _shrink(np.asarray(img.convert("RGB"))),
                                    faces=np.concatenate(fs)) for img, us, fs in groups.values())  # fmt: skip
    return mesh, textures


def _shrink(image: np.ndarray, size: int = TEXTURE_MAX_SIZE) -> np.ndarray:
    h, w = image.shape[:2]
    if max(h, w) <= size:
        return image
    from PIL import Image

    k = size / max(h, w)
    return np.asarray(Image.fromarray(image).resize((max(1, round(w * k)), max(1, round(h * k))), Image.BILINEAR))


GREY = (160, 160, 160, 255)
"""Colour of a part whose material gives none."""


def material_color(visual) -> np.ndarray | None:
    """(4,) uint8 RGBA main colour of a trimesh visual's material (its diffuse colour), or None."""
    mat = getattr(visual, "material", None)
    main = getattr(mat, "main_color", None) if mat is not None else None
    return None if main is None else np.asarray(main, np.uint8).reshape(-1)[:4]


class PartAppearance(NamedTuple):
    """What one part of a catalog or user model is made of."""

    colors: np.ndarray
    """(V, 4) uint8 sRGBA per vertex: its vertex colours, its texture baked at the vertices, its
    material's colour, or grey (the first of these it has)."""
    image: object | None
    """its texture image (PIL) when it has one with a texture coordinate per vertex, else None."""
    uv: np.ndarray | None
    """(V, 2) float32 texture coordinates with ``image``."""
    see_through: bool
    """its texture is cut out by alpha on more than 5% of the texels (leaves and the like)."""


def part_appearance(m: trimesh.Trimesh) -> PartAppearance:
    """The appearance of one part (see :class:`PartAppearance`): the one reading of materials that
    the handled objects and the room's furniture share. Most catalog parts carry a material colour
    and no texture, which trimesh cannot bake."""
    vis, n = m.visual, len(m.vertices)
    mat = getattr(vis, "material", None)
    image = getattr(mat, "image", None) if mat is not None else None
    uv = getattr(vis, "uv", None) if image is not None else None
    if uv is None or len(uv) != n:
        image, uv = None, None
    see_through = False
    if image is not None and image.mode in ("RGBA", "LA", "P"):
        see_through = bool((np.asarray(image.convert("RGBA"))[..., 3] < 128).mean() > 0.05)
    colors = None
    if vis.kind == "vertex" and len(getattr(vis, "vertex_colors", [])) == n:
        colors = np.asarray(vis.vertex_colors, np.uint8)
    else:
        try:
            colors = np.asarray(vis.to_color().vertex_colors, np.uint8)
        except Exception:  # a material without a texture image cannot be baked
            colors = None
    if colors is None or len(colors) != n:
        main = material_color(vis)
        colors = np.tile(main if main is not None else np.asarray(GREY, np.uint8), (n, 1))
    if colors.shape[1] == 3:
        colors = np.concatenate([colors, np.full((n, 1), 255, np.uint8)], 1)
    return PartAppearance(colors, image, None if uv is None else np.asarray(uv, np.float32), see_through)


@functools.lru_cache(maxsize=64)
def read_catalog_image(catalog: str, member: str, folder: Path = SH3D_DIR) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the image ``member`` inside catalog ``catalog``'s ``.sh3f`` zip (cached)."""
    from PIL import Image

    with zipfile.ZipFile(folder / f"{catalog}.sh3f") as z, Image.open(io.BytesIO(z.read(member))) as im:
        return np.asarray(im.convert("RGB"))


def load_entry(entry: CatalogEntry, folder: Path = SH3D_DIR) -> ObjectInstance:
    """Extract, load, rotate, scale to real size and centre one catalog model."""
    path = _extract(entry, folder)
    mesh, textures = to_textured_mesh(trimesh.load(path, process=False))
    rot = np.asarray(entry.rotation, dtype=float).reshape(3, 3) if entry.rotation else None
    mesh, textures = canonicalize_textured(mesh, textures, size_m=entry.size_m, rotation=rot)
    attribution = f'"{entry.name}" by {entry.creator} (SweetHome3D catalog {entry.catalog}), {entry.licence}'
    return ObjectInstance(entry.instance_id, entry.category, mesh, source=f"sweethome3d:{entry.catalog}/{entry.model_path}",
                          licence=entry.licence, attribution=attribution, meta={"name": entry.name},
                          textures=textures)  # fmt: skip
