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

import numpy as np
import trimesh

from intertrack.body.cache import user_cache_dir
from intertrack.synth.objects.canonical import ObjectInstance, canonicalize

__all__ = ["CATEGORY_RULES", "SH3D_DIR", "CatalogEntry", "load_entry", "read_catalogs", "to_single_mesh"]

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


def to_single_mesh(loaded) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Scene):
        parts = []
        for geom in loaded.dump():
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                parts.append(_colored(geom))
        if not parts:
            raise ValueError("model has no triangles")
        return trimesh.util.concatenate(parts)
    return _colored(loaded)


GREY = (160, 160, 160, 255)
"""Colour of a part whose material gives none."""


def material_color(visual) -> np.ndarray | None:
    """(4,) uint8 RGBA main colour of a trimesh visual's material (its diffuse colour), or None."""
    mat = getattr(visual, "material", None)
    main = getattr(mat, "main_color", None) if mat is not None else None
    return None if main is None else np.asarray(main, np.uint8).reshape(-1)[:4]


def _colored(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with per-vertex colours: textures baked in, else the material's colour (most catalog
    parts carry a material colour and no texture, which trimesh cannot bake), else grey."""
    colors = None
    try:
        colors = np.asarray(m.visual.to_color().vertex_colors)
    except Exception:  # a material without a texture image cannot be baked
        colors = None
    if colors is None or len(colors) != len(m.vertices):
        main = material_color(m.visual)
        colors = np.tile(main if main is not None else GREY, (len(m.vertices), 1))
    out = trimesh.Trimesh(m.vertices, m.faces, process=False)
    out.visual.vertex_colors = colors
    return out


@functools.lru_cache(maxsize=64)
def read_catalog_image(catalog: str, member: str, folder: Path = SH3D_DIR) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the image ``member`` inside catalog ``catalog``'s ``.sh3f`` zip (cached)."""
    from PIL import Image

    with zipfile.ZipFile(folder / f"{catalog}.sh3f") as z, Image.open(io.BytesIO(z.read(member))) as im:
        return np.asarray(im.convert("RGB"))


def load_entry(entry: CatalogEntry, folder: Path = SH3D_DIR) -> ObjectInstance:
    """Extract, load, rotate, scale to real size and centre one catalog model."""
    path = _extract(entry, folder)
    mesh = to_single_mesh(trimesh.load(path, process=False))
    rot = np.asarray(entry.rotation, dtype=float).reshape(3, 3) if entry.rotation else None
    mesh = canonicalize(mesh, size_m=entry.size_m, rotation=rot)
    attribution = f'"{entry.name}" by {entry.creator} (SweetHome3D catalog {entry.catalog}), {entry.licence}'
    return ObjectInstance(entry.instance_id, entry.category, mesh, source=f"sweethome3d:{entry.catalog}/{entry.model_path}",
                          licence=entry.licence, attribution=attribution, meta={"name": entry.name})  # fmt: skip
