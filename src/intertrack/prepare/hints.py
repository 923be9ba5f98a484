"""The user's object hints: ``--box x,y,w,h`` (frame 0), ``--box-at FRAME:x,y,w,h`` (keyframes,
repeatable), ``--mask PATH`` (an object mask image for frame 0) and ``--click FRAME:x,y[,+|-]``
(a point on the object, ``+``, the default, or on something that is not the object, ``-``;
repeatable: every frame with clicks becomes a keyframe), all in pixels of the full video frame;
parsed and checked against the frame before any work starts."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from intertrack.data.files import FormatError
from intertrack.errors import UserError

__all__ = ["Hint", "box_around", "parse_box", "parse_click", "parse_hints"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Hint:
    """A keyframe hint: a box (x, y, w, h), a mask image, or neither (the propagated mask), and the
    clicks (x, y, positive) that correct it, in full-frame pixels."""

    frame: int
    box: tuple[int, int, int, int] | None = None
    mask: str | None = None
    clicks: tuple[tuple[int, int, bool], ...] = ()

    def to_json(self) -> dict:
        d: dict = {"box": list(self.box)} if self.box is not None else {"mask": self.mask} if self.mask else {}
        if self.clicks:
            d["clicks"] = [[x, y, "+" if p else "-"] for x, y, p in self.clicks]
        return d


def box_around(mask: np.ndarray, pad: float = 0.05) -> tuple[int, int, int, int]:
    """(x, y, w, h) of a box around the mask's pixels, grown by ``pad`` of its size and 3 px on each
    side (clipped at the frame's top-left): the box a user would draw around the object."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        raise ValueError("box_around: empty mask")
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    mw, mh = int(pad * (x1 - x0)) + 3, int(pad * (y1 - y0)) + 3
    return int(max(0, x0 - mw)), int(max(0, y0 - mh)), int(x1 - x0 + 1 + 2 * mw), int(y1 - y0 + 1 + 2 * mh)


def parse_box(text: str, width: int, height: int, *, what: str = "--box") -> tuple[int, int, int, int]:
    """(x, y, w, h) from "x,y,w,h", clipped to the frame; raises ``ValueError`` for a box that is
    malformed, empty, or mostly outside the ``width`` x ``height`` frame."""
    try:
        x, y, w, h = (float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise UserError(f"{what} {text!r}: expected x,y,w,h in pixels (left, top, width, height)") from None
    if w <= 0 or h <= 0:
        raise UserError(f"{what} {text}: width and height must be positive")
    x0, y0, x1, y1 = max(x, 0.0), max(y, 0.0), min(x + w, float(width)), min(y + h, float(height))
    inside = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    if inside < 0.5 * w * h:
        raise UserError(f"{what} {text}: the box lies {'outside' if inside == 0 else 'mostly outside'} the "
                        f"{width}x{height} frame; give x,y,w,h in pixels of the full-size video frame "
                        f"(x + w <= {width}, y + h <= {height})")  # fmt: skip
    if inside < w * h:
        log.warning("%s %s reaches past the %dx%d frame: clipped", what, text, width, height)
    bx, by = round(x0), round(y0)
    bw, bh = round(x1) - bx, round(y1) - by
    if bw < 4 or bh < 4:
        raise UserError(f"{what} {text}: the box is under 4 pixels wide or high; draw it around the whole object")
    return bx, by, bw, bh


def parse_click(text: str, width: int, height: int) -> tuple[int, int, int, bool]:
    """(frame, x, y, positive) from "FRAME:x,y[,+|-]"; the point must lie inside the frame."""
    frame, sep, rest = text.partition(":")
    parts = [v.strip() for v in rest.split(",")]
    sign = parts.pop() if len(parts) == 3 else "+"
    usage = "expected FRAME:x,y[,+|-] (e.g. --click 0:150,120 on the object, --click 0:90,40,- off it)"
    if not sep or not frame.strip().isdigit() or len(parts) != 2 or sign not in ("+", "-"):
        raise UserError(f"--click {text!r}: {usage}")
    try:
        x, y = (round(float(v)) for v in parts)
    except ValueError:
        raise UserError(f"--click {text!r}: {usage}") from None
    if not (0 <= x < width and 0 <= y < height):
        raise UserError(f"--click {text}: the point lies outside the {width}x{height} frame (pixels of the full-size "
                        "video, 0 <= x < width, 0 <= y < height)")  # fmt: skip
    return int(frame), x, y, sign == "+"


def parse_hints(width: int, height: int, *, box: str | None = None, box_at: tuple[str, ...] = (),
                mask: str | os.PathLike | None = None, click: tuple[str, ...] = ()) -> dict[int, Hint]:  # fmt: skip
    """Keyframe -> hint. Frame 0 needs one (``box`` or ``mask``); clicks join the hint of their
    frame or make one."""
    hints: dict[int, Hint] = {}
    if box is not None and mask is not None:
        raise UserError("--box and --mask both describe frame 0: give one of them")
    if box is not None:
        hints[0] = Hint(0, box=parse_box(box, width, height))
    if mask is not None:
        p = Path(mask)
        load_mask_hint(p, width, height)  # checks it now
        hints[0] = Hint(0, mask=str(p))
    for item in box_at:
        frame, sep, rest = item.partition(":")
        if not sep or not frame.strip().isdigit():
            raise UserError(f"--box-at {item!r}: expected FRAME:x,y,w,h (e.g. --box-at 40:120,80,60,90)")
        i = int(frame)
        if i in hints and i == 0:
            raise UserError(f"--box-at {item}: frame 0 already has --box/--mask")
        hints[i] = Hint(i, box=parse_box(rest, width, height, what=f"--box-at {i}:"))
    if 0 not in hints:
        raise UserError("no object hint for frame 0: give --box x,y,w,h (a box around the object in the first frame, "
                        "in pixels) or --mask PATH (a mask image of it)")  # fmt: skip
    by_frame: dict[int, list[tuple[int, int, bool]]] = {}
    for item in click:
        i, x, y, positive = parse_click(item, width, height)
        by_frame.setdefault(i, []).append((x, y, positive))
    for i, cl in by_frame.items():
        h = hints.get(i, Hint(i))
        hints[i] = Hint(i, box=h.box, mask=h.mask, clicks=tuple(cl))
    return dict(sorted(hints.items()))


def load_mask_hint(path: Path, width: int, height: int) -> np.ndarray:
    """The mask image as bool (height, width): any size of the frame's aspect, values > 127 set."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            m = im.convert("L")
            if m.size != (width, height):
                if abs(m.size[0] / m.size[1] - width / height) > 0.01:
                    raise FormatError(f"{path}: mask is {m.size[0]}x{m.size[1]}, the video {width}x{height}; give a mask of the frame's size")
                m = m.resize((width, height), Image.NEAREST)
            a = np.asarray(m) > 127
    except FileNotFoundError:
        raise FormatError(f"{path}: mask image not found") from None
    except OSError as e:
        raise FormatError(f"{path}: unreadable mask image ({e})") from None
    if not a.any():
        raise FormatError(f"{path}: the mask is empty (no pixel above 127); paint the object white on black")
    return a
