"""Rooms, textured meshes, occluders, floor shadows, light rigs and cameras of the synthetic renderer."""

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from intertrack.structures import Camera
from intertrack.synth.camera import (
    CLOSE_DISTANCE,
    FAR_DISTANCE,
    FRONT_ARC_DEG,
    HANDHELD_SHIFT_M,
    HANDHELD_TREMOR_DEG,
    HANDHELD_WANDER_DEG,
    MAX_DISTANCE,
    _overflow,
    behave_like_camera,
    handheld_path,
    look_at,
    random_extrinsics,
    world_to_camera,
)
from intertrack.synth.render import Lighting, Renderer, RoomView, gaussian_blur_support
from intertrack.synth.room import (
    MARGIN,
    SH3D_DIR,
    FurnitureLibrary,
    RoomPart,
    _convex_overlap,
    _hull,
    _in_camera_region,
    build_room,
    place_occluder,
)
from intertrack.synth.shading import KeyLight, LightRig, SurfaceTexture

needs_sh3d = pytest.mark.skipif(not SH3D_DIR.is_dir(), reason="sweethome3d-furniture not installed")


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(Camera.from_fov(160, 120, 60))
    yield r
    r.close()


@pytest.fixture(scope="module")
def library():
    return FurnitureLibrary()


def _box(ext, centre, color=(200, 150, 120, 255)):
    m = trimesh.creation.box(extents=ext)
    m.apply_translation(centre)
    return m.vertices, m.faces, np.tile(color, (len(m.vertices), 1)).astype(np.uint8)


TINY = _box((0.01, 0.01, 0.01), (5.0, 5.0, 3.0), (0, 0, 0, 255))  # out of view

QUADRANTS = {"top_left": (200, 30, 30), "top_right": (30, 180, 60), "bottom_left": (12, 40, 200), "bottom_right": (250, 235, 215)}


def _quadrant_texture(faces):
    img = np.zeros((64, 64, 3), np.uint8)
    img[:32, :32], img[:32, 32:] = QUADRANTS["top_left"], QUADRANTS["top_right"]
    img[32:, :32], img[32:, 32:] = QUADRANTS["bottom_left"], QUADRANTS["bottom_right"]
    # corners (camera frame, y down): 0 bottom-left, 1 bottom-right, 2 top-right, 3 top-left as seen
    uv_corner = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)  # OpenGL: v = 0 is the bottom row
    return SurfaceTexture(uv_corner[faces], img)


def _quad(z=2.0, half=0.5):
    v = np.array([[-half, half, z], [half, half, z], [half, -half, z], [-half, -half, z]])  # y down: first two at the bottom
    f = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(v[1] - v[0], v[2] - v[0])
    if n[2] > 0:  # counter-clockwise seen from the camera: the normal points back at it (-z)
        f = f[:, ::-1].copy()
    return v, f


def test_texture_quadrants_render_where_expected_and_as_themselves(renderer):
    """A quad textured with four coloured quadrants (v = 0 the image's bottom row): each quadrant's
    colour appears in the matching quarter of the quad on screen, and under neutral light each texel
    renders as its own sRGB value (a dark blue too, where the piecewise sRGB decode would drift)."""
    v, f = _quad()
    tex = _quadrant_texture(f)
    out = renderer.render((v, f, None, 0.8, tex), TINY, lighting=Lighting.neutral())
    cam = renderer.camera
    uv = cam.project(torch.tensor(v)).numpy()
    u0, u1 = uv[:, 0].min(), uv[:, 0].max()
    r0, r1 = uv[:, 1].min(), uv[:, 1].max()
    assert out.human_mask.sum() > 0.9 * (u1 - u0) * (r1 - r0)
    for name, color in QUADRANTS.items():
        row = r0 + (0.25 if name.startswith("top") else 0.75) * (r1 - r0)
        col = u0 + (0.25 if name.endswith("left") else 0.75) * (u1 - u0)
        px = out.rgb[round(row) - 2 : round(row) + 3, round(col) - 2 : round(col) + 3].reshape(-1, 3).astype(int)
        assert np.abs(px - np.array(color)).max() <= 3, (name, px[0], color)


def test_textures_are_uploaded_once_and_reused_across_frames(renderer):
    v, f = _quad()
    tex = _quadrant_texture(f)
    a = renderer.render((v, f, None, 0.8, tex), TINY, lighting=Lighting.neutral())
    gl_tex = renderer._textures[id(tex)][1]
    texid = gl_tex._texid
    assert texid is not None
    b = renderer.render((v + np.array([0.05, 0, 0]), f, None, 0.8, tex), TINY, lighting=Lighting.neutral())  # new primitives
    assert renderer._textures[id(tex)][1] is gl_tex and gl_tex._texid == texid  # not deleted and uploaded again
    assert not np.array_equal(a.rgb, b.rgb)


def test_vertex_colours_multiply_a_texture(renderer):
    v, f = _quad()
    tex = SurfaceTexture(np.zeros((2, 3, 2), np.float32), np.full((4, 4, 3), 200, np.uint8))
    colors = np.tile([128, 255, 255, 255], (4, 1)).astype(np.uint8)
    out = renderer.render((v, f, colors, 0.8, tex), TINY, lighting=Lighting.neutral())
    px = out.rgb[out.human_mask].astype(int)
    np.testing.assert_allclose(np.median(px, 0), [200 * 128 / 255, 200, 200], atol=3)


def test_a_rig_is_seen_from_the_camera_with_coloured_ambient_and_two_keys(renderer):
    R = look_at(np.array([2.0, 1.5, 2.0]), np.zeros(3))
    keys = (KeyLight(np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.8, 0.6]), 2.0),
            KeyLight(np.array([1.0, 0.0, 0.0]), np.array([0.5, 0.5, 1.0]), 1.0))  # fmt: skip
    rig = LightRig(np.array([0.3, 0.2, 0.1]), keys, True, "test", "CC0-1.0")
    light = Lighting.from_rig(rig, R)
    np.testing.assert_allclose(light.direction, R @ [0.0, -1.0, 0.0])
    np.testing.assert_allclose(light.extra[0].direction, R @ [1.0, 0.0, 0.0])
    assert light.shadows and len(light.keys) == 2 and np.allclose(light.keys[1].color, [0.5, 0.5, 1.0])
    # turning to another camera keeps the light fixed in the world
    R2 = look_at(np.array([-2.0, 1.0, 1.0]), np.zeros(3))
    np.testing.assert_allclose(light.rotated(R2 @ R.T).extra[0].direction, R2 @ [1.0, 0.0, 0.0], atol=1e-12)
    # ambient alone (keys off): a white wall renders as 255 * ambient ** (1 / 2.2) per channel
    dark = Lighting(np.array([0.0, 0.0, 1.0]), 0.0, np.array([0.3, 0.2, 0.1]))
    wall = _box((2.0, 2.0, 0.1), (0.0, 0.0, 3.0), (255, 255, 255, 255))
    out = renderer.render(wall, TINY, lighting=dark)
    np.testing.assert_allclose(np.median(out.rgb[out.human_mask], 0), 255 * np.array([0.3, 0.2, 0.1]) ** (1 / 2.2), atol=2)
    # a coloured key adds its colour: the wall facing a red key light turns red
    red = Lighting(np.array([0.0, 0.0, 1.0]), 2.0, 0.0, np.array([1.0, 0.0, 0.0]))
    px = np.median(renderer.render(wall, TINY, lighting=red).rgb[out.human_mask], 0)
    assert px[0] > 150 and px[1] < 3 and px[2] < 3


def _flat_room_view(renderer, parts, lighting):
    return renderer.render_room(parts, lighting=lighting, floor_point=np.array([0.0, 1.0, 0.0]), floor_normal=np.array([0.0, -1.0, 0.0]))


def _floor_part(y=1.0, half=6.0, color=(180, 180, 180)):
    """A floor at camera-frame height ``y`` (camera y down, so the floor is below at +y), facing up (-y)."""
    v = np.array([[-half, y, 0.2], [half, y, 0.2], [half, y, 12.0], [-half, y, 12.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    if np.cross(v[1] - v[0], v[2] - v[0]) @ [0, -1, 0] < 0:
        f = f[:, ::-1].copy()
    return RoomPart(v, f, np.tile([*color, 255], (4, 1)).astype(np.uint8), 0.8, None, "floor")


def test_furniture_in_front_leaves_the_visible_masks_but_not_the_full_mask(renderer):
    """An occluder box between the camera and the object: its pixels leave object_mask (and
    human_mask), object_full_mask is the unoccluded object as without the room, depth is 0 there, the
    furniture shows there; elsewhere the masks and depth are those of the render without the room."""
    human = _box((0.5, 1.2, 0.3), (0.0, 0.0, 3.0))
    obj = _box((0.4, 0.3, 0.2), (0.1, 0.2, 2.6), (50, 100, 200, 255))
    occ_v, occ_f, occ_c = _box((0.3, 1.0, 0.2), (0.25, 0.5, 1.8), (20, 200, 20, 255))  # covers the object's right half
    parts = [_floor_part(), RoomPart(occ_v, occ_f, occ_c, 0.7, None, "furniture", True)]
    light = Lighting(np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5]), 2.0, 0.4)
    view = _flat_room_view(renderer, parts, light)
    plain = renderer.render(human, obj, lighting=light)
    f = renderer.render(human, obj, lighting=light, room=view)
    np.testing.assert_array_equal(f.object_full_mask, plain.object_full_mask)
    hidden = view.occluder_depth > 0
    assert (plain.object_mask & hidden).sum() > 30 and (plain.object_mask & ~hidden).sum() > 30  # partly occluded
    np.testing.assert_array_equal(f.object_mask, plain.object_mask & ~hidden)
    np.testing.assert_array_equal(f.human_mask, plain.human_mask & ~hidden)
    assert not (f.object_mask & ~f.object_full_mask).any()
    np.testing.assert_array_equal(f.depth, np.where(hidden, 0.0, plain.depth).astype(np.float32))
    occluded = plain.object_mask & hidden
    np.testing.assert_allclose(f.rgb[occluded], np.round(view.rgb[occluded]), atol=1)  # the furniture shows
    assert np.abs(f.rgb[occluded].astype(int) - plain.rgb[occluded]).max() > 50


def test_floor_shadow_darkens_the_floor_never_the_person(renderer):
    """A box standing on the floor under a light from above and behind the camera's right: the floor
    where the box's shadow falls (its base pushed along the light onto the floor) darkens towards the
    floor without that light; the box's pixels are the same as over a room without shadows; the masks
    hold only the box."""
    light = Lighting(np.array([-0.5, 1.0, 0.6]) / np.linalg.norm([-0.5, 1.0, 0.6]), 2.5, 0.3)
    view = _flat_room_view(renderer, [_floor_part()], light)
    person = _box((0.4, 1.0, 0.4), (0.0, 0.5, 4.0))  # stands on the floor (y = 1, camera frame y down)
    f = renderer.render(person, TINY, lighting=light, room=view)
    no_shadow = RoomView(view.rgb, view.rgb.copy(), view.floor, view.occluder_depth, view.floor_point, view.floor_normal)
    g = renderer.render(person, TINY, lighting=light, room=no_shadow)
    core = ndimage.binary_erosion(f.human_mask)  # (the silhouette's edge pixels blend with the shadowed floor)
    assert core.sum() > 200
    np.testing.assert_array_equal(f.rgb[core], g.rgb[core])
    np.testing.assert_array_equal(f.human_mask, g.human_mask)
    # where the shadow of the box's top-front edge lands: its centre pushed along the light to the floor
    d = light.direction
    top_centre = np.array([0.0, 0.0, 3.8])
    s = top_centre + d * (1.0 - top_centre[1]) / d[1]
    uv = renderer.camera.project(torch.tensor(s[None])).numpy()[0]
    u, v = round(uv[0]), round(uv[1])
    assert not f.human_mask[v, u] and view.floor[v, u]
    assert f.rgb[v, u].mean() < g.rgb[v, u].mean() - 15
    assert abs(f.rgb[v, u].mean() - view.rgb_unlit[v, u].mean()) < abs(f.rgb[v, u].mean() - view.rgb[v, u].mean())
    # far from the box the floor is untouched
    assert np.array_equal(f.rgb[-3, 3], g.rgb[-3, 3])


@pytest.mark.parametrize("sigma", [0.6, 2.3, 7.0])
def test_gaussian_blur_support_is_the_full_frame_filter_to_the_bit(sigma):
    """The floor shadows' blur on the box around the non-zero pixels: the same bytes as scipy's
    filter of the whole frame, for blobs in the middle, at the image's edges and corners, scattered
    pixels and an empty frame."""
    rng = np.random.default_rng(int(sigma * 10))
    h, w = 90, 120
    cases = []
    for y0, y1, x0, x1 in [(40, 50, 50, 70), (0, 8, 30, 40), (80, 90, 110, 120), (0, 90, 0, 5), (45, 46, 60, 61)]:
        img = np.zeros((h, w), np.float32)
        img[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0))
        cases.append(img)
    scattered = np.zeros((h, w), np.float32)
    scattered[rng.integers(0, h, 6), rng.integers(0, w, 6)] = 1.0
    cases += [scattered, np.zeros((h, w), np.float32)]
    for img in cases:
        np.testing.assert_array_equal(gaussian_blur_support(img, sigma), ndimage.gaussian_filter(img, sigma))


def _fake_interaction(rng):
    """Body-like points over 'frames': a 0.5 x 1.7 x 0.3 m column walking 0.8 m along +x, and a box carried."""
    t = np.linspace(0, 0.8, 10)
    body = np.concatenate([rng.uniform([-0.25, 0, -0.15], [0.25, 1.7, 0.15], (300, 3)) + np.array([x, 0, 0]) for x in t])
    obj = np.concatenate([rng.uniform([-0.2, 0.8, 0.2], [0.2, 1.1, 0.5], (100, 3)) + np.array([x, 0, 0]) for x in t])
    return body, obj


@needs_sh3d
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_room_is_closed_around_the_interaction_and_furniture_keeps_clear(library, seed):
    rng = np.random.default_rng(seed)
    body, obj = _fake_interaction(rng)
    pts = np.concatenate([body, obj])
    centre, facing = np.array([0.4, 0.0, 0.0]), 0.3
    room = build_room(np.random.default_rng(seed), library, pts, centre, facing, category="box")
    kinds = [p.kind for p in room.parts]
    assert kinds.count("floor") == 1 and kinds.count("wall") == 4 and kinds.count("ceiling") == 1
    assert 2 <= len(room.credits["furniture"]) <= 5, room.credits["furniture"]
    hull = _hull(pts[:, [0, 2]])
    inside = np.concatenate([pts, [[centre[0], 1.0, centre[2]]]]).mean(0)
    for p in room.parts:
        v, f = np.asarray(p.vertices), np.asarray(p.faces)
        if p.kind in ("floor", "wall", "ceiling", "trim"):  # wound to face the room's inside (back faces are culled)
            n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            assert np.all(np.einsum("ij,ij->i", n, inside - v[f[:, 0]]) > 0), p.kind
        else:
            assert v[:, 1].min() >= room.floor_y - 1e-6
    furniture = [p for p in room.parts if p.kind == "furniture"]
    for rect, credit in zip(room.footprints, room.credits["furniture"], strict=True):
        # each piece stands on the floor (its lowest part touches it), within its footprint
        mine = [p for p in furniture if _convex_overlap(rect, np.asarray(p.vertices)[:, [0, 2]].mean(0, keepdims=True))]
        assert mine and abs(min(np.asarray(p.vertices)[:, 1].min() for p in mine) - room.floor_y) < 1e-6
        assert not _convex_overlap(rect, hull)
        c = rect.mean(0)
        grown = c + (rect - c) * (1 + 2 * (MARGIN - 0.01) / np.linalg.norm(rect - c, axis=1).min())
        assert not _convex_overlap(grown, hull), credit["name"]
        assert not _in_camera_region(rect, centre[[0, 2]], facing, pad=0.3)
        assert not any(w in credit["name"].lower() for w in ("box", "crate", "chest"))  # not the sequence's category
        assert credit["licence"] and credit["attribution"] and credit["source"].startswith("sweethome3d-furniture:")
    assert room.credits["floor"]["licence"] in ("CC0-1.0", "CC-BY-3.0", "CC-BY-3.0-US")
    # every camera the rig may draw is inside the room and sees a closed room (no empty pixel)
    cam = behave_like_camera(160, 120)
    with Renderer(cam) as r:
        for k in range(3):
            R, eye = random_extrinsics(np.random.default_rng([seed, k]), centre, facing, points=pts, camera=cam)
            p0, n = room.floor_plane_in_camera(R, eye)
            view = r.render_room(room.parts_in_camera(R, eye), lighting=Lighting.neutral(), floor_point=p0, floor_normal=n)
            assert view.rgb.max(-1).min() > 0  # nothing culled away or missing: every pixel shows the room
            assert view.floor.mean() > 0.2


@needs_sh3d
def test_occluder_stands_between_the_camera_and_the_object(library):
    rng = np.random.default_rng(5)
    body, obj = _fake_interaction(rng)
    pts = np.concatenate([body, obj])
    centre, facing = np.array([0.4, 0.0, 0.0]), 0.0
    room = build_room(np.random.default_rng(5), library, pts, centre, facing)
    eye = np.array([0.4, 1.3, 3.0])
    occ = place_occluder(room, np.random.default_rng(6), library, eye, pts, obj)
    c = occ.credits["occluder"]
    assert c is not None and c["role"] == "occluder" and occ.credits["furniture"][-1] == c
    assert len(occ.parts) > len(room.parts) and room.credits["occluder"] is None  # the shared room is unchanged
    rect = occ.footprints[-1]
    assert not _convex_overlap(rect, _hull(pts[:, [0, 2]]))
    mid = rect.mean(0)
    assert obj[:, 2].max() < mid[1] < eye[2] - 0.3  # between them, not on the camera
    # its top hides the object's lower part from the camera and leaves its upper part in view: the
    # sight line to the object's low points passes below the top, the one to its upper part above it
    x = (eye[2] - mid[1]) / (eye[2] - obj[:, 2].mean())
    ray = lambda h: eye[1] + x * (h - eye[1])  # noqa: E731
    low, high = np.percentile(obj[:, 1], [10, 90])
    assert ray(low) < c["size_m"][1] < ray(high)


def _camera_scene():
    """A 320x240 BEHAVE-like camera, a fake interaction's points (N, 3 world) and its centre."""
    body, obj = _fake_interaction(np.random.default_rng(0))
    return behave_like_camera(320, 240), np.concatenate([body, obj]), np.array([0.4, 0.0, 0.0])


def test_cameras_are_behave_like_and_keep_the_interaction_in_frame():
    cam, pts, centre = _camera_scene()
    dists, closes = [], 0
    for k in range(60):
        g = np.random.default_rng(k)
        R, eye = random_extrinsics(g, centre, 0.0, points=pts, camera=cam)
        d = np.linalg.norm((eye - centre)[[0, 2]])
        dists.append(d)
        closes += d < FAR_DISTANCE[0]
        assert CLOSE_DISTANCE[0] - 1e-9 <= d <= MAX_DISTANCE + 1e-9 and 0.9 <= eye[1] <= 1.5
        az = np.degrees(np.arctan2(*(eye - centre)[[0, 2]]))
        assert abs(az) <= FRONT_ARC_DEG + 1e-6
        assert R[2] @ [0, 1, 0] <= 0.05  # looking level or slightly down
        assert _overflow(R, eye, pts, cam) <= 0.03 or d >= MAX_DISTANCE - 0.2
    assert 5 <= closes <= 30  # about a quarter closer views
    # a camera that cuts the person off backs away until they fit
    R0 = look_at(np.array([0.4, 1.0, 1.0]), np.array([0.4, 0.8, 0.0]))
    assert _overflow(R0, np.array([0.4, 1.0, 1.0]), pts, cam) > 0.1


def test_world_to_camera_puts_the_eye_at_the_origin_and_the_target_on_the_optical_axis():
    eye, target = np.array([1.5, 1.2, 2.0]), np.array([0.2, 0.8, -0.3])
    R = look_at(eye, target)
    M = world_to_camera(R, eye)
    assert M.shape == (4, 4) and np.allclose(M[3], [0, 0, 0, 1])
    to_cam = lambda x: M[:3, :3] @ x + M[:3, 3]  # noqa: E731
    assert np.allclose(to_cam(eye), 0, atol=1e-12)
    assert np.allclose(to_cam(target), [0, 0, np.linalg.norm(target - eye)], atol=1e-12)
    assert np.allclose(np.linalg.inv(M)[:3, 3], eye)  # the camera centre back in the world


def test_a_handheld_path_wanders_smoothly_about_the_fixed_camera_and_keeps_the_interaction_in_frame():
    cam, pts, centre = _camera_scene()
    for k in range(20):
        R, eye = random_extrinsics(np.random.default_rng(k), centre, 0.0, points=pts, camera=cam)
        R_t, eye_t, amp = handheld_path(np.random.default_rng(100 + k), R, eye, 64, 15.0, points=pts, camera=cam)
        assert R_t.shape == (64, 3, 3) and eye_t.shape == (64, 3)
        np.testing.assert_allclose(np.einsum("tij,tkj->tik", R_t, R_t), np.broadcast_to(np.eye(3), (64, 3, 3)), atol=1e-12)
        turn = np.degrees(np.arccos(np.clip((np.einsum("tij,ij->t", R_t, R) - 1) / 2, -1, 1)))  # angle to the fixed aim
        shift = np.linalg.norm(eye_t - eye, axis=1)
        assert 0 <= amp["wander_deg"] <= HANDHELD_WANDER_DEG[1] and amp["tremor_deg"] <= HANDHELD_TREMOR_DEG[1]
        assert turn.max() < 4 * (amp["wander_deg"] + amp["tremor_deg"]) + 1e-9 and shift.max() < 4 * HANDHELD_SHIFT_M[1]
        if amp["wander_deg"] > 0:
            assert turn.std() > 0 and np.ptp(shift) > 0  # it moves ...
            step = np.degrees(np.arccos(np.clip((np.einsum("tij,tij->t", R_t[1:], R_t[:-1]) - 1) / 2, -1, 1)))
            assert step.max() < 0.5 * turn.max() + 0.3  # ... smoothly: no frame jumps across the range
        limit = max(_overflow(R, eye, pts, cam), 0.03)
        assert max(_overflow(Ri, ei, pts, cam) for Ri, ei in zip(R_t, eye_t, strict=True)) <= limit + 1e-9
    # the same generator, the same path
    a = handheld_path(np.random.default_rng(7), R, eye, 16, 15.0)
    b = handheld_path(np.random.default_rng(7), R, eye, 16, 15.0)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_texture_rows_of_any_width_upload_straight(renderer):
    """A 3-texel-wide texture (RGB rows of 9 bytes, not a multiple of GL's 4-byte unpack alignment):
    its three columns render in order across the quad, the same from a fresh renderer."""
    v, f = _quad()
    img = np.zeros((3, 3, 3), np.uint8)
    img[:, 0], img[:, 1], img[:, 2] = (220, 20, 20), (20, 220, 20), (20, 20, 220)
    uv_corner = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tex = SurfaceTexture(uv_corner[f], img)
    out = renderer.render((v, f, None, 0.8, tex), TINY, lighting=Lighting.neutral())
    uv = renderer.camera.project(torch.tensor(v)).numpy()
    row = round(uv[:, 1].mean())
    for k, color in enumerate(img[0]):
        col = round(uv[:, 0].min() + (k + 0.5) / 3 * (uv[:, 0].max() - uv[:, 0].min()))
        assert np.abs(out.rgb[row, col].astype(int) - color).max() <= 3, (k, out.rgb[row, col], color)
    with Renderer(renderer.camera) as fresh:
        np.testing.assert_array_equal(fresh.render((v, f, None, 0.8, tex), TINY, lighting=Lighting.neutral()).rgb, out.rgb)


@needs_sh3d
def test_a_room_placed_by_a_pose_renders_as_the_room_moved_into_the_camera(library):
    """render_room(world parts, pose=...) (a moving camera) gives what the camera-frame parts give, and
    a second pose reuses the meshes it built."""
    cam, pts, centre = _camera_scene()
    room = build_room(np.random.default_rng(1), library, pts, centre, 0.0, category="box")
    with Renderer(cam) as r:
        for k in range(2):
            R, eye = random_extrinsics(np.random.default_rng(10 + k), centre, 0.0, points=pts, camera=cam)
            p0, n = room.floor_plane_in_camera(R, eye)
            still = r.render_room(room.parts_in_camera(R, eye), lighting=Lighting.neutral(), floor_point=p0, floor_normal=n)
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = R, -R @ eye
            moving = r.render_room(room.parts, lighting=Lighting.neutral(), floor_point=p0, floor_normal=n, pose=pose)
            if k == 0:
                meshes = r._room[1]
            assert r._room[1] is meshes  # built once for these parts
            assert np.abs(moving.rgb - still.rgb).mean() < 1.0
            assert (moving.floor == still.floor).mean() > 0.995
            both = (moving.occluder_depth > 0) & (still.occluder_depth > 0)
            assert ((moving.occluder_depth > 0) == (still.occluder_depth > 0)).mean() > 0.995
            assert np.abs(moving.occluder_depth[both] - still.occluder_depth[both]).max() < 1e-3
