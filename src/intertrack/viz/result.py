"""Moved: the result format is :mod:`intertrack.data.result`, beside the other file formats. This
name stays because the README names ``intertrack.viz.result.TrackResult``; new code imports
``intertrack.data.result``."""

from intertrack.data.result import HUMAN_KEYS, OBJECT_POSE_KEYS, TrackResult

__all__ = ["HUMAN_KEYS", "OBJECT_POSE_KEYS", "TrackResult"]
