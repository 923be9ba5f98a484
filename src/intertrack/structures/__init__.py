"""Typed containers shared by the pipeline stages."""

from intertrack.structures.body import BodyOutput, BodyParams
from intertrack.structures.camera import Camera, validate_intrinsics

__all__ = ["BodyOutput", "BodyParams", "Camera", "validate_intrinsics"]
