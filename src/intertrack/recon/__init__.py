"""Per-frame reconstruction sources: HDM (later) and the ``noisy-gt`` benchmark source."""

from intertrack.recon.corruption import PointCorruption, corrupt_points

__all__ = ["PointCorruption", "corrupt_points"]
