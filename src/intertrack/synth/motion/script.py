"""Interaction scripts: for every frame, a reference body pose and placement, the object's pose,
and which body parts touch the object.

World frame: Y up, the ground at y = 0, the person starts at the origin facing +Z. Families:
``carry`` (lift, carry, put down), ``sit`` (sit down on and get up), ``push`` (push the object
along the ground while turning it) and ``hold`` (hold it at the chest and turn it). Objects move
only while held or pushed; otherwise they rest on the ground.

Timing: each family's whole motion lasts :data:`DURATIONS` seconds, played at real speed whatever
the frame count; a script is a window of ``num_frames`` frames at ``fps`` of it, chosen by the
random generator among the windows whose middle frame has contact (a window longer than the motion
holds the first and last poses around it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from intertrack.synth.objects.canonical import ObjectInstance

__all__ = ["DURATIONS", "FAMILIES", "InteractionScript", "make_script", "min_jerk", "smoothstep"]

FAMILIES: dict[str, tuple[str, ...]] = {
    "box": ("carry", "hold"), "backpack": ("carry",), "suitcase": ("carry",), "toolbox": ("carry",),
    "trashbin": ("carry",), "ball": ("carry", "hold"), "chair": ("sit", "push"), "stool": ("sit",),
    "table": ("push",), "monitor": ("push", "hold"),
}  # fmt: skip
"""Which interaction families each category performs."""

DURATIONS: dict[str, float] = {"carry": 6.0, "hold": 4.0, "sit": 4.5, "push": 4.5}
"""Seconds of each family's whole motion at real speed (carry: squat and lift in about 2.7 s, carry
0.4-0.8 m in 1.2 s, put down; the peak speed of a carried object is about 1 m/s; over 5 s, the
lift and the walk's minimum-jerk profiles alone kept a toolbox's median acceleration over 1
cm/frame^2 at 15 fps)."""

STAND = {"spine": (3, 0, 0), "left_shoulder": (5, 15, 0), "right_shoulder": (5, 15, 0),
         "left_elbow": (15, 0, 0), "right_elbow": (15, 0, 0), "left_hip": (2, 3, 0), "right_hip": (2, 3, 0),
         "left_knee": (-3, 0, 0), "right_knee": (-3, 0, 0)}  # fmt: skip
REACH_LOW = {"spine": (40, 0, 0), "neck": (10, 0, 0), "left_shoulder": (70, 20, 0), "right_shoulder": (70, 20, 0),
             "left_elbow": (20, 0, 0), "right_elbow": (20, 0, 0), "left_hip": (75, 8, 0), "right_hip": (75, 8, 0),
             "left_knee": (-95, 0, 0), "right_knee": (-95, 0, 0), "left_ankle": (20, 0, 0), "right_ankle": (20, 0, 0)}  # fmt: skip
HOLD_CHEST = {"spine": (5, 0, 0), "left_shoulder": (40, 20, 0), "right_shoulder": (40, 20, 0),
              "left_elbow": (80, 0, 0), "right_elbow": (80, 0, 0), "left_hip": (2, 3, 0), "right_hip": (2, 3, 0),
              "left_knee": (-5, 0, 0), "right_knee": (-5, 0, 0)}  # fmt: skip
SIT = {"spine": (10, 0, 0), "left_shoulder": (20, 15, 0), "right_shoulder": (20, 15, 0),
       "left_elbow": (50, 0, 0), "right_elbow": (50, 0, 0), "left_hip": (88, 6, 0), "right_hip": (88, 6, 0),
       "left_knee": (-88, 0, 0), "right_knee": (-88, 0, 0)}  # fmt: skip
PUSH = {"spine": (25, 0, 0), "left_shoulder": (75, 15, 0), "right_shoulder": (75, 15, 0),
        "left_elbow": (25, 0, 0), "right_elbow": (25, 0, 0), "left_hip": (20, 3, 0), "right_hip": (20, 3, 0),
        "left_knee": (-20, 0, 0), "right_knee": (-20, 0, 0)}  # fmt: skip
# pushing on a horizontal top: forearms pronated (the twist's sign is per side), palms down
PUSH_TOP = {**PUSH, "left_shoulder": (50, 15, 0), "right_shoulder": (50, 15, 0), "left_elbow": (40, 0, 80),
            "right_elbow": (40, 0, -80), "left_wrist": (-20, 0, 0), "right_wrist": (-20, 0, 0)}  # fmt: skip


def smoothstep(x: np.ndarray) -> np.ndarray:
    """The cubic ease ``3 x^2 - 2 x^3`` on [0, 1] (clipped): zero velocity at both ends, but a jump in
    acceleration there (the scripts use :func:`min_jerk`)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def min_jerk(x: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile ``10 x^3 - 15 x^4 + 6 x^5`` on [0, 1] (clipped): zero velocity and
    acceleration at both ends, so that a motion made of such segments (keyframe blends, a lift, a
    walk) has continuous acceleration."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x * x)


def _gait_envelope(p: float) -> float:
    """Weight of a gait's swing at phase ``p`` in [0, 1] of the walk: ``sin^2(pi p)``, so that the
    legs start and stop swinging with zero velocity."""
    return float(np.sin(np.pi * np.clip(p, 0.0, 1.0)) ** 2)


def _blend(a: dict, b: dict, w: float) -> dict:
    keys = set(a) | set(b)
    z = (0.0, 0.0, 0.0)
    return {k: tuple((1 - w) * np.asarray(a.get(k, z)) + w * np.asarray(b.get(k, z))) for k in keys}


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@dataclass
class Contact:
    """Body part ``part`` ("left_hand", "right_hand", "buttocks") touches the object at frames
    ``frames``; for hands, at the canonical surface point ``anchor`` with outward ``normal``."""

    part: str
    frames: np.ndarray
    anchor: np.ndarray | None = None
    normal: np.ndarray | None = None


def _surface_anchor(obj: ObjectInstance, ideal: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The surface point of ``obj`` reached from ``ideal`` (canonical frame) moving against
    ``direction`` (a ray from outside), with its outward normal; the closest point as a fallback."""
    import trimesh

    d = direction / np.linalg.norm(direction)
    origin = ideal + d * 2.0
    locs, _, tri = obj.mesh.ray.intersects_location([origin], [-d])
    if len(locs):
        k = int(np.argmin(np.linalg.norm(locs - origin, axis=1)))
        n = obj.mesh.face_normals[tri[k]]
        return locs[k], n if n @ d > 0 else -n
    p, _, tri = trimesh.proximity.closest_point(obj.mesh, [ideal])
    return p[0], obj.mesh.face_normals[tri[0]]


@dataclass
class InteractionScript:
    family: str
    angles: list[dict]  # per frame: anatomical angles of the reference pose
    root_xz: np.ndarray  # (T, 2) pelvis position on the ground plane
    yaw: np.ndarray  # (T,) heading of the body about +Y
    pelvis_height: np.ndarray  # (T,) target pelvis height where scripted (sitting), else NaN
    R_obj: np.ndarray  # (T, 3, 3) object rotation, canonical -> world
    t_obj: np.ndarray  # (T, 3) object centre in the world
    contacts: list[Contact]
    moving: np.ndarray  # (T,) bool: the object moves at this frame or is off the ground (must be held/pushed)
    start_s: float = 0.0  # time of frame 0 after the start of the whole motion (negative: before it)

    @property
    def num_frames(self) -> int:
        return len(self.angles)

    def window(self, start: int, length: int, fps: float) -> InteractionScript:
        """Frames ``start`` ... ``start + length - 1`` of this script (at ``fps``)."""
        sl = slice(start, start + length)
        contacts = [Contact(c.part, c.frames[(c.frames >= start) & (c.frames < start + length)] - start, c.anchor, c.normal)
                    for c in self.contacts]  # fmt: skip
        return InteractionScript(self.family, self.angles[sl], self.root_xz[sl], self.yaw[sl], self.pelvis_height[sl],
                                 self.R_obj[sl], self.t_obj[sl], contacts, self.moving[sl],
                                 self.start_s + start / fps)  # fmt: skip


def _seat_height(obj: ObjectInstance) -> float:
    """Height above the object's bottom of the surface one sits on (the top of the central column)."""
    import trimesh

    v, _ = trimesh.sample.sample_surface(obj.mesh, 4000, seed=0)  # seeded: same seed, same bytes
    ext = obj.extents
    central = (np.abs(v[:, 0]) < 0.2 * ext[0]) & (np.abs(v[:, 2]) < 0.2 * ext[2])
    top = v[central, 1].max() if central.any() else v[:, 1].max()
    return float(top - v[:, 1].min())


def make_script(family: str, obj: ObjectInstance, num_frames: int, rng: np.random.Generator, *,
                fps: float = 15.0, context: int = 0) -> InteractionScript:  # fmt: skip
    """The interaction script of ``family`` with object ``obj``: ``num_frames`` frames at ``fps`` of
    its motion at real speed (:data:`DURATIONS`), a random window whose middle frame has contact.
    The same generator state gives the same motion for every ``num_frames``. ``context``: frames
    of the motion kept before and after the window (``num_frames + 2 * context`` in all, the window
    the same), for an optimisation whose first and last frames need neighbours."""
    if family not in DURATIONS:
        raise ValueError(f"unknown interaction family {family!r}")
    if num_frames < 1 or context < 0 or not fps > 0:
        raise ValueError(f"a script needs at least one frame, context >= 0 and a positive fps, got {num_frames} "
                         f"frames, context {context}, at {fps} fps")  # fmt: skip
    n = max(2, round(DURATIONS[family] * fps) + 1)  # frames of the whole motion
    # both draws are made for every frame count, so that the motion's own draws do not depend on it
    lead, pick = rng.uniform(), rng.uniform()
    offset = lead * max(0, num_frames - n)  # where the motion starts in a window longer than it
    frames = np.arange(-context, max(n, num_frames) + context)
    u = np.clip((frames - offset) / (n - 1), 0.0, 1.0)  # motion phase per frame
    full = _script(family, obj, u, rng)
    full.start_s = -(offset + context) / fps
    start = _window_start(full, num_frames, pick, context)
    return full.window(start - context, num_frames + 2 * context, fps)


def _window_start(script: InteractionScript, length: int, pick: float, context: int) -> int:
    """The first frame of the ``length``-frame window number ``pick`` (in [0, 1)) among those whose
    middle frame has contact (among all windows if none has), ``context`` frames off either end."""
    starts = np.arange(context, script.num_frames - context - length + 1)
    touching = np.zeros(script.num_frames, bool)
    for c in script.contacts:
        touching[c.frames] = True
    ok = starts[touching[starts + length // 2]]
    ok = ok if len(ok) else starts
    return int(ok[min(int(pick * len(ok)), len(ok) - 1)])


def _script(family: str, obj: ObjectInstance, u: np.ndarray, rng: np.random.Generator) -> InteractionScript:
    """The script of ``family`` at the motion phases ``u`` (T,) in [0, 1]."""
    T = len(u)
    ext = obj.extents
    half_h = ext[1] / 2
    yaw0 = rng.uniform(-0.3, 0.3)
    R_obj = np.repeat(_yaw(yaw0)[None], T, 0)
    angles: list[dict] = []
    root = np.zeros((T, 2))
    yaw = np.zeros(T)
    pelvis_h = np.full(T, np.nan)
    t_obj = np.zeros((T, 3))
    hands = np.zeros(T, bool)
    contacts: list[Contact] = []
    if family == "carry":
        d0 = 0.38 + ext[2] / 2  # the knees clear the object when squatting to lift it
        walk = rng.uniform(0.4, 0.8)
        down1, up1, carry_end, down2 = 0.2, 0.45, 0.65, 0.9
        for i, x in enumerate(u):
            if x < down1:
                w = min_jerk(x / down1)
                angles.append(_blend(STAND, REACH_LOW, w))
            elif x < up1:
                w = min_jerk((x - down1) / (up1 - down1))
                angles.append(_blend(REACH_LOW, HOLD_CHEST, w))
            elif x < carry_end:  # one gait cycle (two steps) over the 0.4-0.8 m walk
                p = (x - up1) / (carry_end - up1)
                e = _gait_envelope(p)
                g = np.sin(2 * np.pi * p)
                a = dict(HOLD_CHEST)
                # about the chest hold's legs (hips 2, knees -5 deg), which it starts and ends with;
                # each knee bends most when its hip swings back (a smooth (1 -+ g)^2 / 4, not a kink)
                a["left_hip"], a["right_hip"] = (2 + 20 * e * g, 3, 0), (2 - 20 * e * g, 3, 0)
                a["left_knee"] = (-5 - 15 * e * (1 - g) ** 2 / 4, 0, 0)
                a["right_knee"] = (-5 - 15 * e * (1 + g) ** 2 / 4, 0, 0)
                angles.append(a)
            elif x < down2:
                w = min_jerk((x - carry_end) / (down2 - carry_end))
                angles.append(_blend(HOLD_CHEST, REACH_LOW, w))
            else:
                angles.append(_blend(REACH_LOW, STAND, min_jerk((x - down2) / (1 - down2))))
            root[i, 1] = walk * min_jerk((x - up1) / (carry_end - up1))
        # the object: on the ground, lifted to the chest, carried, put down again
        lift = min_jerk((u - (down1 + 0.02)) / (up1 - down1 - 0.02)) * (1 - min_jerk((u - carry_end - 0.02) / (down2 - carry_end - 0.02)))
        height = half_h + lift * max(0.0, 1.05 - half_h - 0.1)
        t_obj[:, 1] = height
        t_obj[:, 2] = root[:, 1] + d0 - lift * (d0 - 0.28 - ext[2] / 2)
        hands = (u > down1 - 0.04) & (u < down2 + 0.04)
        sides = ["left_hand", "right_hand"]
    elif family == "hold":
        height = 1.05
        d0 = 0.28 + ext[2] / 2
        turn = rng.uniform(0.6, 1.1) * rng.choice([-1, 1])
        angles = [dict(HOLD_CHEST) for _ in u]
        t_obj[:] = [0.0, height, d0]
        R_obj = np.stack([_yaw(yaw0 + turn * np.sin(np.pi * x) ** 2) for x in u])  # out and back, still at both ends
        hands[:] = True
        sides = ["left_hand", "right_hand"]
    elif family == "sit":
        seat = _seat_height(obj)
        stand_z = ext[2] / 2 + 0.12
        down, up = 0.3, 0.7
        for i, x in enumerate(u):
            w = min_jerk(x / down) * (1 - min_jerk((x - up) / (1 - up - 0.05)))
            angles.append(_blend(STAND, SIT, w))
            root[i, 1] = stand_z * (1 - w) + 0.05 * w
            pelvis_h[i] = np.nan if w < 0.999 else seat + 0.08
        t_obj[:, 1] = half_h
        R_obj = np.repeat(np.eye(3)[None], T, 0)  # the chair faces +Z, as the person does
        yaw[:] = 0.0
        sit_frames = ~np.isnan(pelvis_h)
        contacts.append(Contact("buttocks", np.nonzero(sit_frames)[0]))
        sides = []
    elif family == "push":
        d0 = 0.35 + ext[2] / 2
        dist = rng.uniform(0.4, 0.9)
        turn = rng.uniform(-0.5, 0.5)
        start, end = 0.2, 0.85
        for i, x in enumerate(u):
            w = min_jerk(x / start)
            a = _blend(STAND, PUSH_TOP if obj.category == "table" else PUSH, w)
            if start <= x < end:
                p = (x - start) / (end - start)
                g = _gait_envelope(p) * np.sin(2 * np.pi * 2 * p)
                a["left_hip"], a["right_hip"] = (20 + 15 * g, 3, 0), (20 - 15 * g, 3, 0)
            angles.append(a)
            m = min_jerk((x - start) / (end - start))
            yaw[i] = turn * m
            root[i] = [0.0, dist * m]
        m = min_jerk((u - start) / (end - start))
        R_obj = np.stack([_yaw(a) for a in yaw])  # the object turns with the person pushing it
        fwd = np.stack([np.sin(yaw), np.cos(yaw)], 1)
        t_obj[:, [0, 2]] = root + d0 * fwd
        t_obj[:, 1] = half_h
        hands = u > start - 0.08
        sides = ["left_hand", "right_hand"]
    for side in sides:
        sign = 1.0 if side == "left_hand" else -1.0  # the body's left is +X, as the object's
        if family == "push" and obj.category == "table":  # palms on the top, near the near (-Z) edge
            ideal = np.array([sign * ext[0] / 4, ext[1] / 2, -ext[2] / 2 + min(0.1, ext[2] / 4)])
            direction = np.array([0.0, 1.0, 0.0])
        elif family == "push":  # both hands on the near (-Z) side (a backrest, a screen's back), just below the top
            ideal = np.array([sign * ext[0] / 4, ext[1] / 2 - 0.05, 0.0])
            direction = np.array([0.0, 0.0, -1.0])
        else:  # the object's left and right sides, at mid-height
            ideal = np.array([sign * ext[0] / 2, 0.0, 0.0])
            direction = np.array([sign, 0.0, 0.0])
        anchor, normal = _surface_anchor(obj, ideal, direction)
        contacts.append(Contact(side, np.nonzero(hands)[0], anchor, normal))
    # a frame moves the object if its pose differs from the previous or the next frame's
    step = np.linalg.norm(np.diff(t_obj, axis=0), axis=1) + np.linalg.norm(np.diff(R_obj, axis=0), axis=(1, 2))
    moving = np.zeros(T, bool)
    moving[1:] |= step > 0
    moving[:-1] |= step > 0
    moving |= hands & (t_obj[:, 1] > half_h + 1e-9)  # held off the ground, even while still
    return InteractionScript(family, angles, root, yaw, pelvis_h, R_obj, t_obj, contacts, moving)
