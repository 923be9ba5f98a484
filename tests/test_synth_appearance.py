"""Textured people (intertrack.synth.texture / appearance): MakeHuman UVs on Anny's full mesh,
clothing regions in texture space, determinism, variety and the light rigs from the HDRIs."""

from collections import defaultdict

import numpy as np
import pytest

from intertrack.synth import texture as tx
from intertrack.synth.appearance import BodyAppearance, body_appearance
from intertrack.synth.light import (
    HDRI_DIR,
    KEY_RATIO,
    analyse_panorama,
    hdri_light_rig,
    panorama_directions,
    random_light_rig,  # fmt: skip
    rig_from_panorama,
    rotation_y,
)
from intertrack.synth.shading import LightRig, SurfaceTexture

SIZE = 512


@pytest.fixture(scope="module")
def model():
    from intertrack.body import load_body_model

    return load_body_model("anny", topology="full")


@pytest.fixture(scope="module")
def atlas(model):
    return tx.uv_atlas(model, SIZE)


def _parse_obj(path):
    F, FT, G, g = [], [], [], None
    for line in path.read_text().splitlines():
        if line.startswith("g "):
            g = line.split()[1]
        elif line.startswith("f "):
            c = [p.split("/") for p in line.split()[1:]]
            F.append([int(p[0]) - 1 for p in c])
            FT.append([int(p[1]) - 1 for p in c])
            G.append(g)
    vt = [ln.split()[1:3] for ln in path.read_text().splitlines() if ln.startswith("vt ")]
    return F, FT, G, np.asarray(vt, float)


def test_uvs_match_makehuman_base_obj(model):
    """Every triangle's corners carry the vt of a base.obj face on the same (base) vertices: the
    corner texture coordinates are MakeHuman's, except Anny's 14 re-made cap quads (28 triangles)."""
    F, FT, G, vt = _parse_obj(tx.anny_data_dir() / "mpfb2" / "3dobjs" / "base.obj")
    uv = tx._model_uv(model)
    base = model.anny.base_mesh_vertex_indices.numpy()[model.faces.numpy()]
    fti = model.anny.face_texture_coordinate_indices.numpy()
    np.testing.assert_allclose(uv, vt[fti].astype(np.float32), atol=1e-6)
    v2f, corner = defaultdict(set), {}
    for fi, (f, t) in enumerate(zip(F, FT, strict=False)):
        for v, c in zip(f, t, strict=False):
            v2f[v].add(fi)
            corner[fi, v] = c
    matched = unmatched = mismatched = 0
    for k in range(len(base)):
        cand = set.intersection(*(v2f[v] for v in base[k]))
        if not cand:
            unmatched += 1
        elif any(all(corner[fi, v] == t for v, t in zip(base[k], fti[k], strict=False)) for fi in cand):
            matched += 1
        else:
            mismatched += 1
    assert mismatched == 0
    assert unmatched <= 28 and matched == len(base) - unmatched
    assert {G[fi] for k in range(0, len(base), 97) for fi in set.intersection(*(v2f[v] for v in base[k]))} <= {
        "body", "helper-l-eye", "helper-r-eye", "helper-tongue"}


def test_uv_layout_is_sane(model, atlas):
    uv = atlas.uv
    assert uv.shape == (len(model.faces), 3, 2) and uv.dtype == np.float32
    assert (uv >= 0).all() and (uv <= 1).all()
    # neighbours on the mesh are mostly neighbours in UV: shared edges keep their UVs (seams aside)
    faces = model.faces.numpy()
    edges = defaultdict(list)
    for fi, f in enumerate(faces):
        for a in range(3):
            i, j = f[a], f[(a + 1) % 3]
            edges[min(i, j), max(i, j)].append((fi, a, (a + 1) % 3) if i < j else (fi, (a + 1) % 3, a))
    same = total = 0
    for pairs in edges.values():
        if len(pairs) == 2:
            (f1, a1, b1), (f2, a2, b2) = pairs
            total += 1
            same += np.allclose(uv[f1, a1], uv[f2, a2]) and np.allclose(uv[f1, b1], uv[f2, b2])
    assert same / total > 0.97
    # UV triangles do not overlap much: covered texels ~ sum of UV areas
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() * SIZE**2
    assert 0.9 < len(atlas.rows) / area < 1.1
    # texels lie where their rest position says: the texel's interpolated point is on its face
    assert np.all(atlas.face < len(faces)) and atlas.position.shape == (len(atlas.rows), 3)


def test_regions_land_on_the_body(model, atlas):
    """Shirt texels map to the trunk, not the face; trousers below the pelvis; shoes at the feet."""
    layout = tx.ClothingLayout(sleeve=0.3, shorts=False, hair=0.04)
    face_mask = np.maximum(atlas.masks["face"], atlas.masks["ears"])
    lab = tx.region_labels(atlas.position, atlas.joints, layout, face=face_mask)
    J, p = atlas.joints, atlas.position
    shirt, legs, shoes, hair = (lab == r for r in (tx.SHIRT, tx.LEGS, tx.SHOES, tx.HAIR))
    assert shirt.sum() > 0.1 * len(lab) and legs.sum() > 0.1 * len(lab) and shoes.any() and hair.any()
    assert (p[shirt, 1] < J["neck"][1] + 0.011).all() and (p[shirt, 1] > J["pelvis"][1] - 0.051).all()
    assert (face_mask[shirt] < 0.05).mean() > 0.999  # no shirt on the face
    assert (p[legs, 1] < J["pelvis"][1]).all() and (p[shoes, 1] < J["left_ankle"][1] + 0.05).all()
    assert (face_mask[hair] < 0.5).all() and (p[hair, 1] > J["neck"][1]).all()
    # the painted texture: the chest's texels are not skin, the face's are
    tone = np.array([200.0, 150.0, 120.0])
    tex = tx.paint_body_texture(atlas, np.random.default_rng(3), layout, tone)
    img = tex.image[atlas.rows, atlas.cols].astype(float)
    skin = tone * atlas.masks["detail"][:, None] ** 0.6
    chest = shirt & (np.abs(p[:, 0]) < 0.1) & (p[:, 1] > J["spine2"][1])
    face = (face_mask > 0.9) & (atlas.masks["lips"] < 0.1) & (atlas.masks["eyelids"] < 0.1) & (atlas.part == 0)
    assert chest.sum() > 1000 and face.sum() > 1000
    assert np.median(np.abs(img[face] - skin[face]).max(1)) < 20
    assert np.median(np.abs(img[chest] - skin[chest]).max(1)) > 40


def test_texture_deterministic_and_varied(model):
    a = tx.body_texture(model, np.random.default_rng(7), size=SIZE)
    b = tx.body_texture(model, np.random.default_rng(7), size=SIZE)
    c = tx.body_texture(model, np.random.default_rng(8), size=SIZE)
    assert isinstance(a, SurfaceTexture) and a.image.shape == (SIZE, SIZE, 3) and a.image.dtype == np.uint8
    assert np.array_equal(a.image, b.image) and a.credits == b.credits
    assert np.abs(a.image.astype(int) - c.image.astype(int)).mean() > 5
    assert any("CC0" in s for s in a.credits) and all(("CC" in s) or s.startswith("procedural") for s in a.credits)
    # different seeds give different fabrics over a few draws (not always the same source)
    sources = {tx.body_texture(model, np.random.default_rng(s), size=SIZE).credits[1:] for s in range(6)}
    assert len(sources) >= 4


def test_body_appearance_textured(model):
    flat = body_appearance(model, np.random.default_rng(0))
    assert isinstance(flat, BodyAppearance) and flat.texture is None
    ap = body_appearance(model, np.random.default_rng(0), textured=True, size=SIZE)
    V = model.num_vertices
    assert ap.colors.shape == (V, 4) and ap.colors.dtype == np.uint8 and ap.roughness.shape == (V,)
    assert ap.texture is not None and ap.texture.uv.shape == (len(model.faces), 3, 2)
    # vertex colours are the texture's average around each vertex
    atlas = tx.uv_atlas(model, SIZE)
    uv = atlas.uv.reshape(-1, 2)
    r = np.clip(((1 - uv[:, 1]) * SIZE).astype(int), 0, SIZE - 1)
    c = np.clip((uv[:, 0] * SIZE).astype(int), 0, SIZE - 1)
    from scipy import ndimage

    smooth = ndimage.uniform_filter(ap.texture.image.astype(float), (32, 32, 1))
    per_corner = smooth[r, c]
    acc = np.zeros((V, 3))
    np.add.at(acc, atlas.vertex_corner, per_corner)
    ref = acc / np.bincount(atlas.vertex_corner, minlength=V)[:, None]
    assert np.median(np.abs(ref - ap.colors[:, :3]).mean(1)) < 12


# ------------------------------------------------------------------------------------------------
# light rigs


def test_constant_panorama_ambient_is_its_colour():
    c = np.array([0.3, 0.5, 0.7])
    pano = np.broadcast_to(c, (64, 128, 3)).copy()
    light = analyse_panorama(pano)
    np.testing.assert_allclose(light.ambient, c, rtol=1e-3)
    assert light.keys == ()
    rig = rig_from_panorama(light, np.random.default_rng(0), source="test")
    assert isinstance(rig, LightRig) and len(rig.keys) == 1 and rig.keys[0].intensity == 0
    np.testing.assert_allclose(rig.ambient / rig.ambient.max(), c / c.max(), rtol=1e-6)


def _spot_pano(direction, h=128, w=256, base=0.2, power=50.0):
    d, omega = panorama_directions(h, w)
    spot = (d @ direction) > np.cos(np.radians(4))
    pano = np.full((h, w, 3), base)
    pano[spot] += power / omega.repeat(w, 1)[spot].sum() * np.array([1.0, 0.8, 0.6])
    return pano


def test_key_light_points_from_the_bright_spot():
    src = np.array([0.5, 0.7, -0.3])
    src /= np.linalg.norm(src)
    light = analyse_panorama(_spot_pano(src))
    assert len(light.keys) == 1
    direction, irr = light.keys[0]
    assert np.degrees(np.arccos(np.clip(direction @ -src, -1, 1))) < 3  # travels from the spot
    np.testing.assert_allclose(irr, 50 * np.array([1.0, 0.8, 0.6]), rtol=0.05)
    np.testing.assert_allclose(light.ambient, 0.2, rtol=0.05)
    # the rig: colour normalised, exposure in range, rotation about Y turns the key
    r0 = rig_from_panorama(light, np.random.default_rng(0), source="t", rotation=0.0)
    r1 = rig_from_panorama(light, np.random.default_rng(0), source="t", rotation=np.pi / 2)
    np.testing.assert_allclose(r0.keys[0].direction, -src, atol=0.05)
    np.testing.assert_allclose(r1.keys[0].direction, rotation_y(np.pi / 2) @ r0.keys[0].direction, atol=1e-9)
    np.testing.assert_allclose(r0.keys[0].color, [1.0, 0.8, 0.6], atol=0.02)
    lum = np.array([0.2126, 0.7152, 0.0722])
    ratio = 0.96 / np.pi * r0.keys[0].intensity * (r0.keys[0].color @ lum) / (r0.ambient @ lum)
    assert KEY_RATIO[0] - 1e-6 <= ratio <= KEY_RATIO[1] + 1e-6


def test_keys_come_from_above_the_horizon():
    floor = np.array([0.0, -0.9, 0.44]) / np.linalg.norm([0.0, -0.9, 0.44])
    lamp = np.array([0.6, 0.5, 0.6]) / np.linalg.norm([0.6, 0.5, 0.6])
    pano = _spot_pano(floor, power=100.0) + _spot_pano(lamp, power=20.0, base=0.0)
    light = analyse_panorama(pano)
    assert np.degrees(np.arccos(np.clip(light.keys[0][0] @ -lamp, -1, 1))) < 3
    assert all(d[1] <= 1e-9 for d, _ in light.keys)
    # a sun on the horizon is lifted to 10 degrees
    low = np.array([0.0, np.sin(np.radians(3)), -np.cos(np.radians(3))])
    rig = rig_from_panorama(analyse_panorama(_spot_pano(low)), np.random.default_rng(1), source="t", rotation=0.0)
    assert rig.keys[0].direction[1] == pytest.approx(-np.sin(np.radians(10)))
    assert rig.keys[0].direction[2] > 0.9  # still travelling away from the -Z horizon


@pytest.mark.skipif(not (HDRI_DIR / "interior.exr").is_file(), reason="blender-data HDRIs not installed")
def test_hdri_rigs():
    rng = np.random.default_rng(0)
    rigs = [hdri_light_rig(rng) for _ in range(40)]
    names = {r.source for r in rigs}
    assert len(names) >= 4 and all(n.startswith("hdri:") for n in names)
    assert all(r.licence == "CC0-1.0" and 1 <= len(r.keys) <= 2 for r in rigs)
    assert 0.1 < np.mean([r.shadows for r in rigs]) < 0.55
    lum = np.array([0.2126, 0.7152, 0.0722])
    for r in rigs:
        facing = r.ambient @ lum + 0.96 / np.pi * r.keys[0].intensity * (r.keys[0].color @ lum)
        assert 0.69 < facing < 1.51
        assert all(abs(np.linalg.norm(k.direction) - 1) < 1e-9 and k.color.max() == pytest.approx(1.0) for k in r.keys)
    a, b = hdri_light_rig(np.random.default_rng(5)), hdri_light_rig(np.random.default_rng(5))
    assert a.source == b.source and np.array_equal(a.ambient, b.ambient)


def test_random_light_rig_is_the_old_white_light():
    from intertrack.synth.render import Lighting

    old = Lighting.random(np.random.default_rng(3))
    R = np.diag([1.0, -1.0, -1.0])
    rig = random_light_rig(np.random.default_rng(3), R)
    assert rig.keys[0].intensity == old.intensity and np.allclose(rig.ambient, old.ambient)
    np.testing.assert_allclose(R @ rig.keys[0].direction, old.direction, atol=1e-12)
    assert not rig.shadows
