"""Metrics and evaluation protocols."""

from intertrack.eval.metrics import FScore, chamfer, fscore, fscore_from_distances, rotation_error
from intertrack.eval.protocols import (
    PROTOCOLS,
    Part,
    SequenceScores,
    evaluate_protocols,
    evaluate_sequence,
)

__all__ = [
    "PROTOCOLS",
    "FScore",
    "Part",
    "SequenceScores",
    "chamfer",
    "evaluate_protocols",
    "evaluate_sequence",
    "fscore",
    "fscore_from_distances",
    "rotation_error",
]
