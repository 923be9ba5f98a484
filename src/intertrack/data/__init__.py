"""Readers and writers: the intertrack sequence format, BEHAVE, plain videos, the tracking result."""

from intertrack.data.behave import BehaveSequence
from intertrack.data.convert import export_sequence, open_sequence
from intertrack.data.files import FormatError
from intertrack.data.result import TrackResult
from intertrack.data.sequence import (
    FORMAT,
    IntertrackSequence,
    SequenceMeta,
    SequenceWriter,
    read_sequence,
    validate_sequence,
)
from intertrack.data.video import VideoSequence, parse_intrinsics

__all__ = [
    "FORMAT",
    "BehaveSequence",
    "FormatError",
    "IntertrackSequence",
    "SequenceMeta",
    "SequenceWriter",
    "TrackResult",
    "VideoSequence",
    "export_sequence",
    "open_sequence",
    "parse_intrinsics",
    "read_sequence",
    "validate_sequence",
]
