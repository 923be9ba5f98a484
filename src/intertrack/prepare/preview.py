"""Previews of a prepared sequence: a contact sheet (``preview.png``) of evenly spaced frames
with the person (red) and object (green) masks overlaid, each tile labelled with its frame number
(the number ``--box-at`` takes), keyframes marked and frames that failed a check framed in
orange; and the picture written when a check stops the run (the last good mask beside the
failed one)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from intertrack.data.sequence import read_sequence
from intertrack.synth.preview import overlay

__all__ = ["contact_sheet", "grid_picture", "keyframe_picture", "qc_picture"]

ORANGE = (255, 150, 0)


def _label(tile: Image.Image, text: str, colour=(255, 255, 255)) -> None:
    d = ImageDraw.Draw(tile)
    d.rectangle([0, 0, 7 * len(text) + 6, 14], fill=(0, 0, 0))
    d.text((3, 2), text, fill=colour)


def _tile(rgb: np.ndarray, human: np.ndarray, obj: np.ndarray, width: int) -> Image.Image:
    im = Image.fromarray(overlay(rgb, human, obj, obj))
    return im.resize((width, max(1, round(im.height * width / im.width))), Image.BILINEAR)


def contact_sheet(seq: str | os.PathLike, out: str | os.PathLike | None = None, *, num: int = 8, tile_width: int = 320,
                  columns: int = 4) -> Path:  # fmt: skip
    """Write ``<out or seq>/preview.png`` for a prepared sequence (reads ``prepare`` in its
    sequence.json for keyframes and failed checks when present)."""
    s = read_sequence(seq, validate=False)
    info = s.meta.extra.get("prepare", {})
    keyframes = {int(k) for k in info.get("hints", {})}
    flagged = {int(k) for k in info.get("qc_failed", {})} | set(info.get("person_missing", []))
    idx = sorted(set(np.linspace(0, len(s) - 1, min(num, len(s))).round().astype(int).tolist()))
    tiles = []
    for i in idx:
        f = s.frame(i)
        t = _tile(f.rgb, f.human_mask, f.object_mask, tile_width)
        if i in flagged:
            ImageDraw.Draw(t).rectangle([0, 0, t.width - 1, t.height - 1], outline=ORANGE, width=4)
        _label(t, f"frame {i}" + (" key" if i in keyframes else "") + (" check!" if i in flagged else ""),
               ORANGE if i in flagged else (255, 255, 255))  # fmt: skip
        tiles.append(t)
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    th = tiles[0].height
    sheet = Image.new("RGB", (cols * tile_width, rows * th + 18), (0, 0, 0))
    for k, t in enumerate(tiles):
        sheet.paste(t, ((k % cols) * tile_width, 18 + (k // cols) * th))
    ImageDraw.Draw(sheet).text((4, 3), f"{s.root.name}: person red, object green; {len(s)} frames", fill=(255, 255, 255))
    dest = Path(out) if out else s.root
    dest.mkdir(parents=True, exist_ok=True)
    path = dest / "preview.png"
    sheet.save(path)
    return path


def qc_picture(path: str | os.PathLike, frame: int, prev_rgb: np.ndarray, prev_obj: np.ndarray, rgb: np.ndarray,
               obj: np.ndarray, human: np.ndarray, reason: str, *, tile_width: int = 480) -> Path:  # fmt: skip
    """The frame before (its accepted mask) beside the failed frame (its rejected mask), with the
    reason; full-size masks."""
    a = _tile(prev_rgb, np.zeros_like(prev_obj), prev_obj, tile_width)
    b = _tile(rgb, human, obj, tile_width)
    _label(a, f"frame {frame - 1}: last accepted")
    _label(b, f"frame {frame}: {reason[:60]}", ORANGE)
    im = Image.new("RGB", (2 * tile_width, a.height), (0, 0, 0))
    im.paste(a, (0, 0))
    im.paste(b, (tile_width, 0))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    im.save(p)
    return p


def grid_picture(rgb: np.ndarray, path: str | os.PathLike, *, step: int | None = None) -> Path:
    """``rgb`` with a labelled pixel grid, to read a box's x,y,w,h off."""
    h, w = rgb.shape[:2]
    step = step or (50 if max(w, h) <= 1000 else 100)
    im = Image.fromarray(rgb)
    d = ImageDraw.Draw(im)
    for x in range(0, w, step):
        d.line([(x, 0), (x, h)], fill=(255, 255, 0) if x % (2 * step) == 0 else (0, 255, 255), width=1)
        d.text((x + 2, 2), str(x), fill=(255, 255, 0))
    for y in range(0, h, step):
        d.line([(0, y), (w, y)], fill=(255, 255, 0) if y % (2 * step) == 0 else (0, 255, 255), width=1)
        d.text((2, y + 2), str(y), fill=(255, 255, 0))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    im.save(p)
    return p


def keyframe_picture(path: str | os.PathLike, frame: int, rgb: np.ndarray, obj: np.ndarray, note: str, *,
                     box: tuple[int, int, int, int] | None = None, clicks=()) -> Path:  # fmt: skip
    """A keyframe's object mask (green) over the full-size frame with a labelled pixel grid (to read
    ``--click`` points off), its box (yellow) and clicks (green +, red -), and ``note``."""
    im = Image.fromarray(overlay(rgb, np.zeros_like(obj), obj, obj))
    p = grid_picture(np.asarray(im), path)
    im = Image.open(p).convert("RGB")
    d = ImageDraw.Draw(im)
    if box is not None:
        x, y, w, h = box
        d.rectangle([x, y, x + w - 1, y + h - 1], outline=(255, 255, 0), width=2)
    for x, y, positive in clicks:
        c = (0, 255, 0) if positive else (255, 0, 0)
        d.line([(x - 6, y), (x + 6, y)], fill=c, width=2)
        if positive:
            d.line([(x, y - 6), (x, y + 6)], fill=c, width=2)
    _label(im, f"frame {frame}: {note[:90]}", ORANGE)
    im.save(p)
    return p
