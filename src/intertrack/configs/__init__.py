"""Presets of the tracker's settings."""

from intertrack.configs.presets import PRESETS, apply_preset

__all__ = ["PRESETS", "apply_preset"]
