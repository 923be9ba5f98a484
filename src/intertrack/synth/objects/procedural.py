"""Procedural shapes per category (parametric parts), for diversity and for categories the real
catalogs lack. Every shape is built in the canonical frame (Y up, +Z front, metres, centred) and
is fully determined by its category and seed (instance id ``proc-<category>-<seed>``)."""

from __future__ import annotations

import numpy as np
import trimesh

from intertrack.synth.objects.canonical import CATEGORIES, ObjectInstance, canonicalize

__all__ = ["BUILDERS", "procedural_instance"]


def _box(ext, centre, color) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=ext)
    m.apply_translation(centre)
    m.visual.vertex_colors = np.tile(color, (len(m.vertices), 1))
    return m


def _cyl(radius, height, centre, color, *, axis="y", sections=24) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    if axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    elif axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation(centre)
    m.visual.vertex_colors = np.tile(color, (len(m.vertices), 1))
    return m


def _color(rng: np.random.Generator, lo: int = 40, hi: int = 230) -> np.ndarray:
    return np.array([*rng.integers(lo, hi, 3), 255], dtype=np.uint8)


def _join(parts) -> trimesh.Trimesh:
    return trimesh.util.concatenate(parts)


def chair(rng):
    w, d = rng.uniform(0.4, 0.55), rng.uniform(0.4, 0.55)
    seat_h, back_h, t, leg = rng.uniform(0.42, 0.5), rng.uniform(0.35, 0.55), rng.uniform(0.03, 0.06), rng.uniform(0.025, 0.045)
    c_seat, c_leg = _color(rng), _color(rng)
    parts = [_box((w, t, d), (0, seat_h, 0), c_seat)]
    for sx in (-1, 1):
        for sz in (-1, 1):
            parts.append(_box((leg, seat_h, leg), (sx * (w / 2 - leg / 2), seat_h / 2, sz * (d / 2 - leg / 2)), c_leg))
    # the back rises at the rear (-Z): one sits facing +Z
    parts.append(_box((w, back_h, t), (0, seat_h + back_h / 2, -d / 2 + t / 2), c_seat))
    return _join(parts)


def table(rng):
    w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.5, 0.9), rng.uniform(0.65, 0.78)
    t, leg = rng.uniform(0.025, 0.05), rng.uniform(0.04, 0.07)
    c_top, c_leg = _color(rng), _color(rng)
    parts = [_box((w, t, d), (0, h - t / 2, 0), c_top)]
    for sx in (-1, 1):
        for sz in (-1, 1):
            parts.append(_box((leg, h - t, leg), (sx * (w / 2 - leg), (h - t) / 2, sz * (d / 2 - leg)), c_leg))
    return _join(parts)


def stool(rng):
    h, r = rng.uniform(0.42, 0.75), rng.uniform(0.15, 0.22)
    c_seat, c_leg = _color(rng), _color(rng)
    parts = [_cyl(r, 0.04, (0, h - 0.02, 0), c_seat)]
    n = int(rng.integers(3, 5))
    for k in range(n):
        a = 2 * np.pi * k / n
        parts.append(_cyl(0.018, h - 0.04, (0.75 * r * np.cos(a), (h - 0.04) / 2, 0.75 * r * np.sin(a)), c_leg, sections=8))
    return _join(parts)


def box(rng):
    ext = (rng.uniform(0.25, 0.6), rng.uniform(0.15, 0.45), rng.uniform(0.2, 0.5))
    return _box(ext, (0, 0, 0), _color(rng, 120, 220))


def monitor(rng):
    w = rng.uniform(0.45, 0.7)
    h = w * rng.uniform(0.55, 0.65)
    t, stand_h = rng.uniform(0.02, 0.05), rng.uniform(0.08, 0.15)
    c_frame, c_screen = _color(rng, 10, 80), np.array([15, 15, 25, 255], np.uint8)
    parts = [
        _box((w, h, t), (0, stand_h + h / 2, 0), c_frame),
        _box((w * 0.94, h * 0.9, 0.004), (0, stand_h + h / 2, t / 2 + 0.002), c_screen),  # screen faces +Z
        _box((0.05, stand_h, 0.04), (0, stand_h / 2, -t), c_frame),
        _box((w * 0.4, 0.015, 0.18), (0, 0.0075, -t), c_frame),
    ]
    return _join(parts)


def backpack(rng):
    w, h, d = rng.uniform(0.26, 0.34), rng.uniform(0.38, 0.5), rng.uniform(0.14, 0.22)
    c, c2 = _color(rng), _color(rng)
    body = trimesh.creation.capsule(height=h - w, radius=w / 2, count=[16, 16])
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    body.apply_scale([1.0, 1.0, d / w])
    body.visual.vertex_colors = np.tile(c, (len(body.vertices), 1))
    parts = [body, _box((w * 0.7, h * 0.35, 0.05), (0, -h * 0.15, d / 2), c2)]  # front pocket at +Z
    for sx in (-1, 1):  # shoulder straps at the back (-Z)
        parts.append(_box((0.05, h * 0.8, 0.02), (sx * w * 0.25, 0, -d / 2 - 0.01), c2))
    parts.append(_cyl(0.012, 0.12, (0, h / 2 + 0.01, 0), c2, axis="x", sections=8))  # top handle
    return _join(parts)


def suitcase(rng):
    w, h, d = rng.uniform(0.35, 0.5), rng.uniform(0.5, 0.75), rng.uniform(0.2, 0.3)
    c, c2 = _color(rng), _color(rng, 10, 60)
    parts = [_box((w, h, d), (0, 0, 0), c)]
    parts.append(_box((0.14, 0.02, 0.03), (0, h / 2 + 0.03, 0), c2))  # handle on top
    for sx in (-1, 1):
        parts.append(_box((0.02, 0.04, 0.03), (sx * 0.06, h / 2 + 0.01, 0), c2))
        parts.append(_cyl(0.025, 0.02, (sx * (w / 2 - 0.04), -h / 2 - 0.02, -d / 2 + 0.04), c2, axis="x", sections=12))
    return _join(parts)


def trashbin(rng):
    r_top, h = rng.uniform(0.13, 0.22), rng.uniform(0.3, 0.7)
    r_bot = r_top * rng.uniform(0.75, 1.0)
    c = _color(rng)
    n = 24
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    top = np.stack([r_top * np.cos(a), np.full(n, h), r_top * np.sin(a)], 1)
    bot = np.stack([r_bot * np.cos(a), np.zeros(n), r_bot * np.sin(a)], 1)
    inner_top = top * [0.95, 1, 0.95]
    inner_bot = bot * [0.95, 1, 0.95] + [0, 0.02, 0]
    v = np.concatenate([top, bot, inner_top, inner_bot, [[0, 0, 0], [0, 0.02, 0]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i]]  # outer wall
        f += [[2 * n + i, 3 * n + j, 2 * n + j], [2 * n + i, 3 * n + i, 3 * n + j]]  # inner wall
        f += [[i, 2 * n + j, j], [i, 2 * n + i, 2 * n + j]]  # rim
        f += [[4 * n, n + j, n + i], [4 * n + 1, 3 * n + i, 3 * n + j]]  # bottoms
    m = trimesh.Trimesh(v, np.array(f), process=False)
    m.visual.vertex_colors = np.tile(c, (len(v), 1))
    return m


def ball(rng):
    m = trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(0.1, 0.15))
    c1, c2 = _color(rng), _color(rng)
    stripes = (np.floor((m.vertices[:, 1] / np.ptp(m.vertices[:, 1]) + 0.5) * 6) % 2).astype(bool)
    m.visual.vertex_colors = np.where(stripes[:, None], c1, c2)
    return m


def toolbox(rng):
    w, h, d = rng.uniform(0.35, 0.55), rng.uniform(0.15, 0.25), rng.uniform(0.18, 0.25)
    c, c2 = _color(rng), _color(rng, 10, 80)
    parts = [_box((w, h, d), (0, 0, 0), c), _box((w * 1.01, 0.02, d * 1.01), (0, h / 2 - 0.01, 0), c2)]
    hh = rng.uniform(0.05, 0.08)
    for sx in (-1, 1):
        parts.append(_box((0.02, hh, 0.02), (sx * w * 0.2, h / 2 + hh / 2, 0), c2))
    parts.append(_cyl(0.012, w * 0.42, (0, h / 2 + hh, 0), c2, axis="x", sections=10))
    return _join(parts)


BUILDERS = {"chair": chair, "table": table, "stool": stool, "box": box, "monitor": monitor, "backpack": backpack,
            "suitcase": suitcase, "trashbin": trashbin, "ball": ball, "toolbox": toolbox}  # fmt: skip
assert set(BUILDERS) == set(CATEGORIES)


def procedural_instance(category: str, seed: int) -> ObjectInstance:
    """The procedural shape ``proc-<category>-<seed>`` (CC0: generated by this code)."""
    if category not in BUILDERS:
        raise ValueError(f"no procedural shapes for {category!r}; categories: {', '.join(BUILDERS)}")
    rng = np.random.default_rng([sum(map(ord, category)), seed])
    mesh = canonicalize(BUILDERS[category](rng))
    return ObjectInstance(f"proc-{category}-{seed}", category, mesh, source="procedural", licence="CC0-1.0",
                          attribution="procedural shape generated by intertrack", meta={"seed": seed})  # fmt: skip
