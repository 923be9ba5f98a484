"""Open any supported sequence, and write any of them as ``intertrack-seq/1``."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from tqdm import tqdm

from intertrack.data.files import FormatError
from intertrack.data.sequence import IntertrackSequence, SequenceWriter

__all__ = ["export_sequence", "open_sequence"]


def open_sequence(path: str | os.PathLike, **kwargs):
    """An ``intertrack-seq/1`` folder (has ``sequence.json``) or a BEHAVE sequence folder (has
    ``t*`` frame folders with ``k*.color.jpg``); ``kwargs`` go to the reader."""
    p = Path(path)
    if (p / "sequence.json").is_file():
        return IntertrackSequence(p, **kwargs)
    if p.is_dir() and any(p.glob("t*/k*.color.*")):
        from intertrack.data.behave import BehaveSequence

        return BehaveSequence(p, **kwargs)
    raise FormatError(
        f"{p}: neither an intertrack sequence (sequence.json) nor a BEHAVE sequence (t*/k*.color.jpg); "
        "for a plain video use `intertrack import video`"
    )


def export_sequence(source, out: str | os.PathLike, *, with_gt: bool = True, progress: bool = True) -> Path:
    """Write ``source`` (any reader) as an ``intertrack-seq/1`` folder at ``out``."""
    meta = dataclasses.replace(source.meta)
    writer = SequenceWriter(out, meta)
    for i in tqdm(range(len(source)), desc=f"export {Path(out).name}", disable=not progress, unit="frame"):
        f = source.frame(i)
        writer.write_frame(i, f.rgb, f.human_mask, f.object_mask, object_full_mask=f.object_full_mask, depth=f.depth)
    if with_gt:
        h = source.gt_human()
        if h is not None:
            writer.write_gt_human(h.vertices, h.faces, h.joints, h.params)
        o = source.gt_object()
        if o is not None:
            writer.write_gt_object(o)
    return writer.finish()
