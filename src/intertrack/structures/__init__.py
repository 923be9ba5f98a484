"""Typed containers shared by the pipeline stages."""

from intertrack.structures.body import BodyOutput, BodyParams
from intertrack.structures.camera import Camera, validate_intrinsics
from intertrack.structures.sequence import Frame, HumanGT, ObjectGT

__all__ = ["BodyOutput", "BodyParams", "Camera", "Frame", "HumanGT", "ObjectGT", "validate_intrinsics"]
