import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from intertrack.structures import Camera
from intertrack.synth.render import Lighting, Renderer, random_background


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(Camera.from_fov(160, 120, 60))
    yield r
    r.close()


def _mesh(ext, centre, color):
    m = trimesh.creation.box(extents=ext)
    m.apply_translation(centre)
    return m.vertices, m.faces, np.tile(color, (len(m.vertices), 1)).astype(np.uint8)


def test_masks_and_depth_agree_with_geometry(renderer):
    human = _mesh((0.5, 1.6, 0.3), (0.0, 0.0, 3.0), [200, 150, 120, 255])
    obj = _mesh((0.4, 0.3, 0.2), (0.25, 0.1, 2.6), [50, 100, 200, 255])
    rng = np.random.default_rng(0)
    f = renderer.render(human, obj, lighting=Lighting.random(rng), background=random_background(rng, 120, 160))
    cam = renderer.camera
    # projected object corners fall inside the full object mask
    uv = cam.project(torch.tensor(obj[0])).numpy()
    c = uv.mean(0)
    shrunk = c + 0.95 * (uv - c)  # a hair inside the silhouette's corners
    inside = [f.object_full_mask[round(v), round(u)] for u, v in shrunk]  # pixel i is centred at i
    assert all(inside)
    assert not (f.object_mask & ~f.object_full_mask).any()  # visible part inside the full one
    assert not (f.human_mask & f.object_mask).any()
    # the object is in front: it hides part of the human, nothing hides the object
    assert f.object_mask.sum() == f.object_full_mask.sum()
    # the human box's silhouette is the projection of its front face, minus what the object hides
    front = np.zeros((120, 160), bool)
    uvh = cam.project(torch.tensor(human[0])).numpy()
    u0, v0 = np.floor(uvh.min(0)).astype(int)
    u1, v1 = np.ceil(uvh.max(0)).astype(int)
    front[max(v0, 0) : v1, max(u0, 0) : u1] = True
    union = f.human_mask | f.object_mask
    iou = (union & front).sum() / (union | front).sum()
    assert iou > 0.75
    # depth: the object's front face is at z = 2.5
    d = f.depth[f.object_mask]
    assert abs(np.median(d) - 2.5) < 0.01
    assert f.rgb.dtype == np.uint8 and f.rgb.shape == (120, 160, 3)


def test_rendering_is_deterministic(renderer):
    human = _mesh((0.5, 1.6, 0.3), (0.0, 0.0, 3.0), [200, 150, 120, 255])
    obj = _mesh((0.4, 0.3, 0.2), (0.25, 0.1, 2.6), [50, 100, 200, 255])
    a = renderer.render(human, obj, lighting=Lighting(np.array([0.0, 0.5, 1.0])))
    b = renderer.render(human, obj, lighting=Lighting(np.array([0.0, 0.5, 1.0])))
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)


@pytest.mark.parametrize("color", [(128, 128, 128), (12, 12, 12), (40, 90, 200), (250, 235, 215)])
def test_flat_srgb_colour_renders_as_itself_under_neutral_light(renderer, color):
    """Vertex colours are sRGB: under unit white ambient light and no key light (Lighting.neutral)
    a flat colour renders as itself (a linear reading of 128 would render as 186)."""
    wall = _mesh((2.0, 2.0, 0.1), (0.0, 0.0, 3.0), [*color, 255])
    tiny = _mesh((0.01, 0.01, 0.01), (5.0, 5.0, 3.0), [0, 0, 0, 255])  # out of view
    f = renderer.render(wall, tiny, lighting=Lighting.neutral())
    px = f.rgb[f.human_mask].astype(int)
    assert f.human_mask.sum() > 1000
    assert np.abs(px - np.array(color)).max() <= 1


def test_materials_are_non_metallic_with_a_roughness_per_vertex_group(renderer):
    v, faces, colors = _mesh((0.5, 0.5, 0.5), (0.0, 0.0, 3.0), [200, 150, 120, 255])
    rough = np.where(v[:, 0] > 0, 0.55, 0.9)
    prims = renderer._primitives(v, faces, colors, rough)
    assert {round(p.material.roughnessFactor, 2) for p in prims} == {0.55, 0.9}
    assert all(p.material.metallicFactor == 0 for p in prims)
    assert sum(len(p.positions) for p in prims) == 3 * len(faces)


def test_silhouette_edges_are_blended_with_the_background(renderer):
    """The colour pass is anti-aliased and composited by its coverage: along a silhouette there are
    pixels strictly between the foreground and background colours (a depth > 0 test leaves none),
    only there, while the masks stay hard."""
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.2))
    box.apply_transform(trimesh.transformations.rotation_matrix(0.4, [0, 0, 1]))  # edges off the pixel grid
    box.apply_translation((0.0, 0.0, 3.0))
    white = (box.vertices, box.faces, np.full((len(box.vertices), 4), 255, np.uint8))
    tiny = _mesh((0.01, 0.01, 0.01), (5.0, 5.0, 3.0), [0, 0, 0, 255])
    bg = np.full((120, 160, 3), 40, np.uint8)
    f = renderer.render(white, tiny, lighting=Lighting.neutral(), background=bg)
    g = f.rgb[..., 0].astype(int)
    mixed = (g > 40) & (g < 255)
    edge = ndimage.binary_dilation(f.human_mask) & ~ndimage.binary_erosion(f.human_mask)
    assert mixed.sum() > 0.5 * (edge & ~f.human_mask).sum()  # most of the silhouette's outer ring
    assert not (mixed & ~edge).any()  # blending happens only at the silhouette
    assert (g[ndimage.binary_erosion(f.human_mask)] == 255).all() and (g[~ndimage.binary_dilation(f.human_mask)] == 40).all()


def test_lighting_fixed_in_the_world_turns_with_the_camera():
    light = Lighting(np.array([0.0, 0.0, 1.0]))
    R = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])[:3, :3]
    np.testing.assert_allclose(light.rotated(R).direction, R @ [0.0, 0.0, 1.0])
    assert light.rotated(R).intensity == light.intensity


def test_shader_programs_compile_once_per_context(renderer):
    """pyrender's program cache keys on a context pointer object that OSMesa makes anew on every
    call: unpatched, every pass of every frame compiled new programs and kept them (11 MB a frame)."""
    human = _mesh((0.5, 1.6, 0.3), (0.0, 0.0, 3.0), [200, 150, 120, 255])
    obj = _mesh((0.4, 0.3, 0.2), (0.25, 0.1, 2.6), [50, 100, 200, 255])
    light = Lighting(np.array([0.0, 0.5, 1.0]), shadows=True)
    cache = renderer._renderer._renderer._program_cache
    renderer.render(human, obj, lighting=light)
    n = len(cache._program_cache)
    for dx in (0.01, 0.02, 0.03):
        renderer.render((human[0] + [dx, 0, 0], *human[1:]), obj, lighting=light)
    assert len(cache._program_cache) == n
    renderer.reset()  # a new context gets a cache that works the same way
    cache = renderer._renderer._renderer._program_cache
    renderer.render(human, obj, lighting=light)
    n = len(cache._program_cache)
    renderer.render(human, obj, lighting=light)
    assert 0 < n == len(cache._program_cache)
