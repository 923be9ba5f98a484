"""Object masks from one hint: GrabCut from a box (or a given mask) on a keyframe, then
propagation frame to frame: DIS optical flow warps the last mask, GrabCut re-decides a band
around the warped edge (person pixels only *probably* background, since the pose mask bleeds onto
held objects), small fragments are dropped, and three checks flag a frame whose result should not
be trusted: an area jump, forward-backward flow inconsistency on the object, and low IoU between
the warped and the refined mask.

All work is done at the processing size, on a region around the object (flow and GrabCut cost
scale with the region, not the frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ObjectPropagator", "PropagationConfig", "QCResult", "segment_from_box"]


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
        soft = fg & (m == cv2.GC_PR_FGD)
        if soft.any():
            px = bgr[soft].astype(np.float64)
            drop = _gmm_loglik(bgd, px) - _gmm_loglik(fgd, px) > colour_margin
            ys, xs = np.nonzero(soft)
            fg[ys[drop], xs[drop]] = False
    return fg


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


def segment_from_box(rgb: np.ndarray, box: tuple[int, int, int, int], person_prob: np.ndarray | None = None, *,
                     iterations: int = 5, person_threshold: float = 0.5, min_fragment: float = 0.15,
                     min_fill: float = 0.2) -> np.ndarray:  # fmt: skip
    """GrabCut of ``rgb`` (H, W, 3) from ``box`` = (x, y, w, h) in its pixels: outside the box is
    background, inside probably foreground except person pixels (probably background). The pose
    mask also spreads onto objects in front of the person (a chair pushed from behind): when the
    result with it fills under ``min_fill`` of the box, GrabCut runs again without it and the
    larger mask is kept (a box is drawn around the object, so the object fills a good part of it)."""
    import cv2

    x, y, bw, bh = box
    h, w = rgb.shape[:2]
    tri = np.full((h, w), cv2.GC_BGD, np.uint8)
    tri[y:y + bh, x:x + bw] = cv2.GC_PR_FGD
    plain = tri.copy()
    person_used = False
    if person_prob is not None:
        inside = tri == cv2.GC_PR_FGD
        person = inside & (person_prob > person_threshold)
        # the pose mask spreads onto held objects: where it covers most of the box it says nothing
        if person.sum() < 0.6 * inside.sum():
            tri[person] = cv2.GC_PR_BGD
            person_used = bool(person.any())
    # work on the box plus a margin: GrabCut needs background colour samples around the object
    m = max(bw, bh) + 16
    ys, xs = slice(max(0, y - m), min(h, y + bh + m)), slice(max(0, x - m), min(w, x + bw + m))

    def cut(trimap: np.ndarray) -> np.ndarray:
        out = np.zeros((h, w), bool)
        out[ys, xs] = _grabcut(rgb[ys, xs], trimap[ys, xs], iterations)
        return _clean(out, min_fragment)

    out = cut(tri)
    area = max(bw * bh, 1)
    if person_used and out.sum() < min_fill * area:
        alt = cut(plain)
        if alt.sum() > out.sum():
            out = alt
    return out


class ObjectPropagator:
    """Carries an object mask from frame to frame (see the module docstring)."""

    def __init__(self, config: PropagationConfig | None = None):
        import cv2

        self.cfg = config or PropagationConfig()
        self.flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        self.prev_gray: np.ndarray | None = None
        self.prev_mask: np.ndarray | None = None

    def reset(self, rgb: np.ndarray, mask: np.ndarray) -> None:
        import cv2

        self.prev_gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        self.prev_mask = mask.astype(bool)

    def step(self, rgb: np.ndarray, person_prob: np.ndarray | None = None) -> tuple[np.ndarray, QCResult]:
        """The object mask of the next frame ``rgb`` (processing size) and its checks;
        ``person_prob`` (H, W) float in [0, 1]."""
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
            new = _clean(_grabcut(rgb[ys, xs], tri, cfg.iterations), cfg.min_fragment)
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
        return full, qc
