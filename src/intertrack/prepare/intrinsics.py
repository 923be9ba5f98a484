"""Camera intrinsics for an own video, with their provenance.

Sources, in order of precedence (the first one given wins):
1. ``K``: "fx,fy,cx,cy", or a 3x3 matrix;
2. a calibration file: our ``K.json`` ({"K": 3x3, "width", "height"} or fx/fy/cx/cy), a 3x3
   ``.npy``/``.txt``, or OpenCV's ``.yml``/``.yaml``/``.xml`` (``camera_matrix`` / ``K`` and
   optionally ``image_width`` / ``image_height``); rescaled when it was made at another
   resolution of the same aspect;
3. a checkerboard clip of the same camera and zoom (OpenCV calibration; the board's inner-corner
   count, columns x rows);
4. EXIF of a photo taken with the same lens (``FocalLengthIn35mmFilm``, else ``FocalLength`` with the
   sensor's focal-plane resolution);
5. a prior: a field of view across the long side of the frame (60 degrees unless given). This one
   is *assumed*: metric depth scales with its error, and a warning says by how much.

The result is recorded in ``sequence.json`` under ``"intrinsics"``.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from intertrack.data.files import FormatError
from intertrack.data.video import parse_intrinsics
from intertrack.errors import UserError
from intertrack.structures.camera import validate_intrinsics

__all__ = [
    "DEFAULT_FOV",
    "Intrinsics",
    "assumed_warning",
    "calibrate_checkerboard",
    "intrinsics_from_exif",
    "intrinsics_from_file",
    "intrinsics_prior",
    "resolve_intrinsics",
]

log = logging.getLogger(__name__)
DEFAULT_FOV = 60.0
FULL_FRAME_DIAGONAL_MM = 43.27  # 36 x 24 mm


@dataclass
class Intrinsics:
    """K (3, 3) in pixels of the video frame and where it came from."""

    K: np.ndarray
    source: str  # "K", "calibration-file", "checkerboard", "exif", "prior"
    detail: str
    assumed: bool = False
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"source": self.source, "detail": self.detail, "assumed": self.assumed,
                "fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]), "cx": float(self.K[0, 2]), "cy": float(self.K[1, 2]),
                **self.extra}  # fmt: skip


def _fov_deg(f: float, side: float) -> float:
    return math.degrees(2 * math.atan(0.5 * side / f))


def _rescale(K: np.ndarray, src_size: tuple[int, int] | None, width: int, height: int, where: str) -> tuple[np.ndarray, str]:
    if src_size is None or tuple(src_size) == (width, height):
        return K, ""
    sw, sh = src_size
    sx, sy = width / sw, height / sh
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise FormatError(f"{where}: calibrated at {sw}x{sh}, the video is {width}x{height} (another aspect ratio, so "
                          "probably another crop of the sensor); calibrate at the video's resolution")  # fmt: skip
    S = np.diag([sx, sy, 1.0])
    return S @ K, f" (rescaled from {sw}x{sh})"


def intrinsics_from_file(path: str | os.PathLike, width: int, height: int) -> Intrinsics:
    """K from a calibration file (formats in the module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise FormatError(f"{p}: calibration file not found")
    size = None
    suffix = p.suffix.lower()
    if suffix in (".yml", ".yaml", ".xml"):
        import cv2

        K = None
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
            ok = fs.isOpened()
        except cv2.error:
            ok = False
        if ok:
            for name in ("camera_matrix", "cameraMatrix", "K", "intrinsics"):
                node = fs.getNode(name)
                if not node.empty() and node.mat() is not None:
                    K = node.mat()
                    break
            w, h = fs.getNode("image_width"), fs.getNode("image_height")
            if not w.empty() and not h.empty():
                size = (int(w.real()), int(h.real()))
            fs.release()
        if K is None and suffix != ".xml":  # plain YAML with a K / camera_matrix list
            import yaml

            try:
                text = p.read_text()
                d = yaml.safe_load(text.split("\n", 1)[-1] if text.startswith("%YAML") else text)
            except yaml.YAMLError as e:
                raise FormatError(f"{p}: unreadable YAML ({e})") from None
            if isinstance(d, dict):
                for name in ("K", "camera_matrix", "cameraMatrix"):
                    if name in d:
                        v = d[name]
                        K = np.asarray(v["data"], float).reshape(3, 3) if isinstance(v, dict) and "data" in v else v
                        break
                if "image_width" in d and "image_height" in d:
                    size = (int(d["image_width"]), int(d["image_height"]))
        if K is None:
            raise FormatError(f"{p}: no camera_matrix (or K) in this calibration file")
        try:
            K = validate_intrinsics(K, where=str(p))
        except ValueError as e:
            raise FormatError(str(e)) from None
    elif suffix in (".json", ".npy", ".txt"):
        if suffix == ".json":
            try:
                d = json.loads(p.read_text())
            except json.JSONDecodeError as e:
                raise FormatError(f"{p}: invalid JSON ({e})") from None
            if isinstance(d, dict) and "width" in d and "height" in d:
                size = (int(d["width"]), int(d["height"]))
        try:
            K = parse_intrinsics(p)
        except (ValueError, KeyError, OSError) as e:
            raise FormatError(f"{p}: not a calibration file with a 3x3 K or fx/fy/cx/cy ({e})") from None
    else:
        raise FormatError(f"{p}: unknown calibration format (use .json, .npy, .txt, .yml, .yaml or .xml)")
    K, note = _rescale(K, size, width, height, str(p))
    return Intrinsics(K, "calibration-file", f"{p}{note}")


def calibrate_checkerboard(clip: str | os.PathLike, board: tuple[int, int], width: int, height: int, *,
                           max_views: int = 30, max_frames: int = 120) -> Intrinsics:  # fmt: skip
    """OpenCV calibration from a clip or frame folder of a checkerboard with ``board`` = (columns,
    rows) inner corners, filmed by the same camera at the same zoom. Uses up to ``max_views``
    detections among ``max_frames`` frames spread over the clip."""
    import cv2

    from intertrack.prepare.frames import FrameSource

    cols, rows = board
    if cols < 2 or rows < 2:
        raise UserError(f"--board {cols}x{rows}: give the inner corners of the checkerboard, columns x rows (e.g. 9x6)")
    src = FrameSource(clip)
    n = len(src) or max_frames
    step = max(1, n // max_frames)
    objp = np.zeros((cols * rows, 3), np.float32)
    objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    obj_pts, img_pts, tried = [], [], 0
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    for i, rgb in enumerate(src):
        if i % step:
            continue
        tried += 1
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        s = min(1.0, 960 / max(gray.shape))
        small = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else gray
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(small, (cols, rows), flags)
        if not found:
            continue
        corners = cv2.cornerSubPix(gray, (corners / s).astype(np.float32), (11, 11), (-1, -1), crit)
        obj_pts.append(objp)
        img_pts.append(corners)
        if len(obj_pts) >= max_views:
            break
    if len(obj_pts) < 4:
        raise FormatError(f"{clip}: found the {cols}x{rows} checkerboard in {len(obj_pts)} of {tried} frames (need 4 or "
                          "more views): check --board (inner corners, columns x rows), lighting and focus")  # fmt: skip
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (src.width, src.height), None, None, flags=cv2.CALIB_FIX_K3)
    K, note = _rescale(np.asarray(K, float), (src.width, src.height), width, height, str(clip))
    if rms > 1.5:
        log.warning("checkerboard calibration: reprojection error %.2f px (high; views blurred or board misdetected?)", rms)
    dist = [float(x) for x in np.ravel(dist)]
    if abs(dist[0]) > 0.1:
        log.warning("checkerboard calibration: strong lens distortion (k1 = %.2f); the tracker assumes a pinhole "
                    "camera, so undistort the video first for best results", dist[0])  # fmt: skip
    return Intrinsics(K, "checkerboard", f"{clip}: {len(obj_pts)} views of a {cols}x{rows} board, RMS {rms:.2f} px{note}",
                      extra={"rms_px": float(rms), "views": len(obj_pts), "distortion": dist})  # fmt: skip


def intrinsics_from_exif(photo: str | os.PathLike, width: int, height: int) -> Intrinsics:
    """K from the EXIF focal length of a photo taken with the same lens and zoom; the video is taken
    to span the photo's long side (stabilisation crops make the true video focal 10-20% longer)."""
    from PIL import ExifTags, Image

    p = Path(photo)
    try:
        with Image.open(p) as im:
            pw, ph = im.size
            exif = im.getexif()
    except FileNotFoundError:
        raise FormatError(f"{p}: photo not found") from None
    except OSError as e:
        raise FormatError(f"{p}: unreadable photo ({e})") from None
    ifd = exif.get_ifd(ExifTags.IFD.Exif)
    f35 = ifd.get(ExifTags.Base.FocalLengthIn35mmFilm)
    f_photo, how = None, ""
    if f35:
        f_photo = float(f35) * math.hypot(pw, ph) / FULL_FRAME_DIAGONAL_MM
        how = f"FocalLengthIn35mmFilm {float(f35):g} mm"
    else:
        fmm = ifd.get(ExifTags.Base.FocalLength)
        xres = ifd.get(ExifTags.Base.FocalPlaneXResolution)
        unit = ifd.get(ExifTags.Base.FocalPlaneResolutionUnit, 2)
        mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(int(unit), 25.4)
        if fmm and xres:
            px_per_mm = float(xres) / mm_per_unit  # focal-plane resolution is given for the photo's own pixels
            f_photo = float(fmm) * px_per_mm
            how = f"FocalLength {float(fmm):g} mm at {px_per_mm:.1f} px/mm on the sensor"
    if not f_photo:
        raise FormatError(f"{p}: no FocalLengthIn35mmFilm (or FocalLength with FocalPlaneXResolution) in its EXIF; "
                          "use a photo straight from the camera (editors often strip EXIF), or another source")  # fmt: skip
    f = f_photo * max(width, height) / max(pw, ph)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    fov = _fov_deg(f, max(width, height))
    return Intrinsics(K, "exif", f"{p}: {how}, photo {pw}x{ph}; {fov:.1f} deg across the long side "
                      "(a stabilised or cropped video is 10-20% narrower)", extra={"fov_long_side_deg": fov})  # fmt: skip


def intrinsics_prior(width: int, height: int, fov_deg: float = DEFAULT_FOV) -> Intrinsics:
    """An assumed pinhole camera: ``fov_deg`` across the long side, principal point at the centre."""
    if not 1.0 < fov_deg < 179.0:
        raise UserError(f"--fov {fov_deg}: give a field of view in degrees between 1 and 179")
    f = 0.5 * max(width, height) / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    return Intrinsics(K, "prior", f"assumed {fov_deg:g} deg field of view across the long side (f = {f:.0f} px)",
                      assumed=True, extra={"fov_long_side_deg": fov_deg})  # fmt: skip


def assumed_warning(intr: Intrinsics, width: int, height: int) -> str:
    """What an assumed K does to metric depth, in one sentence, for the log."""
    long = max(width, height)
    f = float(intr.K[0, 0])
    f_wide = 0.5 * long / math.tan(math.radians(92.5) / 2)  # a Kinect-like capture camera (BEHAVE, InterCap)
    return (f"no camera intrinsics given: {intr.detail}. Metric depth and object size scale with the focal error: "
            f"if the camera really covers 92.5 deg (as BEHAVE's Kinects do, f = {f_wide:.0f} px), every depth comes out "
            f"x{f / f_wide:.1f} too far. Give --K, --calib, --checkerboard or --exif-photo for metric results.")  # fmt: skip


def resolve_intrinsics(width: int, height: int, *, K: object | None = None, calib: str | os.PathLike | None = None,
                       checkerboard: str | os.PathLike | None = None, board: tuple[int, int] = (9, 6),
                       exif_photo: str | os.PathLike | None = None, fov: float | None = None) -> Intrinsics:  # fmt: skip
    """The highest-precedence source given (module docstring); the prior when none is."""
    given = [name for name, v in [("--K", K), ("--calib", calib), ("--checkerboard", checkerboard),
                                  ("--exif-photo", exif_photo), ("--fov", fov)] if v is not None]  # fmt: skip
    if len(given) > 1:
        log.warning("several intrinsics sources given (%s): using %s", ", ".join(given), given[0])
    if K is not None:
        try:
            Km = parse_intrinsics(K)
        except ValueError as e:
            raise UserError(f"--K: {e}") from None
        return Intrinsics(Km, "K", f"given: fx={Km[0, 0]:g}, fy={Km[1, 1]:g}, cx={Km[0, 2]:g}, cy={Km[1, 2]:g}")
    if calib is not None:
        return intrinsics_from_file(calib, width, height)
    if checkerboard is not None:
        return calibrate_checkerboard(checkerboard, board, width, height)
    if exif_photo is not None:
        return intrinsics_from_exif(exif_photo, width, height)
    return intrinsics_prior(width, height, DEFAULT_FOV if fov is None else fov)
