"""Object masks from one hint: a box segmented by alternatives tried in order until one gives a
plausible mask (:func:`segment_box`, :data:`BOX_METHODS`; an implausible one is flagged), or a given
mask, on a keyframe, optionally corrected by clicks (:func:`refine_with_clicks`); then
propagation frame to frame: DIS optical flow warps the last mask, GrabCut re-decides a band
around the warped edge (person pixels only *probably* background, since the pose mask bleeds onto
held objects), the pixels the keyframe's colour models give to the person or the background
rather than the object go back to them (against drift), small fragments are dropped, and three
checks flag a frame whose result should not
be trusted: an area jump, forward-backward flow inconsistency on the object, and low IoU between
the warped and the refined mask.

All work is done at the processing size, on a region around the object (flow and GrabCut cost
scale with the region, not the frame)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "BOX_METHODS",
    "BoxSegmentation",
    "ObjectPropagator",
    "PropagationConfig",
    "QCResult",
    "better_explained",
    "check_fill",
    "click_discs",
    "click_reach",
    "click_regions",
    "face_skin_model",
    "feature_image",
    "hands_box",
    "is_grayscale",
    "local_click_edit",
    "object_hands",
    "outline_contrast",
    "refine_with_clicks",
    "segment_box",
    "segment_from_box",
]


@dataclass
class PropagationConfig:
    """Object-mask propagation and its quality checks (processing-size pixels)."""

    init_iterations: int = 5
    """GrabCut iterations on a keyframe (box hint)."""
    iterations: int = 3
    """GrabCut iterations per propagated frame."""
    band: int = 6
    """half-width in pixels of the band around the warped mask's edge that GrabCut re-decides
    (at most; 12% of the object's size for small objects, at least 2)."""
    roi_margin: float = 0.35
    """region of work: the last mask's box grown by this share of its size (plus 24 px)."""
    person_threshold: float = 0.5
    """person probability above which a pixel is probable background for the object."""
    min_fragment: float = 0.15
    """fragments smaller than this share of the largest part are dropped."""
    max_area_change: float = 1.4
    """QC: the area may change at most by this factor from one frame to the next."""
    min_warp_iou: float = 0.6
    """QC: IoU of the warped and the refined mask must reach this."""
    max_flow_inconsistent: float = 0.7
    """QC: at most this share of the warped object may fail the forward-backward flow check."""
    fb_tolerance: float = 1.5
    """forward-backward flow error (pixels) above which a pixel is inconsistent."""
    lost_area: float = 0.25
    """a propagated mask under this share of the keyframe's area has lost the object: a box of the
    keyframe mask's size between the hands is segmented instead, and kept when plausible."""
    person_colour_margin: float | None = 2.0
    """log-likelihood margin by which the keyframe's person colour model must explain a pixel of
    the propagated mask under the pose model's mask (away from the hands) better than its object
    model for the pixel to go back to the person (None: never)."""
    background_colour_margin: float | None = 2.0
    """the same for the keyframe's background colour model (the object's surround off the person)
    and the pixels off the pose model's mask: the propagation's drift onto the background."""
    skin_margin: float | None = 2.0
    """log-likelihood margin by which the person's skin colour (a model of the face's pixels,
    :func:`face_skin_model`) must explain a pixel of the object mask near the hands better than the
    keyframe's object model for the pixel to go to the person: the hand in front of a held object
    (None: never). The mask written loses those pixels; the one carried to the next frame keeps them,
    so that a skin model that also fits the object cannot eat it frame after frame. 2 of 1 / 2 / 3,
    tried on the propagation of ten ProciGen-Video test clips (what it buys: docs/own-videos.md)."""
    skin_person_threshold: float = 0.3
    """only pixels with at least this person probability go to the person by their skin colour."""
    skin_max_share: float = 0.3
    """a frame where the skin test would take more than this share of the object mask keeps it all."""
    skin_confusion: float = 0.3
    """a frame where the skin model explains more than this share of the object mask away from the
    hands better than the object model keeps it all: the skin and the object's colours do not
    separate there (a cardboard box, a wooden stool)."""


@dataclass
class QCResult:
    """Checks of one propagated frame; ``ok`` is False with ``reason`` when one failed."""

    area_ratio: float
    warp_iou: float
    flow_inconsistent: float
    ok: bool = True
    reason: str = ""

    def to_json(self) -> dict:
        return {"area_ratio": round(self.area_ratio, 4), "warp_iou": round(self.warp_iou, 4),
                "flow_inconsistent": round(self.flow_inconsistent, 4), "ok": self.ok, "reason": self.reason}  # fmt: skip


def _gmm_loglik(model: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Log-likelihood of ``pixels`` (N, 3) under one of GrabCut's colour models (OpenCV's layout:
    5 weights, 5 means (3), 5 covariances (3x3))."""
    k = 5
    w, mu, cov = model[0, :k], model[0, k:4 * k].reshape(k, 3), model[0, 4 * k:].reshape(k, 3, 3)
    out = np.full((len(pixels), k), -np.inf)
    for j in range(k):
        if w[j] <= 0:
            continue
        c = cov[j] + 1e-3 * np.eye(3)
        d = pixels - mu[j]
        sol = np.linalg.solve(c, d.T).T
        out[:, j] = np.log(w[j]) - 0.5 * (np.einsum("ni,ni->n", d, sol) + np.log(np.linalg.det(c)) + 3 * np.log(2 * np.pi))
    return np.logaddexp.reduce(out, axis=1)


def _grabcut(rgb: np.ndarray, trimap: np.ndarray, iterations: int, colour_margin: float | None = None) -> np.ndarray:
    """GrabCut on a trimap; then, with ``colour_margin``, pixels it kept whose colour is more likely
    background by that log-likelihood margin are dropped (GrabCut's smoothness fills the gaps of
    see-through and thin objects, chair backs and table legs, with background)."""
    import cv2

    if not (np.isin(trimap, (cv2.GC_FGD, cv2.GC_PR_FGD)).any() and np.isin(trimap, (cv2.GC_BGD, cv2.GC_PR_BGD)).any()):
        return np.isin(trimap, (cv2.GC_FGD, cv2.GC_PR_FGD))
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    m = trimap.astype(np.uint8).copy()
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    cv2.setRNGSeed(0)
    cv2.grabCut(bgr, m, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg = (m == cv2.GC_FGD) | (m == cv2.GC_PR_FGD)
    if colour_margin is not None:
        fg &= ~better_explained(rgb, fg & (m == cv2.GC_PR_FGD), bgd, fgd, colour_margin)
    return fg


def better_explained(rgb: np.ndarray, where: np.ndarray, model: np.ndarray, rival: np.ndarray, margin: float) -> np.ndarray:
    """(H, W) bool: the pixels of ``where`` whose colour in ``rgb`` the GrabCut colour model ``model``
    explains better than ``rival`` (OpenCV's layout, of BGR) by a log-likelihood ``margin``."""
    out = np.zeros(where.shape, bool)
    if where.any():
        px = rgb[where][:, ::-1].astype(np.float64)  # OpenCV's models are of BGR
        out[where] = _gmm_loglik(model, px) - _gmm_loglik(rival, px) > margin
    return out


def _colour_models(fg: np.ndarray, bg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GrabCut's two colour models (OpenCV's layout, of BGR) learnt from the pixels ``fg`` and
    ``bg`` (N, 3) RGB alone: no segmentation, only the models' initialisation."""
    import cv2

    px = np.concatenate([fg, bg])[:, None, ::-1].astype(np.uint8)
    m = np.full(px.shape[:2], cv2.GC_BGD, np.uint8)
    m[: len(fg)] = cv2.GC_FGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)
    cv2.grabCut(np.ascontiguousarray(px), m, None, bgd, fgd, 0, cv2.GC_INIT_WITH_MASK)
    return fgd, bgd


def _clean(mask: np.ndarray, min_fragment: float) -> np.ndarray:
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= max(min_fragment * areas.max(), 1)) + 1
    return np.isin(labels, keep)


def _roi(mask: np.ndarray, margin: float, extra: int = 24) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    my, mx = int(margin * (y1 - y0)) + extra, int(margin * (x1 - x0)) + extra
    return slice(max(0, y0 - my), min(h, y1 + my)), slice(max(0, x0 - mx), min(w, x1 + mx))


HAND_LANDMARKS = (15, 16, 17, 18, 19, 20, 21, 22)
"""MediaPipe Pose's wrist, pinky, index and thumb landmarks: where a held object touches the body."""

BOX_METHODS = ("colour", "colour-no-person", "edges", "texture-core", "ellipse")
"""The alternatives :func:`segment_box` tries in this order, each only when the ones before it gave
no plausible mask:

- ``colour``: GrabCut on the colours, outside the box background, person pixels probably background
  except near the hands (the pose mask spreads onto held objects there);
- ``colour-no-person``: the same without the person mask (it also covers objects in front of the
  person, a chair pushed from behind);
- ``edges``: a watershed on the lightly smoothed image from a sure-foreground core (an ellipse at
  the box's centre, half-axes a quarter of the box's) and the frame beyond a ring around the box
  (background): the boundary settles on the strongest edges between them,
  which holds where the object's and the background's tones overlap (a grey ball before a grey
  door) and where the box was drawn slightly inside the object's outline;
- ``texture-core``: GrabCut on a feature image (intensity, local contrast, and colour or coarse
  intensity) that separates grey-on-grey regions of different texture, with the same core, so that
  the cut cannot come back empty;
- ``ellipse``: the ellipse inscribed in the box, always flagged: nothing told the object apart."""


@dataclass
class BoxSegmentation:
    """What :func:`segment_box` found: the mask, the alternative that made it, its share of the box,
    and ``flag`` ("" when plausible, else why it should be checked); ``tried`` lists each
    alternative run, its fill and what was wrong with it."""

    mask: np.ndarray
    method: str
    fill: float
    flag: str = ""
    tried: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"method": self.method, "fill": round(self.fill, 4), "flag": self.flag, "tried": self.tried}


def is_grayscale(rgb: np.ndarray, tolerance: int = 4) -> bool:
    """Whether the three channels of ``rgb`` agree within ``tolerance`` (a grey image stored as RGB)."""
    s = rgb[::4, ::4].astype(np.int16)
    return bool(np.abs(s[..., 0] - s[..., 1]).max() <= tolerance and np.abs(s[..., 1] - s[..., 2]).max() <= tolerance)


def feature_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 that GrabCut can model where colour does not separate the object: channel 0
    the intensity (lightly smoothed), 1 the local contrast (standard deviation over about 5 px, x4),
    2 the colour (Lab's a + b) or, for a grey image, the intensity smoothed over about 12 px (the
    region's tone rather than the pixel's)."""
    import cv2

    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.GaussianBlur(g, (0, 0), 2.5)
    tex = np.sqrt(np.maximum(cv2.GaussianBlur(g * g, (0, 0), 2.5) - mean * mean, 0.0))
    if is_grayscale(rgb):
        c0, c2 = cv2.GaussianBlur(g, (0, 0), 1.0), cv2.GaussianBlur(g, (0, 0), 6.0)
    else:
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
        c0, c2 = lab[..., 0], 0.5 * (lab[..., 1] + lab[..., 2])
    return np.clip(np.stack([c0, 4.0 * tex, c2], axis=-1), 0, 255).astype(np.uint8)


def hands_box(landmarks: np.ndarray | None, shape: tuple[int, int], size: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """A box (x, y, w, h) of ``size`` (w, h) pixels centred between the hand landmarks (normalised,
    as MediaPipe gives them) and inside the frame of ``shape`` (H, W): where a held object is when
    the propagation lost it. None without finite hand landmarks."""
    uv = _hand_pixels(landmarks, shape)
    if uv is None:
        return None
    h, w = shape
    bw, bh = min(int(size[0]), w), min(int(size[1]), h)
    cx, cy = uv.mean(0)
    x, y = int(np.clip(round(cx - bw / 2), 0, w - bw)), int(np.clip(round(cy - bh / 2), 0, h - bh))
    return (x, y, bw, bh) if bw >= 4 and bh >= 4 else None


def hands_region(landmarks: np.ndarray | None, shape: tuple[int, int], radius: float) -> np.ndarray:
    """(H, W) bool: discs of ``radius`` px around the hand landmarks (normalised x, y as MediaPipe
    gives them); all False without landmarks."""
    h, w = shape
    out = np.zeros((h, w), bool)
    uv = _hand_pixels(landmarks, shape)
    if uv is None:
        return out
    yy, xx = np.ogrid[:h, :w]
    for u, v in uv:
        out |= (xx - u) ** 2 + (yy - v) ** 2 <= radius * radius
    return out


def object_hands(landmarks: np.ndarray | None, shape: tuple[int, int], area: float) -> np.ndarray:
    """:func:`hands_region` around an object mask of ``area`` pixels: discs of a quarter of its
    size (the square root of its area), at least 8 px."""
    return hands_region(landmarks, shape, max(8.0, 0.25 * np.sqrt(area)))


def _hand_pixels(landmarks: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    """(8, 2) pixel positions (x, y) in a frame of ``shape`` (H, W) of the hand landmarks
    (:data:`HAND_LANDMARKS`, normalised as MediaPipe gives them); None unless all are finite."""
    if landmarks is None:
        return None
    uv = np.asarray(landmarks, np.float64)[list(HAND_LANDMARKS), :2]
    if not np.isfinite(uv).all():
        return None
    return uv * (shape[1], shape[0])


FACE_LANDMARKS = (0, 9, 10)
"""MediaPipe Pose's nose and mouth corners: the face's skin lies between them."""


def face_skin_model(rgb: np.ndarray, landmarks: np.ndarray | None, person_prob: np.ndarray, obj: np.ndarray | None = None, *,
                    visibility: float = 0.8, sure: float = 0.9, max_sd: float = 25.0, floor: float = 30.0) -> np.ndarray | None:  # fmt: skip
    """The person's skin colour in ``rgb`` as one Gaussian in the layout of GrabCut's colour models
    (OpenCV's, of BGR; for :func:`better_explained`): the pixels of a disc between the nose and
    the mouth (radius 0.8 x their distance) where the pose model is sure of the person
    (``person_prob > sure``), off ``obj``; ``floor`` is added to the covariance's diagonal.
    None when the nose or a mouth corner is not visible (MediaPipe's visibility under
    ``visibility``: the person faces away), the disc has under 8 such pixels, or their colour
    varies by more than ``max_sd`` (hair, the background: not skin)."""
    if landmarks is None:
        return None
    lm = np.asarray(landmarks, np.float64)
    if lm.shape[1] < 4 or not np.isfinite(lm[list(FACE_LANDMARKS), :4]).all() or lm[list(FACE_LANDMARKS), 3].min() < visibility:
        return None
    h, w = rgb.shape[:2]
    p = lm[:, :2] * (w, h)
    mouth = 0.5 * (p[9] + p[10])
    cx, cy = 0.5 * (p[0] + mouth)
    r = max(2.0, 0.8 * float(np.linalg.norm(p[0] - mouth)))
    y0, y1 = max(0, int(cy - r)), min(h, int(cy + r) + 1)
    x0, x1 = max(0, int(cx - r)), min(w, int(cx + r) + 1)
    if y1 <= y0 or x1 <= x0:
        return None
    yy, xx = np.ogrid[y0:y1, x0:x1]
    disc = ((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r) & (person_prob[y0:y1, x0:x1] > sure)
    if obj is not None:
        disc &= ~obj[y0:y1, x0:x1]
    if disc.sum() < 8:
        return None
    px = rgb[y0:y1, x0:x1][disc][:, ::-1].astype(np.float64)
    cov = np.cov(px.T)
    if np.sqrt(np.mean(np.diag(cov))) > max_sd:
        return None
    model = np.zeros((1, 65), np.float64)
    model[0, 0] = 1.0  # one component: the other four weigh 0
    model[0, 5:8] = px.mean(0)
    model[0, 20:29] = (cov + floor * np.eye(3)).ravel()
    return model


def check_fill(mask: np.ndarray, box: tuple[int, int, int, int], *, min_fill: float = 0.08, max_fill: float = 0.95,
               min_span: float = 0.2) -> tuple[float, str]:  # fmt: skip
    """The share of ``box`` the mask fills, and "" when that is plausible for a box drawn around the
    object, else why not: empty, under ``min_fill``, over ``max_fill`` (the box may cut through the
    object, or nothing in it was told apart), or spanning under ``min_span`` of the box's width or
    height (a fragment)."""
    x, y, bw, bh = box
    inside = mask[y:y + bh, x:x + bw]
    fill = float(inside.sum() / max(bw * bh, 1))
    if not mask.any():
        return 0.0, "found nothing"
    if fill < min_fill:
        return fill, f"fills {fill:.0%} of the box (under {min_fill:.0%})"
    if fill > max_fill:
        return fill, f"fills {fill:.0%} of the box (the box may cut through the object, or nothing in it differs from it)"
    ys, xs = np.nonzero(inside)
    span = min((xs.max() - xs.min() + 1) / bw, (ys.max() - ys.min() + 1) / bh) if len(xs) else 0.0
    if span < min_span:
        return fill, f"spans {span:.0%} of the box's {'width' if (xs.max() - xs.min() + 1) / bw < min_span else 'height'}"
    return fill, ""


def outline_contrast(rgb: np.ndarray, mask: np.ndarray, box: tuple[int, int, int, int]) -> tuple[float, float]:
    """The mean gradient magnitude (Sobel of the lightly smoothed image, the largest of its
    channels) on the outline of ``mask``, and the median over the box grown by half its size: a cut
    through a uniform region (a blank wall) has no stronger edges on its outline than around it.
    ``rgb`` is the image the cut was made on (the feature image for ``texture-core``)."""
    import cv2

    x, y, bw, bh = box
    h, w = mask.shape
    m = max(bw, bh) // 2 + 2
    ys, xs = slice(max(0, y - m), min(h, y + bh + m)), slice(max(0, x - m), min(w, x + bw + m))
    g = cv2.GaussianBlur(np.ascontiguousarray(rgb[ys, xs]).astype(np.float32), (0, 0), 1.0)
    grad = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)).max(axis=-1)
    sub = mask[ys, xs].astype(np.uint8)
    edge = sub.astype(bool) & ~cv2.erode(sub, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE).astype(bool)
    if not edge.any():
        return 0.0, float(np.median(grad))
    return float(grad[edge].mean()), float(np.median(grad))


def segment_box(rgb: np.ndarray, box: tuple[int, int, int, int], person_prob: np.ndarray | None = None,
                landmarks: np.ndarray | None = None, *, iterations: int = 5, person_threshold: float = 0.5,
                min_fragment: float = 0.15, min_fill: float = 0.08, max_fill: float = 0.95,
                methods: tuple[str, ...] = BOX_METHODS, core: float = 0.25, ring: float = 0.08, min_edge_ratio: float = 2.0,
                clicks: list[tuple[int, int, bool]] | tuple = ()) -> BoxSegmentation:  # fmt: skip
    """The object's mask in ``rgb`` (H, W, 3) from ``box`` = (x, y, w, h) in its pixels, trying
    ``methods`` in order (:data:`BOX_METHODS`) until one gives a plausible mask (:func:`check_fill`,
    more than the sure core, an outline on edges at least ``min_edge_ratio`` times as strong as
    the median around the box: :func:`outline_contrast`); when none does, the least implausible one is returned with ``flag`` set. ``landmarks`` (33, >=2)
    normalised MediaPipe landmarks mark the hands; ``clicks`` (x, y, positive) in pixels make
    their discs and the similar-coloured regions around them inside the box sure object / sure
    background in every alternative (:func:`click_regions`)."""
    import cv2
    from scipy import ndimage

    x, y, bw, bh = box
    h, w = rgb.shape[:2]
    inside = np.zeros((h, w), bool)
    inside[y:y + bh, x:x + bw] = True
    person = np.zeros((h, w), bool)
    if person_prob is not None:
        person = inside & (person_prob > person_threshold)
        person &= ~hands_region(landmarks, (h, w), max(8.0, 0.25 * max(bw, bh)))
        if person.sum() >= 0.6 * inside.sum():  # the pose mask covers most of the box: it says nothing
            person[:] = False
    m = max(bw, bh) + 16
    ys, xs = slice(max(0, y - m), min(h, y + bh + m)), slice(max(0, x - m), min(w, x + bw + m))
    pos, neg = click_regions(rgb, clicks, box, (x, y, x + bw, y + bh))
    yy, xx = np.ogrid[:h, :w]
    centre = ((xx - (x + bw / 2)) / max(core * bw, 1)) ** 2 + ((yy - (y + bh / 2)) / max(core * bh, 1)) ** 2 <= 1
    core_area = int((centre & ~neg).sum())
    feats = None

    def run(method: str) -> np.ndarray:
        nonlocal feats
        if method == "ellipse":
            e = ((xx - (x + bw / 2 - 0.5)) / (bw / 2)) ** 2 + ((yy - (y + bh / 2 - 0.5)) / (bh / 2)) ** 2 <= 1
            return (e & inside | pos) & ~neg
        if method == "edges":
            rx, ry = int(ring * bw) + 2, int(ring * bh) + 2
            mk = np.full((h, w), 2, np.int32)
            mk[max(0, y - ry):y + bh + ry, max(0, x - rx):x + bw + rx] = 0
            mk[centre | pos] = 1
            mk[neg] = 2
            sub = np.ascontiguousarray(mk[ys, xs])
            cv2.watershed(np.ascontiguousarray(cv2.GaussianBlur(rgb[ys, xs], (0, 0), 1.0)), sub)
            out = np.zeros((h, w), bool)
            out[ys, xs] = sub == 1
            return out & ~neg
        tri = np.full((h, w), cv2.GC_BGD, np.uint8)
        tri[inside] = cv2.GC_PR_FGD
        if method == "colour":
            tri[person] = cv2.GC_PR_BGD
        if method.startswith("texture"):
            tri[centre & ~neg] = cv2.GC_FGD
            if feats is None:
                feats = feature_image(rgb[ys, xs])
            img = feats
        else:
            img = rgb[ys, xs]
        tri[pos] = cv2.GC_FGD
        tri[neg] = cv2.GC_BGD
        out = np.zeros((h, w), bool)
        out[ys, xs] = _grabcut(img, tri[ys, xs], iterations)
        out = _clean(out, min_fragment)
        if pos.any():  # keep the parts a positive click touches (and those the cut found beside them)
            out |= pos
        return out & ~neg

    def feats_full() -> np.ndarray:
        full = np.zeros_like(rgb)
        full[ys, xs] = feats if feats is not None else feature_image(rgb[ys, xs])
        return full

    tried, results = [], []
    for method in methods:
        if method not in BOX_METHODS:
            raise ValueError(f"unknown box method {method!r}; expected one of {BOX_METHODS}")
        if method == "colour-no-person" and not person.any() and "colour" in methods:
            continue  # identical to "colour"
        mask = run(method)
        fill, why = check_fill(mask, box, min_fill=min_fill, max_fill=max_fill)
        if not why and method in ("texture-core", "edges") and mask.sum() < 1.5 * core_area:
            why = "kept little beyond the sure core"
        if not why and method != "ellipse":
            holes = ndimage.binary_fill_holes(mask)
            if mask.sum() < 0.5 * holes.sum():
                why = f"is a hollow outline ({mask.sum() / holes.sum():.0%} of what it encloses)"
        if not why and method != "ellipse":
            on, around = outline_contrast(np.asarray(feats_full()) if method == "texture-core" else rgb, mask, box)
            if on < min_edge_ratio * around or on < 10.0:
                why = f"its outline follows no edge (gradient {on:.0f} on it, {around:.0f} around)"
        tried.append({"method": method, "fill": round(fill, 4), "problem": why})
        results.append((method, mask, fill, why))
        if not why and method != "ellipse":
            return BoxSegmentation(mask, method, fill, "", tried)
    # none plausible: the result whose fill is nearest to the plausible range among those whose only
    # problem is their fill, else the ellipse (a cut along no edge or only the core is no better)
    def badness(r):
        method, mask, fill, why = r
        if not mask.any():
            return np.inf
        if method == "ellipse":
            return 5.0
        if why.startswith(("fills", "spans", "is a hollow")):
            return max(min_fill - fill, fill - max_fill, 0.0)
        return 10.0

    method, mask, fill, why = min(results, key=badness)
    if not mask.any():
        why = "found nothing"
    elif method == "ellipse":
        why = "no alternative told the object apart; the mask is the ellipse inscribed in the box"
    listing = ", ".join(f"{t['method']} {t['fill']:.0%}" for t in tried)
    return BoxSegmentation(mask, method, fill, f"{why} (tried, with their fill of the box: {listing})", tried)


def click_discs(clicks, shape: tuple[int, int], box: tuple[int, int, int, int] | None = None,
                radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(positive, negative) (H, W) bool discs around ``clicks`` (x, y, positive) in pixels: radius
    ``radius``, or 6% of the box's larger side (at least 3 px, 5 px without a box); a pixel both
    clicks cover is negative."""
    h, w = shape
    pos, neg = np.zeros((h, w), bool), np.zeros((h, w), bool)
    if not len(clicks):
        return pos, neg
    r = radius if radius is not None else (max(3.0, 0.06 * max(box[2], box[3])) if box is not None else 5.0)
    yy, xx = np.ogrid[:h, :w]
    for cx, cy, positive in clicks:
        d = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
        if positive:
            pos |= d
        else:
            neg |= d
    return pos & ~neg, neg


def click_regions(rgb: np.ndarray, clicks, box: tuple[int, int, int, int], bounds: tuple[int, int, int, int],
                  similar: float = 12.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(positive, negative) (H, W) bool: each click's disc (:func:`click_discs`) and the connected
    region around it, within ``bounds`` (x0, y0, x1, y1), whose smoothed colour stays within
    ``similar`` of the clicked one (dropped when over a quarter of the bounds: a click on a
    uniform background)."""
    import cv2

    h, w = rgb.shape[:2]
    pos, neg = click_discs(clicks, (h, w), box)
    bx0, by0, bx1, by1 = bounds
    if not len(clicks) or bx1 <= bx0 or by1 <= by0:
        return pos, neg
    sub = np.ascontiguousarray(cv2.GaussianBlur(rgb[by0:by1, bx0:bx1], (0, 0), 1.5))
    cap = 0.25 * (bx1 - bx0) * (by1 - by0)
    tol = (similar,) * 3
    for cx, cy, positive in clicks:
        if not (bx0 <= cx < bx1 and by0 <= cy < by1):
            continue
        ff = np.zeros((by1 - by0 + 2, bx1 - bx0 + 2), np.uint8)
        cv2.floodFill(sub, ff, (int(cx - bx0), int(cy - by0)), (0, 0, 0), tol, tol,
                      4 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | (255 << 8))  # fmt: skip
        region = ff[1:-1, 1:-1] > 0
        if region.sum() > cap:
            continue
        full = np.zeros((h, w), bool)
        full[by0:by1, bx0:bx1] = region
        if positive:
            pos |= full & ~neg
        else:
            neg |= full
            pos &= ~full
    return pos, neg


def segment_from_box(rgb: np.ndarray, box: tuple[int, int, int, int], person_prob: np.ndarray | None = None, *,
                     iterations: int = 5, person_threshold: float = 0.5, min_fragment: float = 0.15,
                     min_fill: float = 0.08) -> np.ndarray:  # fmt: skip
    """The mask of :func:`segment_box` (all its alternatives, no landmarks)."""
    return segment_box(rgb, box, person_prob, iterations=iterations, person_threshold=person_threshold,
                       min_fragment=min_fragment, min_fill=min_fill).mask


def refine_with_clicks(rgb: np.ndarray, prior: np.ndarray, clicks, *, iterations: int = 5, min_fragment: float = 0.15,
                       similar: float = 12.0) -> np.ndarray:  # fmt: skip
    """``prior`` (H, W) bool (a propagated or given mask, possibly empty) corrected by ``clicks``
    (x, y, positive) in ``rgb``'s pixels: GrabCut on the box around the prior and the positive
    clicks (grown by a third), the prior probably object, the rest of the box probably background;
    each click's disc and its similar-coloured region (:func:`click_regions`) sure object / sure
    background, so that one click moves a whole wrongly decided part; of the cut, only what each
    click asks for near it changes a non-empty prior (:func:`local_click_edit`)."""
    import cv2

    h, w = rgb.shape[:2]
    pos_clicks = [(cx, cy) for cx, cy, p in clicks if p]
    ys, xs = np.nonzero(prior)
    px = np.concatenate([xs, [c[0] for c in pos_clicks]]).astype(int)
    py = np.concatenate([ys, [c[1] for c in pos_clicks]]).astype(int)
    if not len(px):
        raise ValueError("no object to refine: the mask is empty and no click is positive")
    x0, x1, y0, y1 = px.min(), px.max() + 1, py.min(), py.max() + 1
    mx, my = (x1 - x0) // 3 + 8, (y1 - y0) // 3 + 8
    bx0, by0, bx1, by1 = max(0, x0 - mx), max(0, y0 - my), min(w, x1 + mx), min(h, y1 + my)
    box = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
    pos, neg = click_regions(rgb, clicks, box, (bx0, by0, bx1, by1), similar)
    tri = np.full((h, w), cv2.GC_BGD, np.uint8)
    tri[by0:by1, bx0:bx1] = cv2.GC_PR_BGD
    tri[prior] = cv2.GC_PR_FGD
    tri[pos] = cv2.GC_FGD
    tri[neg] = cv2.GC_BGD
    img = feature_image(rgb[by0:by1, bx0:bx1]) if is_grayscale(rgb) else rgb[by0:by1, bx0:bx1]
    out = np.zeros((h, w), bool)
    out[by0:by1, bx0:bx1] = _grabcut(img, tri[by0:by1, bx0:bx1], iterations)
    out = (_clean(out, min_fragment) | pos) & ~neg
    if not prior.any():
        return out
    return local_click_edit(prior, out, clicks, click_reach(box))


CLICK_REACH = 0.25
"""How far a negative click's correction reaches when it would remove most of the mask
(:func:`local_click_edit`), as a share of the object box's longer side (at least 8 px)."""


def click_reach(box: tuple[int, int, int, int]) -> float:
    """The reach in pixels of a negative click's too-large correction (:func:`local_click_edit`) for an object in ``box``."""
    return max(8.0, CLICK_REACH * max(box[2], box[3]))


def local_click_edit(prior: np.ndarray, proposal: np.ndarray, clicks, reach: float, *,
                     max_removed: float = 0.75) -> np.ndarray:  # fmt: skip
    """``prior`` (H, W) bool changed only where ``clicks`` (x, y, positive) ask: for each click, the
    part of ``proposal``'s change that it asks for (what the proposal adds for a positive click, what
    it removes for a negative one) connected to the clicked pixel, and that pixel. What a negative
    click would remove beyond ``max_removed`` of the mask so far is cut to the pixels within ``reach``
    px of it: a cut re-decided with a click's constraints can empty the whole mask (a negative click
    on the hand in front of a ball), and the user asked for one part to go."""
    from scipy import ndimage

    h, w = prior.shape
    out = prior.astype(bool).copy()
    yy, xx = np.ogrid[:h, :w]
    for cx, cy, positive in clicks:
        cx, cy = int(np.clip(cx, 0, w - 1)), int(np.clip(cy, 0, h - 1))
        change = proposal & ~out if positive else out & ~proposal
        for limit in (None, reach):
            if limit is not None:
                change &= (xx - cx) ** 2 + (yy - cy) ** 2 <= limit * limit
            c = change.copy()
            c[cy, cx] = True
            lab, _ = ndimage.label(c)
            region = lab == lab[cy, cx]
            if positive or region.sum() <= max_removed * max(int(out.sum()), 1):
                break
        out = out | region if positive else out & ~region
    return out


class ObjectPropagator:
    """Carries an object mask from frame to frame (see the module docstring)."""

    def __init__(self, config: PropagationConfig | None = None):
        import cv2

        self.cfg = config or PropagationConfig()
        self.flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self.prev_gray: np.ndarray | None = None
        self.prev_mask: np.ndarray | None = None
        self.grayscale = False
        self.colours: dict[str, np.ndarray] = {}  # the keyframe's object, person and background colour models
        self.key_area, self.key_size = 0, (0, 0)  # the keyframe mask's area and box size
        self.skin: np.ndarray | None = None  # the person's skin colour (face_skin_model), the latest frame's

    def reset(self, rgb: np.ndarray, mask: np.ndarray, person_prob: np.ndarray | None = None,
              landmarks: np.ndarray | None = None) -> None:  # fmt: skip
        """Start again from ``mask`` on frame ``rgb``. The colours of the object, of the
        background around it and, with ``person_prob`` (H, W) in [0, 1] on that frame, of the
        person around it (the pose model's mask off the object) are kept as colour models, which
        :meth:`step` uses against drift: what the propagation took of the person or of the
        background goes back to them; with ``landmarks`` too, the colour of the face's skin
        (:func:`face_skin_model`), which takes the hands in front of the object back to the person."""
        import cv2

        self.prev_gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        self.prev_mask = mask.astype(bool)
        self.grayscale = is_grayscale(rgb)  # colour does not separate anything: GrabCut on the feature image
        self.skin = face_skin_model(rgb, landmarks, person_prob, self.prev_mask) if self._skin_on(person_prob) else None
        ys_, xs_ = np.nonzero(self.prev_mask)
        self.key_area = len(ys_)
        self.key_size = (int(np.ptp(xs_)) + 1, int(np.ptp(ys_)) + 1) if len(ys_) else (0, 0)
        self.colours = {}
        if self.grayscale or self.prev_mask.sum() < 50:
            return
        ys, xs = _roi(self.prev_mask, self.cfg.roi_margin)
        obj = self.prev_mask[ys, xs]
        person = np.zeros_like(obj)
        if person_prob is not None:
            person = (person_prob[ys, xs] > self.cfg.person_threshold) & ~obj
        ring = ~obj & ~person
        px = rgb[ys, xs]
        # the object's colours away from the hands where enough are left: a hand on it is not its colour
        hands = object_hands(landmarks, rgb.shape[:2], self.key_area)[ys, xs]
        own = obj & ~hands if (obj & ~hands).sum() >= 0.5 * obj.sum() else obj
        for name, other in (("person", person), ("background", ring)):
            if other.sum() >= 100:
                self.colours["object"], self.colours[name] = _colour_models(px[own], px[other])

    def _skin_on(self, person_prob: np.ndarray | None) -> bool:
        """Whether the hands step runs: it is on, the frame has the pose model's probability and colour."""
        return person_prob is not None and self.cfg.skin_margin is not None and not self.grayscale

    def hand_skin(self, rgb: np.ndarray, mask: np.ndarray, person_prob: np.ndarray | None,
                  landmarks: np.ndarray | None) -> np.ndarray:  # fmt: skip
        """(H, W) bool: the pixels of ``mask`` near the hands, on the pose model's mask, whose colour
        the person's skin model explains better than the keyframe's object model by
        :attr:`PropagationConfig.skin_margin` (all False without a skin model, landmarks or an
        object model, when they would be over :attr:`PropagationConfig.skin_max_share` of the mask, or
        when the skin model takes over :attr:`PropagationConfig.skin_confusion` of the mask away from
        the hands); opened by a 3x3 square, so that a hand, not the speckles of a skin-like texture, goes."""
        import cv2

        cfg, out = self.cfg, np.zeros(mask.shape, bool)
        n = int(mask.sum())
        if self.skin is None or cfg.skin_margin is None or person_prob is None or "object" not in self.colours or not n:
            return out
        ys, xs = _roi(mask, 0.0, 2)
        sub = mask[ys, xs]
        hands = object_hands(landmarks, rgb.shape[:2], n)[ys, xs]
        near = sub & hands & (person_prob[ys, xs] > cfg.skin_person_threshold)
        px, obj_model = rgb[ys, xs], self.colours["object"]
        away = sub & ~hands
        if away.sum() >= 30 and better_explained(px, away, self.skin, obj_model, cfg.skin_margin).sum() > cfg.skin_confusion * away.sum():
            return out  # the skin model takes the object's own colours too (a skin-coloured object)
        skin = better_explained(px, near, self.skin, obj_model, cfg.skin_margin)
        skin = cv2.morphologyEx(skin.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
        if skin.sum() <= cfg.skin_max_share * n:
            out[ys, xs] = skin
        return out

    def key_without_hands(self, rgb: np.ndarray, mask: np.ndarray, person_prob: np.ndarray | None,
                          landmarks: np.ndarray | None) -> np.ndarray:  # fmt: skip
        """A keyframe's ``mask`` without the hands in front of the object (:meth:`hand_skin`, with
        the colour models of ``mask``), and the propagator reset on that mask."""
        self.reset(rgb, mask, person_prob, landmarks)
        skin = self.hand_skin(rgb, mask, person_prob, landmarks)
        if skin.any():
            mask = mask & ~skin
            self.reset(rgb, mask, person_prob, landmarks)
        return mask

    def _taken_back(self, rgb: np.ndarray, mask: np.ndarray, person_prob: np.ndarray | None, hands: np.ndarray) -> np.ndarray:
        """The pixels of ``mask`` (away from ``hands``) that the keyframe's person model (under the
        pose mask) or background model (elsewhere) explains better than its object model by the
        configured margins."""
        cfg, out = self.cfg, np.zeros_like(mask)
        person = np.zeros_like(mask) if person_prob is None else person_prob > cfg.person_threshold
        for name, where, margin in (("person", person, cfg.person_colour_margin),
                                    ("background", ~person, cfg.background_colour_margin)):  # fmt: skip
            if name in self.colours and margin is not None:
                out |= better_explained(rgb, mask & where & ~hands, self.colours[name], self.colours["object"], margin)
        return out

    def step(self, rgb: np.ndarray, person_prob: np.ndarray | None = None,
             landmarks: np.ndarray | None = None) -> tuple[np.ndarray, QCResult]:  # fmt: skip
        """The object mask of the next frame ``rgb`` (processing size) and its checks;
        ``person_prob`` (H, W) float in [0, 1]; ``landmarks`` (33, >=2) normalised MediaPipe
        landmarks. The mask returned leaves out the hands in front of the object (:meth:`hand_skin`,
        with the skin model of the latest frame whose face shows); the one carried on keeps them.
        Pixels of the new mask away from the hands whose colour the keyframe's person
        model (under the pose model's mask) or background model (elsewhere) explains better than
        its object model (:attr:`PropagationConfig.person_colour_margin`,
        :attr:`PropagationConfig.background_colour_margin`) go back to them: a leg or an arm that
        passes in front of the object is not carried along with it, nor is the floor it drifts
        onto (the pose model's mask itself often lies over an object near the body, so it cannot
        decide alone)."""
        import cv2

        cfg = self.cfg
        if self.prev_mask is None or not self.prev_mask.any():
            raise RuntimeError("ObjectPropagator.step before reset() with a non-empty mask")
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        ys, xs = _roi(self.prev_mask, cfg.roi_margin)
        g0, g1 = np.ascontiguousarray(self.prev_gray[ys, xs]), np.ascontiguousarray(gray[ys, xs])
        prev = self.prev_mask[ys, xs]
        hh, ww = g1.shape
        back = self.flow.calc(g1, g0, None)  # pixel x of the new frame sits at x + back(x) in the last one
        fwd = self.flow.calc(g0, g1, None)
        gx, gy = np.meshgrid(np.arange(ww, dtype=np.float32), np.arange(hh, dtype=np.float32))
        mx, my = gx + back[..., 0], gy + back[..., 1]
        warped = cv2.remap(prev.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderValue=0) >= 0.5
        fwd_at = cv2.remap(fwd, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        fb_err = np.linalg.norm(back + fwd_at, axis=-1)
        bad = fb_err > cfg.fb_tolerance + 0.05 * np.linalg.norm(back, axis=-1)
        n_warp = int(warped.sum())
        inconsistent = float((bad & warped).sum() / max(n_warp, 1))
        if n_warp == 0:
            new = np.zeros_like(warped)
        else:
            band = int(np.clip(round(0.12 * np.sqrt(n_warp)), 2, cfg.band))  # narrower for small objects
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
            core = cv2.erode(warped.astype(np.uint8), k).astype(bool)
            grown = cv2.dilate(warped.astype(np.uint8), k).astype(bool)
            tri = np.full(warped.shape, cv2.GC_BGD, np.uint8)
            tri[grown] = cv2.GC_PR_BGD
            tri[warped] = cv2.GC_PR_FGD
            tri[core & ~bad] = cv2.GC_FGD
            if person_prob is not None:
                person = person_prob[ys, xs] > cfg.person_threshold
                tri[person & grown & ~warped] = cv2.GC_PR_BGD  # do not grow onto the body
                # inside the object, as on keyframes: a pose mask over most of it is spreading onto it
                if (person & warped).sum() < 0.6 * n_warp:
                    tri[person & warped & (tri != cv2.GC_FGD)] = cv2.GC_PR_BGD
            img = feature_image(rgb[ys, xs]) if self.grayscale else rgb[ys, xs]
            new = _grabcut(img, tri, cfg.iterations)
            if self.colours:
                hands = object_hands(landmarks, rgb.shape[:2], n_warp)[ys, xs]
                new &= ~self._taken_back(rgb[ys, xs], new, None if person_prob is None else person_prob[ys, xs], hands)
            new = _clean(new, cfg.min_fragment)
        full = np.zeros_like(self.prev_mask)
        full[ys, xs] = new
        a0, a1 = float(self.prev_mask.sum()), float(full.sum())
        inter = float((new & warped).sum())
        union = float((new | warped).sum())
        qc = QCResult(area_ratio=a1 / max(a0, 1.0), warp_iou=inter / union if union else 0.0, flow_inconsistent=inconsistent)
        if a1 == 0:
            qc.ok, qc.reason = False, "the object mask became empty (object lost, hidden or out of the frame)"
        elif max(qc.area_ratio, 1 / max(qc.area_ratio, 1e-9)) > cfg.max_area_change:
            qc.ok, qc.reason = False, f"the object's area changed x{qc.area_ratio:.2f} from the frame before"
        elif qc.warp_iou < cfg.min_warp_iou:
            qc.ok, qc.reason = False, f"the refined mask disagrees with the flow (IoU {qc.warp_iou:.2f})"
        elif qc.flow_inconsistent > cfg.max_flow_inconsistent:
            qc.ok, qc.reason = False, f"the optical flow on the object is inconsistent ({qc.flow_inconsistent:.0%} of it)"
        self.prev_gray = gray
        if a1 > 0:
            self.prev_mask = full
        if self._skin_on(person_prob):
            skin = face_skin_model(rgb, landmarks, person_prob, full)
            self.skin = skin if skin is not None else self.skin
            full = full & ~self.hand_skin(rgb, full, person_prob, landmarks)
        return full, qc
