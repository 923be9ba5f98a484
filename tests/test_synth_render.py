import numpy as np
import pytest
import torch
import trimesh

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
