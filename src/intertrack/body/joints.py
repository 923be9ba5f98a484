"""The 25 body joints shared by every body model (for pose features, e.g. TOPNet's human input)."""

from __future__ import annotations

JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "spine1",
    "spine2",
    "spine3",
    "neck",
    "head",
    "left_collar",
    "right_collar",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_foot",
    "right_foot",
    "nose",
)
"""Shared joint order. ``*_hand``: base of the middle finger; ``*_foot``: ball of the foot;
``nose``: the nose-tip vertex; ``spine1..3``: lower, middle and upper spine."""

NUM_JOINTS = len(JOINT_NAMES)
assert NUM_JOINTS == 25
