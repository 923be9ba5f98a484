from pathlib import Path

import numpy as np
import pytest
import trimesh

from intertrack.synth.objects.canonical import CATEGORIES, canonicalize
from intertrack.synth.objects.library import (
    ObjectLibrary,
    assign_splits,
    axis_frame,
    load_user_mesh,
)
from intertrack.synth.objects.procedural import procedural_instance
from intertrack.synth.objects.sweethome3d import (
    SH3D_DIR,
    _category_of,
    _parse_properties,
    load_entry,
    read_catalogs,
)

needs_sh3d = pytest.mark.skipif(not SH3D_DIR.is_dir(), reason="apt package sweethome3d-furniture not installed")


@pytest.mark.parametrize("category", CATEGORIES)
def test_procedural_shapes_are_canonical_and_seeded(category):
    a, b = procedural_instance(category, 3), procedural_instance(category, 3)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert not np.array_equal(a.mesh.vertices, procedural_instance(category, 4).mesh.vertices)
    lo, hi = a.mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)  # centred
    assert 0.05 < a.extents.max() < 1.5  # metres, something a person handles
    assert a.mesh.visual.vertex_colors.shape == (len(a.mesh.vertices), 4)
    assert a.licence == "CC0-1.0" and a.instance_id == f"proc-{category}-3"


def test_procedural_fronts_face_plus_z():
    chair = procedural_instance("chair", 0).mesh
    high = chair.vertices[chair.vertices[:, 1] > chair.bounds[1, 1] - 0.1]
    assert high[:, 2].mean() < 0  # the back rest is at the rear (-Z)
    monitor = procedural_instance("monitor", 0).mesh
    dark = (monitor.visual.vertex_colors[:, :3] == [15, 15, 25]).all(1)
    assert monitor.vertices[dark, 2].mean() > monitor.vertices[~dark, 2].mean()  # the screen faces +Z


def test_canonicalize_scales_to_real_size():
    m = trimesh.creation.box(extents=(2.0, 1.0, 4.0))
    m.apply_translation([5, 5, 5])
    c = canonicalize(m, size_m=(0.5, 0.4, 0.3))
    np.testing.assert_allclose(c.bounding_box.extents, (0.5, 0.4, 0.3))
    np.testing.assert_allclose(c.bounds.mean(0), 0, atol=1e-12)
    with pytest.raises(ValueError, match="flat"):
        canonicalize(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), size_m=(1, 1, 1))


def test_catalog_parsing():
    props = _parse_properties("# c\nname#1=Chair\\u00e9\nwidth#1 = 40\n!x\nbad line\n")
    assert props == {"name#1": "Chairé", "width#1": "40"}
    assert _category_of("Oak chair") == "chair" and _category_of("Armchair") is None
    assert _category_of("Soccer ball") == "ball" and _category_of("Mailbox") is None


@needs_sh3d
def test_sweethome3d_entries_and_licences():
    entries = read_catalogs()
    cats = {e.category for e in entries}
    assert {"chair", "table", "stool", "box", "monitor", "backpack", "suitcase", "trashbin", "ball"} <= cats
    for e in entries:
        assert e.licence in ("CC0-1.0", "CC-BY-3.0") and e.creator
    backpack = load_entry(next(e for e in entries if e.category == "backpack"))
    np.testing.assert_allclose(backpack.extents, (0.289, 0.4, 0.337), rtol=1e-6)  # the catalog's real size
    assert "Jo.3D" in backpack.attribution and backpack.licence == "CC-BY-3.0"


def test_splits_are_disjoint_and_cover():
    ids = [f"x-{i}" for i in range(40)]
    s = assign_splits(ids)
    assert set(s) == set(ids)
    counts = {k: sum(v == k for v in s.values()) for k in ("train", "val", "test")}
    assert counts == {"train": 32, "val": 4, "test": 4}
    assert assign_splits(ids) == s  # deterministic
    lib = ObjectLibrary(use_sweethome3d=False, procedural_per_category=10)
    tr, va, te = (set(lib.instance_ids("ball", k)) for k in ("train", "val", "test"))
    assert not (tr & va) and not (tr & te) and not (va & te) and len(tr | va | te) == 10
    with pytest.raises(ValueError, match="unknown category"):
        lib.instance_ids("giraffe")
    with pytest.raises(KeyError):
        lib.get("nope-1")


def test_user_mesh(tmp_path: Path):
    m = trimesh.creation.box(extents=(1.0, 3.0, 2.0))  # z up, 3 units tall
    p = tmp_path / "thing.ply"
    m.export(p)
    inst = load_user_mesh(p, "box", up="+y", front="+z", size_m=0.6)
    assert inst.extents.max() == pytest.approx(0.6)
    R = axis_frame("+z", "-y")
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0])  # the mesh's up becomes +Y
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 0, 1])  # its front becomes +Z
    with pytest.raises(ValueError, match="perpendicular"):
        axis_frame("+y", "-y")
    with pytest.raises(FileNotFoundError):
        load_user_mesh(tmp_path / "none.obj", "box")
    lib = ObjectLibrary(use_sweethome3d=False, procedural_per_category=2)
    lib.add_user_mesh(inst)
    assert inst.instance_id in lib.instance_ids("box", "test") and lib.get(inst.instance_id) is inst


def _area_facing(mesh: trimesh.Trimesh, axis: int, sign: float, band: float) -> float:
    """Area of the faces facing ``sign`` along ``axis`` within ``band`` (m) of the mesh's extreme there."""
    n = mesh.face_normals[:, axis] * sign
    c = mesh.triangles_center[:, axis] * sign
    sel = (n > 0.5) & (c > c.max() - band)
    return float(mesh.area_faces[sel].sum())


MONITORS_CHECKED_BY_EYE = {"sh3d-blendswap-cc-0-22", "sh3d-scopia-40"}
"""Rendered from +Z and -Z (2026-12-14): the connector box / flat back at -Z, the bezel strip at +Z."""
STOOLS_CHECKED_BY_EYE = {"sh3d-blendswap-cc-0-42", "sh3d-katorlegaz-49", "sh3d-scopia-85", "sh3d-blendswap-cc-0-45",
                         "sh3d-blendswap-cc-0-168", "sh3d-blendswap-cc-by-28"}  # fmt: skip
"""Rendered from the front above (2026-12-14): upright, seat up, backrests (where any) at -Z."""


@needs_sh3d
def test_real_meshes_are_canonical():
    """Every real mesh a category uses is in the canonical frame: chairs' backrests at the rear
    (-Z), monitors' panels across Z, tables' tops facing up at the top; the monitors' and stools'
    fronts were checked by eye (the lists above), and a new one fails until someone looks."""
    lib = ObjectLibrary(procedural_per_category=0)
    checked = {}
    for cat in ("chair", "monitor", "table", "stool"):
        ids = lib.instance_ids(cat)
        assert ids, cat
        for i in ids:
            m = lib.get(i).mesh
            lo, hi = m.bounds
            if cat == "chair":
                top = m.vertices[m.vertices[:, 1] > hi[1] - 0.15 * (hi[1] - lo[1])]
                assert top[:, 2].mean() < 0, (i, "backrest not at the rear")
            elif cat == "monitor":  # the panel is across Z (its front/back sign was checked by eye, see below)
                upper = m.vertices[m.vertices[:, 1] > (lo[1] + hi[1]) / 2]
                assert np.ptp(upper[:, 2]) < 0.3 * np.ptp(upper[:, 0]), (i, "panel not facing along Z")
                if i.startswith("sh3d-"):
                    assert i in MONITORS_CHECKED_BY_EYE, (i, "new real monitor: check its screen faces +Z")
            elif cat == "stool":  # seats with backs and bucket seats defeat a geometric test
                assert i in STOOLS_CHECKED_BY_EYE or i.startswith("proc-"), (i, "new real stool: check it by eye")
            else:
                band = 0.15 * (hi[1] - lo[1])  # the top's up-facing area beats the bottom's down-facing area
                assert _area_facing(m, 1, 1.0, band) > _area_facing(m, 1, -1.0, band), (i, "top not up")
        checked[cat] = len(ids)
    assert checked["chair"] >= 10 and checked["table"] >= 10


def _checker_box(tmp_path: Path) -> Path:
    """A 0.4 m box whose texture is red on its left half and blue on its right (OBJ + MTL + PNG)."""
    from PIL import Image

    m = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    m = trimesh.Trimesh(m.vertices[m.faces].reshape(-1, 3), np.arange(3 * len(m.faces)).reshape(-1, 3), process=False)
    uv = np.stack([(m.vertices[:, 0] > 0).astype(float) * 0.5 + 0.25, np.full(len(m.vertices), 0.5)], 1)
    img = np.zeros((8, 8, 3), np.uint8)
    img[:, :4] = (220, 30, 30)
    img[:, 4:] = (30, 30, 220)
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(img))
    p = tmp_path / "checker.obj"
    m.export(p)
    return p


def test_user_mesh_keeps_its_texture(tmp_path: Path):
    """A textured user mesh renders with its texture (per face), not with the texture baked into
    one colour per vertex; the baked colours stay on the mesh for what draws no textures."""
    from intertrack.structures import Camera
    from intertrack.synth.render import Lighting, Renderer

    inst = load_user_mesh(_checker_box(tmp_path), "box")
    assert len(inst.textures) == 1
    tex = inst.textures[0]
    assert sorted(tex.faces) == list(range(len(inst.mesh.faces))) and tex.uv.shape == (len(inst.mesh.faces), 3, 2)
    v = np.asarray(inst.mesh.vertices) + np.array([0, 0, 2.0])
    f = np.asarray(inst.mesh.faces)
    colors = np.asarray(inst.mesh.visual.vertex_colors, np.uint8)
    with Renderer(Camera.from_fov(120, 90, 40)) as r:
        far = (np.array([[0, 0, 9.0], [0.01, 0, 9.0], [0, 0.01, 9.0]]), np.array([[0, 1, 2]]), np.full((3, 3), 128, np.uint8))
        out = r.render(far, (v, f, colors, 0.8, inst.textures), lighting=Lighting.neutral())
        mask = out.object_mask
        left, right = mask.copy(), mask.copy()
        left[:, 60:], right[:, :60] = False, False  # camera x to the right: the -x half is on the left
        assert np.median(out.rgb[left], 0) == pytest.approx([220, 30, 30], abs=8)  # the texels (bar the seam)
        assert np.median(out.rgb[right], 0) == pytest.approx([30, 30, 220], abs=8)
        baked = r.render(far, (v, f, colors, 0.8), lighting=Lighting.neutral())  # per-vertex colours blend across faces
        assert np.median(baked.rgb[left], 0)[2] > 60 and np.median(baked.rgb[right], 0)[0] > 60
        with pytest.raises(ValueError, match="needs its faces"):
            import dataclasses

            r.render(far, (v, f, colors, 0.8, (dataclasses.replace(tex, faces=None),)), lighting=Lighting.neutral())


def test_canonicalize_textured_follows_mirroring():
    """A mirroring canonical frame reverses trimesh's face corners; the texture corners follow."""
    from intertrack.synth.objects.canonical import canonicalize_textured
    from intertrack.synth.shading import SurfaceTexture

    m = trimesh.creation.box(extents=(0.3, 0.2, 0.1))
    uv_v = np.random.default_rng(0).random((len(m.vertices), 2)).astype(np.float32)  # per-vertex coordinates
    faces = np.arange(len(m.faces))[::2]
    tex = SurfaceTexture(uv_v[m.faces[faces]], np.zeros((4, 4, 3), np.uint8), faces=faces)
    out, (t,) = canonicalize_textured(m, (tex,), rotation=np.diag([-1.0, 1.0, 1.0]))
    assert not np.array_equal(out.faces, m.faces)  # trimesh did reverse them
    np.testing.assert_array_equal(t.uv, uv_v[np.asarray(out.faces)[faces]])
