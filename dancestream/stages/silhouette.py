"""Silhouettes by background subtraction on chroma (Cr, Cb of YCrCb), refined with luma.

1. Image and background to YCrCb (OpenCV). The test is a distance in the (Cr, Cb) plane: a
   pixel differs from the backdrop when its chroma is further than ``threshold`` from the
   background's. Exposure changes and shadows scale the backdrop's chroma offsets along the
   line through neutral grey, so a pixel whose chroma lies within ``shadow_tolerance`` of that
   line between ``shadow_min`` and ``shadow_max`` times the background's, *and* whose luma is
   scaled by the same range, is a shadow (background). Pixels far brighter or darker than any
   lit or shadowed backdrop (``luma_margin``) are foreground whatever their chroma.
2. ``threshold`` absent: automatic, ``noise_factor`` times the image's median chroma distance
   (the backdrop's noise level, most pixels being backdrop), kept in
   ``[min_threshold, max_threshold]``.
3. Clean-up: connected components under ``min_area`` pixels dropped, holes under ``hole_area``
   filled.
4. Outline refinement. JPEG 4:2:0 halves the chroma resolution, so the chroma edge is blurred
   over ~2 pixels and a plain threshold gets either the recall or the IoU. Within ``band``
   pixels of the outline each pixel's coverage is estimated as a mix of the nearby foreground
   (mean of the sure interior in a ``window``) and the backdrop (the background image times the
   local shadow/exposure factor measured on the sure backdrop nearby), from the full-resolution
   luma and the chroma, each weighted by its contrast (chroma by ``chroma_weight``) and
   discounted where the foreground is textured (``texture``); pixels with coverage above
   ``coverage`` are foreground.

Everything is computed inside the bounding box of a coarse half-resolution chroma test.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from dancestream.engine.stage import Context, FrameStage, Var
from dancestream.errors import GraphError

DEFAULTS: dict[str, Any] = {
    "threshold": None,
    "noise_factor": 9.0,
    "min_threshold": 6.0,
    "max_threshold": 20.0,
    "shadow_min": 0.45,
    "shadow_max": 1.12,
    "shadow_tolerance": 5.0,
    "luma_margin": 10.0,
    "min_area": 30,
    "hole_area": 30,
    "refine": True,
    "band": 2,
    "window": 5,
    "chroma_weight": 3.0,
    "texture": 100.0,
    "coverage": 0.4,
}


@dataclass
class Background:
    """One camera's background, precomputed for :func:`chroma_mask` (planar float32)."""

    y: np.ndarray  # (H, W) luma
    cr: np.ndarray  # (H, W) Cr - 128
    cb: np.ndarray  # (H, W) Cb - 128
    ur: np.ndarray  # (H, W) cr / (cr^2 + cb^2): projection onto the shadow line
    ub: np.ndarray  # (H, W) cb / (cr^2 + cb^2)
    half: np.ndarray  # (H/2, W/2, 3) uint8 subsampled YCrCb (coarse test)
    _bounds: dict = field(default_factory=dict, repr=False)

    def luma_bounds(self, lo: float, hi: float, margin: float) -> tuple[np.ndarray, ...]:
        """Luma of the backdrop scaled by ``lo`` and ``hi`` (shadow / exposure range) and those
        bounds widened by ``margin`` (beyond them a pixel is foreground whatever its chroma)."""
        key = (lo, hi, margin)
        if key not in self._bounds:
            self._bounds[key] = (lo * self.y, hi * self.y, lo * self.y - margin, hi * self.y + margin)
        return self._bounds[key]

    @classmethod
    def from_rgb(cls, rgb: np.ndarray) -> "Background":
        ycc = to_ycc(rgb)
        f = ycc.astype(np.float32)
        cr, cb = f[..., 1] - 128.0, f[..., 2] - 128.0
        n2 = np.maximum(cr * cr + cb * cb, 1.0)
        return cls(np.ascontiguousarray(f[..., 0]), cr, cb, cr / n2, cb / n2,
                   cv2.resize(ycc, (ycc.shape[1] // 2, ycc.shape[0] // 2), interpolation=cv2.INTER_NEAREST))


@dataclass
class SilhouetteStatic:
    """Per-take constants: the backgrounds and the parameters."""

    backgrounds: list[Background]
    params: dict


def to_ycc(rgb: np.ndarray) -> np.ndarray:
    """YCrCb (uint8, OpenCV's BT.601 full range) of an RGB image ``(H, W, 3)``."""
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YCrCb)


def chroma_distance(ycc: np.ndarray, background_ycc: np.ndarray) -> np.ndarray:
    """Euclidean distance on (Cr, Cb) between an image and its background, ``(H, W)`` float32."""
    d = ycc[..., 1:].astype(np.float32) - background_ycc[..., 1:].astype(np.float32)
    return cv2.magnitude(np.ascontiguousarray(d[..., 0]), np.ascontiguousarray(d[..., 1]))


def clean_mask(mask: np.ndarray, min_area: int, hole_area: int) -> np.ndarray:
    """Remove foreground specks smaller than ``min_area`` and fill holes smaller than ``hole_area``.

    Background regions touching the array's edge are never holes.
    """
    m8 = mask.astype(np.uint8)
    if min_area > 0:
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=8, ltype=cv2.CV_32S)
        small = stats[:, cv2.CC_STAT_AREA] < min_area
        small[0] = False
        if small.any():
            keep = ~small
            keep[0] = False
            m8 = keep[lab].view(np.uint8)
    if hole_area > 0:
        n, lab, stats, _ = cv2.connectedComponentsWithStats(1 - m8, connectivity=4, ltype=cv2.CV_32S)
        H, W = m8.shape
        x, y, w, h = (stats[:, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        fill = (stats[:, cv2.CC_STAT_AREA] < hole_area) & (x > 0) & (y > 0) & (x + w < W) & (y + h < H)
        fill[0] = False
        if fill.any():
            m8 = m8 | fill[lab].view(np.uint8)
    return m8.astype(bool)


def _square(r: int) -> np.ndarray:
    return np.ones((2 * r + 1, 2 * r + 1), np.uint8)


def _coarse(ycc: np.ndarray, bg: Background) -> np.ndarray:
    """Chroma distance at half resolution (every other pixel), float32."""
    H, W = ycc.shape[:2]
    h = cv2.resize(ycc, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST)
    _, dcr, dcb = cv2.split(cv2.absdiff(h, bg.half))
    return cv2.magnitude(dcr.astype(np.float32), dcb.astype(np.float32))


def _roi(coarse: np.ndarray, shape: tuple[int, int], p: dict) -> tuple[slice, slice] | None:
    """Bounding box (with a margin) of the coarse chroma test, or None if empty."""
    hit = (coarse > p["min_threshold"]).view(np.uint8)
    # ignore isolated noise: a coarse pixel counts when a neighbour also differs
    hit = cv2.morphologyEx(hit, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    x, y, w, h = cv2.boundingRect(hit)
    if w == 0 or h == 0:
        return None
    m = 3 + p["band"] + p["window"]
    H, W = shape
    return slice(max(2 * y - m, 0), min(2 * (y + h) + m, H)), slice(max(2 * x - m, 0), min(2 * (x + w) + m, W))


def auto_threshold(coarse: np.ndarray, p: dict) -> float:
    """``noise_factor`` x the median chroma distance (most pixels being backdrop: its noise)."""
    q = coarse[::2, ::2].reshape(-1)
    med = float(np.partition(q, len(q) // 2)[len(q) // 2])
    return float(np.clip(p["noise_factor"] * med, p["min_threshold"], p["max_threshold"]))


def chroma_mask(image: np.ndarray, background: Background, **params: Any) -> np.ndarray:
    """Silhouette of one camera image.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    background : Background
        The camera's background (:meth:`Background.from_rgb`).
    **params
        As in :data:`DEFAULTS` (see the module docstring).

    Returns
    -------
    (H, W) bool
    """
    p = {**DEFAULTS, **params}
    ycc = to_ycc(image)
    H, W = ycc.shape[:2]
    out = np.zeros((H, W), dtype=bool)
    coarse = _coarse(ycc, background)
    roi = _roi(coarse, (H, W), p)
    if roi is None:
        return out
    rs, cs = roi
    Y, cr, cb = (x.astype(np.float32) for x in cv2.split(np.ascontiguousarray(ycc[rs, cs])))
    cr -= 128.0
    cb -= 128.0
    bg = background
    Yb, br, bb = bg.y[rs, cs], bg.cr[rs, cs], bg.cb[rs, cs]
    t = auto_threshold(coarse, p) if p["threshold"] is None else float(p["threshold"])
    lo, hi = p["shadow_min"], p["shadow_max"]
    dr, db = cr - br, cb - bb
    differs = (dr * dr + db * db) > t * t
    # shadow: chroma on the backdrop's line through grey, scaled like the luma
    s_c = cr * bg.ur[rs, cs] + cb * bg.ub[rs, cs]
    k = np.clip(s_c, lo, hi)
    er, eb = cr - k * br, cb - k * bb
    y_lo, y_hi, y_dark, y_bright = (x[rs, cs] for x in bg.luma_bounds(lo, hi, p["luma_margin"]))
    shadow = (Y > y_lo) & (Y < y_hi) & (s_c > lo - 0.1) & ((er * er + eb * eb) < p["shadow_tolerance"] ** 2)
    luma = (Y > y_bright) | (Y < y_dark)
    m = (differs & ~shadow) | luma
    if p["refine"] and p["band"] > 0:
        m = _refine(m, ycc[rs, cs], Y, cr, cb, Yb, br, bb, p)
    # clean-up inside the mask's bounding box plus one pixel: components are the same, and a
    # backdrop region touching that box's edge touches the region's edge or the outside
    x, y, w, h = cv2.boundingRect(m.view(np.uint8))
    if w == 0:
        return out
    hh, ww = m.shape
    br_, bc_ = slice(max(y - 1, 0), min(y + h + 1, hh)), slice(max(x - 1, 0), min(x + w + 1, ww))
    out[rs, cs][br_, bc_] = clean_mask(m[br_, bc_], p["min_area"], p["hole_area"])
    return out


def _refine(m: np.ndarray, ycc: np.ndarray, Y, cr, cb, Yb, br, bb, p: dict) -> np.ndarray:
    """Re-decide the pixels near the outline from the estimated coverage (module docstring)."""
    m8 = m.view(np.uint8)
    band, w = p["band"], p["window"]
    sure_fg = cv2.erode(m8, _square(1))
    near = cv2.dilate(m8, _square(band - 1)) if band > 1 else m8
    unsure8 = cv2.subtract(near, sure_fg)
    x, y, bw, bh = cv2.boundingRect(unsure8)
    if bw == 0:
        return m
    # window sums only over the band's bounding box (plus half a window: the windows outside it
    # are clipped at the region's edge exactly as they would be without the crop)
    h = w // 2
    hh, ww = m.shape
    rs, cs = slice(max(y - h, 0), min(y + bh + h, hh)), slice(max(x - h, 0), min(x + bw + h, ww))
    sfg = sure_fg[rs, cs]
    sbg = 1 - cv2.dilate(m8, _square(band))[rs, cs]
    yc = ycc[rs, cs]
    unsure = np.flatnonzero(unsure8[rs, cs])
    fg = cv2.bitwise_and(yc, yc, mask=sfg)
    yb8 = np.clip(Yb[rs, cs], 0, 255).astype(np.uint8)
    cnt = cv2.merge([sfg, sbg, yc[..., 0] * sbg, yb8 * sbg])
    k = (w, w)

    def box(a, sq=False):
        f = cv2.sqrBoxFilter if sq else cv2.boxFilter
        return f(a, cv2.CV_32F, k, normalize=False, borderType=cv2.BORDER_CONSTANT).reshape(-1, a.shape[-1])[unsure]

    S1, S2, N = box(fg), box(fg, True), box(cnt)  # (n, 3), (n, 3), (n, 4): exact integer sums
    nf = N[:, 0]
    ok = nf > 0.5
    nfi = 1.0 / np.maximum(nf, 1e-3)
    mean = S1 * nfi[:, None]
    var = np.maximum(S2 * nfi[:, None] - mean * mean, 0)
    yf, crf, cbf = mean[:, 0], mean[:, 1] - 128.0, mean[:, 2] - 128.0
    vy, vc = var[:, 0], var[:, 1] + var[:, 2]
    s = np.where(N[:, 1] > 0.5, (N[:, 2] + 0.5) / (N[:, 3] + 0.5), 1.0)
    s = np.clip(s, 0.3, 1.3)
    at = lambda a: a[rs, cs].reshape(-1)[unsure]  # noqa: E731
    yp, crp, cbp = at(Y), at(cr), at(cb)
    ybe, bre, bbe = s * at(Yb), s * at(br), s * at(bb)
    dy = yf - ybe
    a_y = (yp - ybe) / np.where(np.abs(dy) > 1e-3, dy, 1e-3)
    ecr, ecb = crf - bre, cbf - bbe
    n2 = np.maximum(ecr * ecr + ecb * ecb, 1e-3)
    a_c = ((crp - bre) * ecr + (cbp - bbe) * ecb) / n2
    w_y = dy * dy / (1.0 + vy / p["texture"])
    w_c = p["chroma_weight"] * n2 / (1.0 + vc / p["texture"])
    alpha = (w_y * a_y + w_c * a_c) / np.maximum(w_y + w_c, 1e-3)
    crop = m[rs, cs].copy()
    crop.reshape(-1)[unsure[ok]] = alpha[ok] > p["coverage"]
    out = m.copy()
    out[rs, cs] = crop
    return out


def silhouettes(images: np.ndarray, static: SilhouetteStatic) -> np.ndarray:
    """Silhouettes ``(C, H, W)`` bool of one frame's images ``(C, H, W, 3)``."""
    return np.stack([chroma_mask(images[c], static.backgrounds[c], **static.params) for c in range(len(images))])


def check_params(params: dict[str, Any]) -> dict[str, Any]:
    """Validated parameters (defaults filled in); one-line :class:`GraphError` otherwise."""
    bad = set(params) - set(DEFAULTS)
    if bad:
        raise GraphError(f"silhouette.chroma: unknown parameter(s) {sorted(bad)}; known: {sorted(DEFAULTS)}")
    p = {**DEFAULTS, **params}
    for k in ("noise_factor", "min_threshold", "max_threshold", "shadow_min", "shadow_max", "shadow_tolerance",
              "luma_margin", "chroma_weight", "texture", "coverage"):
        v = p[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1000:
            raise GraphError(f"silhouette.chroma: {k} must be a non-negative number, got {v!r}")
        p[k] = float(v)
    t = p["threshold"]
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t < 255):
        raise GraphError(f"silhouette.chroma: threshold must be a number in (0, 255) or absent (automatic), got {t!r}")
    for k in ("min_area", "hole_area", "band", "window"):
        v = p[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise GraphError(f"silhouette.chroma: {k} must be a non-negative integer, got {v!r}")
    if p["window"] % 2 == 0 or p["window"] < 3:
        raise GraphError(f"silhouette.chroma: window must be an odd integer >= 3, got {p['window']}")
    if not isinstance(p["refine"], bool):
        raise GraphError(f"silhouette.chroma: refine must be true or false, got {p['refine']!r}")
    if p["min_threshold"] > p["max_threshold"]:
        raise GraphError("silhouette.chroma: min_threshold is above max_threshold")
    if not 0 < p["shadow_min"] < 1 <= p["shadow_max"]:
        raise GraphError("silhouette.chroma: need 0 < shadow_min < 1 <= shadow_max")
    return p


class ChromaSilhouette(FrameStage):
    """``silhouette.chroma``: foreground masks by background subtraction on Cr, Cb.

    Parameters are those of :data:`DEFAULTS` (``threshold`` absent = automatic).
    """

    name = "silhouette.chroma"
    inputs = ("frames/image",)
    version = "1"

    def __init__(self, **params: Any) -> None:
        super().__init__(**check_params(params))

    def outputs(self, ctx: Context) -> dict[str, Var]:
        return {"silhouettes/mask": Var(("camera", "row", "col"), "bool",
                                        attrs={"long_name": "foreground silhouette", "units": "1"})}

    def setup(self, ctx: Context) -> SilhouetteStatic:
        return SilhouetteStatic([Background.from_rgb(b) for b in ctx.background], dict(self.params))

    def compute(self, static: SilhouetteStatic, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"silhouettes/mask": silhouettes(np.asarray(inputs["frames/image"]), static)}
