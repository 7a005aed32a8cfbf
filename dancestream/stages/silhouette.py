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

Everything is computed inside the bounding box of a coarse half-resolution chroma test, with
integer arithmetic on the uint8 YCrCb planes where the test allows it. The steps on scattered
pixels (the shadow test, only where the chroma differs and the luma is in range; the coverage of
the uncertain outline pixels) run once for all cameras of a frame; the hole labelling runs only
when the Euler number says there are holes. The result is the same as computing each step on
the whole image, camera by camera.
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
    """One camera's background, precomputed for :func:`chroma_mask`."""

    y: np.ndarray  # (H, W) float32 luma
    cr: np.ndarray  # (H, W) float32 Cr - 128
    cb: np.ndarray  # (H, W) float32 Cb - 128
    ur: np.ndarray  # (H, W) float32 cr / (cr^2 + cb^2): projection onto the shadow line
    ub: np.ndarray  # (H, W) float32 cb / (cr^2 + cb^2)
    half: np.ndarray  # (H/2, W/2, 3) uint8 subsampled YCrCb (coarse test)
    ycc: np.ndarray | None = None  # (H, W, 3) uint8 YCrCb
    y8: np.ndarray | None = None  # (H, W) uint8 luma
    _bounds: dict = field(default_factory=dict, repr=False)

    def luma_bounds(self, lo: float, hi: float, margin: float) -> tuple[np.ndarray, ...]:
        """Luma of the backdrop scaled by ``lo`` and ``hi`` (shadow / exposure range) and those
        bounds widened by ``margin`` (beyond them a pixel is foreground whatever its chroma),
        float32, plus the last two as uint8 thresholds for integer luma: ``Y > bright`` iff
        ``Y > floor(bright)``, ``Y < dark`` iff ``Y < max(ceil(dark), 0)``."""
        key = (lo, hi, margin)
        if key not in self._bounds:
            y_lo, y_hi, y_dark, y_bright = lo * self.y, hi * self.y, lo * self.y - margin, hi * self.y + margin
            t_bright = np.clip(np.floor(y_bright), 0, 255).astype(np.uint8)  # Y > 255: never
            t_dark = np.clip(np.ceil(y_dark), 0, 255).astype(np.uint8)  # Y < 0: never
            self._bounds[key] = (y_lo, y_hi, y_dark, y_bright, t_dark, t_bright)
        return self._bounds[key]

    def packed(self, lo: float, hi: float, margin: float) -> np.ndarray:
        """Per-pixel float32 rows ``(H*W, 8)``: cr, cb, ur, ub, lo * y, hi * y, y, 0 (what the
        shadow test and the refinement read at scattered pixels: one gather per camera)."""
        key = ("packed", lo, hi, margin)
        if key not in self._bounds:
            y_lo, y_hi = self.luma_bounds(lo, hi, margin)[:2]
            cols = (self.cr, self.cb, self.ur, self.ub, y_lo, y_hi, self.y, np.zeros_like(self.y))
            self._bounds[key] = np.ascontiguousarray(np.stack([c.reshape(-1) for c in cols], axis=1))
        return self._bounds[key]

    @classmethod
    def from_rgb(cls, rgb: np.ndarray) -> "Background":
        ycc = to_ycc(rgb)
        f = ycc.astype(np.float32)
        cr, cb = f[..., 1] - 128.0, f[..., 2] - 128.0
        n2 = np.maximum(cr * cr + cb * cb, 1.0)
        return cls(np.ascontiguousarray(f[..., 0]), cr, cb, cr / n2, cb / n2,
                   cv2.resize(ycc, (ycc.shape[1] // 2, ycc.shape[0] // 2), interpolation=cv2.INTER_NEAREST), ycc,
                   np.ascontiguousarray(ycc[..., 0]))


@dataclass
class SilhouetteStatic:
    """Per-take constants: the backgrounds and the parameters."""

    backgrounds: list[Background]
    params: dict
    halves: np.ndarray | None = None  # (C, H/2, W/2, 3) the backgrounds' halves, stacked


def to_ycc(rgb: np.ndarray) -> np.ndarray:
    """YCrCb (uint8, OpenCV's BT.601 full range) of an RGB image ``(H, W, 3)``."""
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YCrCb)


def chroma_distance(ycc: np.ndarray, background_ycc: np.ndarray) -> np.ndarray:
    """Euclidean distance on (Cr, Cb) between an image and its background, ``(H, W)`` float32."""
    d = ycc[..., 1:].astype(np.float32) - background_ycc[..., 1:].astype(np.float32)
    return cv2.magnitude(np.ascontiguousarray(d[..., 0]), np.ascontiguousarray(d[..., 1]))


_QUAD_CODE = np.array([[1, 2], [4, 8]], np.float32)
# Gray's bit-quad weights + 2 (as uint8): +1 one pixel set, -1 three set, -2 the two diagonals
_QUAD_WEIGHT = (np.array([0, 1, 1, 0, 1, 0, -2, -1, 1, -2, 0, -1, 0, -1, -1, 0] + [0] * 240) + 2).astype(np.uint8)


def euler_number8(m8: np.ndarray) -> int:
    """Euler number (components minus holes) of a 0/1 uint8 image with 8-connected foreground
    and 4-connected background, outside the image being background (Gray's bit-quad counts:
    ``(Q1 - Q3 - 2 QD) / 4`` over the 2x2 windows)."""
    p = cv2.copyMakeBorder(m8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    code = cv2.filter2D(p, cv2.CV_8U, _QUAD_CODE, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
    # the last row and column of ``code`` are windows hanging over the zero border: weight 0
    total = cv2.sumElems(cv2.LUT(code, _QUAD_WEIGHT))[0] - 2 * code.size
    return int(round(total)) // 4


def clean_mask(mask: np.ndarray, min_area: int, hole_area: int) -> np.ndarray:
    """Remove foreground specks smaller than ``min_area`` and fill holes smaller than ``hole_area``.

    Foreground is 8-connected, background 4-connected; background regions touching the array's
    edge are never holes. The holes are labelled only when the Euler number says there are some.
    """
    m8 = mask.astype(np.uint8)
    n_fg = None
    if min_area > 0:
        n, lab, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(m8, 8, cv2.CV_32S, cv2.CCL_GRANA)
        small = stats[:, cv2.CC_STAT_AREA] < min_area
        small[0] = False
        if small.any():
            m8 = _drop_labels(m8, lab, stats, np.flatnonzero(small), 0)
        n_fg = n - 1 - int(small.sum())
    if hole_area > 0 and (n_fg is None or n_fg != euler_number8(m8)):
        n, lab, stats, _ = cv2.connectedComponentsWithStats(1 - m8, connectivity=4, ltype=cv2.CV_32S)
        H, W = m8.shape
        x, y, w, h = (stats[:, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        fill = (stats[:, cv2.CC_STAT_AREA] < hole_area) & (x > 0) & (y > 0) & (x + w < W) & (y + h < H)
        fill[0] = False
        if fill.any():
            m8 = _drop_labels(m8, lab, stats, np.flatnonzero(fill), 1)
    return m8.astype(bool)


def _drop_labels(m8: np.ndarray, lab: np.ndarray, stats: np.ndarray, ids: np.ndarray, value: int) -> np.ndarray:
    """``m8`` with the pixels of the components ``ids`` of ``lab`` set to ``value`` (a copy; a
    few small components: each within its bounding box, else one lookup over the labels)."""
    if len(ids) > 16:
        sel = np.zeros(len(stats), bool)
        sel[ids] = True
        return np.where(sel[lab], np.uint8(value), m8)
    m8 = m8.copy()
    for i in ids:
        x, y, w, h = (int(v) for v in stats[i, :4])
        sub = m8[y: y + h, x: x + w]
        sub[lab[y: y + h, x: x + w] == i] = value
    return m8


def _square(r: int) -> np.ndarray:
    return np.ones((2 * r + 1, 2 * r + 1), np.uint8)


def _coarse(image: np.ndarray, bg: Background) -> np.ndarray:
    """Chroma distance at half resolution (every other pixel), float32.

    The image is subsampled before the colour conversion (the conversion is per pixel, so this
    equals converting the whole image and subsampling)."""
    H, W = image.shape[:2]
    h = to_ycc(cv2.resize(image, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST))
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


def chroma_mask(image: np.ndarray, background: Background, coarse: np.ndarray | None = None,
                **params: Any) -> np.ndarray:
    """Silhouette of one camera image.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB
    background : Background
        The camera's background (:meth:`Background.from_rgb`).
    coarse : (H/2, W/2) float32, optional
        The half-resolution chroma distance if already computed (:func:`coarse_distances`).
    **params
        As in :data:`DEFAULTS` (see the module docstring).

    Returns
    -------
    (H, W) bool
    """
    return _masks([image], [background], [coarse], {**DEFAULTS, **params})[0]


def _nonzero_rc(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64, raster order) of the nonzero pixels of a 2-d uint8 array."""
    pts = cv2.findNonZero(a)
    if pts is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pts = pts.reshape(-1, 2).astype(np.int64)
    return pts[:, 1], pts[:, 0]


def _split(a: np.ndarray, counts: list[int]) -> list[np.ndarray]:
    return np.split(a, np.cumsum(counts)[:-1]) if len(counts) > 1 else [a]


def _masks(images, backgrounds: list[Background], coarse: list, p: dict) -> list[np.ndarray]:
    """Silhouettes of several cameras' images; the steps on scattered pixels (the shadow test,
    the refinement's coverage) run once for all cameras, the image steps camera by camera."""
    lo, hi = p["shadow_min"], p["shadow_max"]
    outs, cams = [], []
    for c, (image, bg) in enumerate(zip(images, backgrounds)):
        image = np.ascontiguousarray(image)
        H, W = image.shape[:2]
        outs.append(np.zeros((H, W), dtype=bool))
        if bg.ycc is None:  # a Background made by an older version
            bg.ycc = np.ascontiguousarray(np.dstack([bg.y, bg.cr + 128.0, bg.cb + 128.0]).astype(np.uint8))
            bg.y8 = np.ascontiguousarray(bg.ycc[..., 0])
        co = _coarse(image, bg) if coarse[c] is None else coarse[c]
        roi = _roi(co, (H, W), p)
        if roi is None:
            continue
        rs, cs = roi
        ycc = to_ycc(np.ascontiguousarray(image[rs, cs]))  # the region only (per-pixel conversion)
        t = auto_threshold(co, p) if p["threshold"] is None else float(p["threshold"])
        # differs: squared chroma distance (exact integers) above t^2 (compared in float32, as t * t)
        d = cv2.absdiff(ycc, np.ascontiguousarray(bg.ycc[rs, cs]))
        d2 = cv2.transform(cv2.LUT(d, _SQUARES), _CHROMA_SUM)
        differs = cv2.compare(d2, float(np.floor(np.float32(t * t))), cv2.CMP_GT)
        # luma: far brighter or darker than any lit or shadowed backdrop (integer thresholds)
        t_dark, t_bright = bg.luma_bounds(lo, hi, p["luma_margin"])[4:]
        Y8 = cv2.extractChannel(ycc, 0)
        luma = cv2.bitwise_or(cv2.compare(Y8, np.ascontiguousarray(t_bright[rs, cs]), cv2.CMP_GT),
                              cv2.compare(Y8, np.ascontiguousarray(t_dark[rs, cs]), cv2.CMP_LT))
        rr, cc = _nonzero_rc(cv2.subtract(differs, luma))  # (0/255 masks: differs and not luma)
        cand = rr * (cs.stop - cs.start) + cc
        g = (rr + rs.start) * W + (cc + cs.start)  # flat index in the full image
        cams.append(dict(c=c, rs=rs, cs=cs, ycc=ycc, Y8=Y8, m8=cv2.bitwise_or(differs, luma), cand=cand,
                         px=np.take(ycc.reshape(-1, 3), cand, axis=0),
                         bgp=np.take(bg.packed(lo, hi, p["luma_margin"]), g, axis=0)))
    if not cams:
        return outs
    # shadow (only where it matters: chroma differs, luma within range), all cameras at once:
    # chroma on the backdrop's line through grey, scaled like the luma
    px = np.concatenate([k["px"] for k in cams]).astype(np.float32)
    bgp = np.concatenate([k["bgp"] for k in cams])
    Yc, cr, cb = px[:, 0], px[:, 1] - 128.0, px[:, 2] - 128.0
    br, bb = bgp[:, 0], bgp[:, 1]
    s_c = cr * bgp[:, 2] + cb * bgp[:, 3]
    k_ = np.clip(s_c, lo, hi)
    er, eb = cr - k_ * br, cb - k_ * bb
    shadow = (Yc > bgp[:, 4]) & (Yc < bgp[:, 5]) & (s_c > lo - 0.1) & ((er * er + eb * eb) < p["shadow_tolerance"] ** 2)
    for k, sh in zip(cams, _split(shadow, [len(k["cand"]) for k in cams])):
        k["m8"].reshape(-1)[k["cand"][sh]] = 0
        k["m"] = k["m8"] > 0
    if p["refine"] and p["band"] > 0:
        _refine_all(cams, backgrounds, p)
    for k in cams:
        # clean-up inside the mask's bounding box plus one pixel: components are the same, and a
        # backdrop region touching that box's edge touches the region's edge or the outside
        m = k["m"]
        x, y, w, h = cv2.boundingRect(m.view(np.uint8))
        if w == 0:
            continue
        hh, ww = m.shape
        br_, bc_ = slice(max(y - 1, 0), min(y + h + 1, hh)), slice(max(x - 1, 0), min(x + w + 1, ww))
        outs[k["c"]][k["rs"], k["cs"]][br_, bc_] = clean_mask(m[br_, bc_], p["min_area"], p["hole_area"])
    return outs


_SQUARES = (np.arange(256, dtype=np.float32) ** 2).reshape(1, 256)
_CHROMA_SUM = np.array([[0.0, 1.0, 1.0]], np.float32)
_SQUARES16 = (np.arange(256) ** 2).astype(np.uint16).reshape(1, 256)


def _refine_all(cams: list[dict], backgrounds: list[Background], p: dict) -> None:
    """Re-decide the pixels near the outline from the estimated coverage (module docstring), for
    the cameras' regions ``cams`` (``m``, ``ycc``, ``Y8``, ``rs``, ``cs``; ``m`` is replaced).

    Window sums come from box filters over each region (contiguous arrays: OpenCV copies strided
    views slowly), the coverage from their values at the uncertain pixels, all cameras at once."""
    band, w = p["band"], p["window"]
    k_ = (w, w)

    def box(a, idx, sq=False):  # window sums (exact integers) at the pixels idx
        if sq and w <= 15:  # up to w^2 * 255^2 < 2^24: squares as 16 bits summed in 32-bit integers
            # (exact, as the float32 sums of sqrBoxFilter at these sizes, and faster)
            s = cv2.boxFilter(cv2.LUT(a, _SQUARES16), cv2.CV_32S, k_, normalize=False, borderType=cv2.BORDER_CONSTANT)
        elif sq:
            s = cv2.sqrBoxFilter(a, cv2.CV_32F, k_, normalize=False, borderType=cv2.BORDER_CONSTANT)
        else:  # up to w^2 * 255: 16 bits (faster) while w <= 15
            s = cv2.boxFilter(a, cv2.CV_16U if w <= 15 else cv2.CV_32F, k_, normalize=False,
                              borderType=cv2.BORDER_CONSTANT)
        return np.take(s.reshape(-1, a.shape[-1]), idx, axis=0)

    parts = []
    for k in cams:
        m8 = k["m"].view(np.uint8)
        sure_fg = cv2.erode(m8, _square(1))
        near = cv2.dilate(m8, _square(band - 1)) if band > 1 else m8
        unsure8 = cv2.subtract(near, sure_fg)  # 0/1
        x, y, bw, bh = cv2.boundingRect(unsure8)
        k["unsure"] = np.zeros(0, np.int64)
        if bw == 0:
            continue
        # window sums over the band's bounding box plus half a window only (the windows outside
        # it are clipped at the region's edge exactly as they would be without the crop)
        h = w // 2
        hh, ww = m8.shape
        r_, c_ = slice(max(y - h, 0), min(y + bh + h, hh)), slice(max(x - h, 0), min(x + bw + h, ww))
        cw = c_.stop - c_.start
        ur, uc = _nonzero_rc(unsure8[r_, c_])
        unsure = ur * cw + uc
        k["unsure"] = (ur + r_.start) * ww + (uc + c_.start)  # in the region
        bg = backgrounds[k["c"]]
        rs, cs = k["rs"], k["cs"]
        crop = lambda a: np.ascontiguousarray(a[r_, c_])  # noqa: E731  (OpenCV copies views slowly)
        sfg = crop(sure_fg)
        sbg = 1 - crop(cv2.dilate(m8, _square(band)))
        ycc = crop(k["ycc"])
        fg = cv2.bitwise_and(ycc, ycc, mask=sfg)
        yb8 = np.ascontiguousarray(bg.y8[rs.start + r_.start: rs.start + r_.stop, cs.start + c_.start: cs.start + c_.stop])
        cnt = cv2.merge([sfg, sbg, crop(k["Y8"]) * sbg, yb8 * sbg])  # (sbg is 0/1)
        g = (ur + rs.start + r_.start) * bg.y.shape[1] + (uc + cs.start + c_.start)  # flat index in the full image
        parts.append((k, box(fg, unsure), box(fg, unsure, True), box(cnt, unsure),
                      np.take(ycc.reshape(-1, 3), unsure, axis=0),
                      np.take(bg.packed(p["shadow_min"], p["shadow_max"], p["luma_margin"]), g, axis=0)))
    if not parts:
        return
    S1, S2, N, px, bgp = (np.concatenate([q[i] for q in parts]) for i in range(1, 6))
    S1, S2, N = S1.astype(np.float32), S2.astype(np.float32), N.astype(np.float32)  # (exact integers)
    nf = N[:, 0]
    ok = nf > 0.5
    nfi = 1.0 / np.maximum(nf, 1e-3)
    mean = S1 * nfi[:, None]
    var = np.maximum(S2 * nfi[:, None] - mean * mean, 0)
    yf, crf, cbf = mean[:, 0], mean[:, 1] - 128.0, mean[:, 2] - 128.0
    vy, vc = var[:, 0], var[:, 1] + var[:, 2]
    s = np.where(N[:, 1] > 0.5, (N[:, 2] + 0.5) / (N[:, 3] + 0.5), 1.0)
    s = np.clip(s, 0.3, 1.3)
    px = px.astype(np.float32)
    yp, crp, cbp = px[:, 0], px[:, 1] - 128.0, px[:, 2] - 128.0
    ybe, bre, bbe = s * bgp[:, 6], s * bgp[:, 0], s * bgp[:, 1]
    dy = yf - ybe
    a_y = (yp - ybe) / np.where(np.abs(dy) > 1e-3, dy, 1e-3)
    ecr, ecb = crf - bre, cbf - bbe
    n2 = np.maximum(ecr * ecr + ecb * ecb, 1e-3)
    a_c = ((crp - bre) * ecr + (cbp - bbe) * ecb) / n2
    w_y = dy * dy / (1.0 + vy / p["texture"])
    w_c = p["chroma_weight"] * n2 / (1.0 + vc / p["texture"])
    alpha = (w_y * a_y + w_c * a_c) / np.maximum(w_y + w_c, 1e-3)
    fgd = alpha > p["coverage"]
    counts = [len(q[0]["unsure"]) for q in parts]
    for q, o, f in zip(parts, _split(ok, counts), _split(fgd, counts)):
        k = q[0]
        out = k["m"].copy()
        out.reshape(-1)[k["unsure"][o]] = f[o]
        k["m"] = out


def coarse_distances(images: np.ndarray, halves: np.ndarray) -> np.ndarray:
    """Half-resolution chroma distances ``(C, H/2, W/2)`` of all cameras (as :func:`_coarse`,
    one colour conversion for all); ``halves`` the stacked :attr:`Background.half`."""
    C, H, W = images.shape[:3]
    h = np.empty((C, H // 2, W // 2, 3), np.uint8)
    for c in range(C):  # (cv2.resize: a strided numpy copy is several times slower)
        cv2.resize(images[c], (W // 2, H // 2), dst=h[c], interpolation=cv2.INTER_NEAREST)
    h = to_ycc(h.reshape(C * (H // 2), W // 2, 3))
    _, dcr, dcb = cv2.split(cv2.absdiff(h, halves.reshape(h.shape)))
    return cv2.magnitude(dcr.astype(np.float32), dcb.astype(np.float32)).reshape(C, H // 2, W // 2)


def silhouettes(images: np.ndarray, static: SilhouetteStatic) -> np.ndarray:
    """Silhouettes ``(C, H, W)`` bool of one frame's images ``(C, H, W, 3)``."""
    if getattr(static, "halves", None) is None:
        static.halves = np.stack([b.half for b in static.backgrounds])
    coarse = coarse_distances(np.ascontiguousarray(images), static.halves)
    return np.stack(_masks(images, static.backgrounds, coarse, {**DEFAULTS, **static.params}))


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
        p = self.params
        bgs = [Background.from_rgb(b) for b in ctx.background]
        for b in bgs:  # the per-pixel tables of these parameters, computed once
            b.packed(p["shadow_min"], p["shadow_max"], p["luma_margin"])
        return SilhouetteStatic(bgs, dict(p), np.stack([b.half for b in bgs]))

    def compute(self, static: SilhouetteStatic, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"silhouettes/mask": silhouettes(np.asarray(inputs["frames/image"]), static)}
