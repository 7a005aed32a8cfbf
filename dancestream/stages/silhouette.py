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
3. The test runs at half resolution, on every other pixel (JPEG 4:2:0 stores the chroma at half
   resolution anyway); clean-up there: connected components under ``min_area`` pixels dropped,
   holes under ``hole_area`` filled (areas in full-resolution pixels).
4. Outline refinement at full resolution. The pixels between two samples that disagree, the 2x2
   blocks of the samples at the outline, and those of narrow gaps and their neighbours get a
   coverage (a gap: a sample that fails the shadow test with a luma above ``1 - gap_luma`` times
   the backdrop's and a chroma difference under ``gap_chroma`` times the threshold, or a hole the
   clean-up filled; 4:2:0 gives a 3-pixel gap between the legs the chroma of both sides): a mix
   of the foreground and the backdrop (the background times the local shadow/exposure factor of
   the backdrop samples beyond the outline). The chroma's estimate
   uses the mean of the foreground samples in a ``window`` of samples, the unmixed ones (all 8
   neighbours foreground) weighted 10 to 1. The luma's partner is chosen per pixel among that
   mean and the darkest and the brightest of the outline pixels around (3x3): the one whose
   coverage is closest to the chroma's (stripes, checks and hair: the window's mean is not the
   colour an outline pixel mixes with, and a wrong partner puts a dark outline pixel on the far
   side of the backdrop). The two estimates are averaged with inverse-variance weights: noise
   (``luma_noise``, ``chroma_noise`` levels) over contrast, plus a floor for the luma partner's
   error (``luma_bias``) and for the chroma's blur (``chroma_blur``: 4:2:0 chroma is a 2x2 mean,
   so the chroma of an outline pixel is partly its neighbours'; the luma is the sharp one).
   The floor's shadows (contact shadows under the feet are darker than the backdrop samples
   nearby, and a dark partner explains them as a mix): a pixel whose chroma is the backdrop's
   scaled by its own shade factor (luma / background luma, within the shadow range; residual under
   ``shadow_tolerance``), no more than ``shadow_depth`` below the nearby backdrop's factor and with
   no pixel around lighter by more than ``shadow_step`` (in a shadow the factor is smooth; a mixed
   outline pixel of a dark object has the lit backdrop next to it, and 4:2:0 mixes its chroma),
   unless the chroma's coverage is above 0.5, is the backdrop: coverage 0 (``shadow_step`` 0: not
   used). The coverage image (the samples' 0/1 elsewhere) is smoothed by a Gaussian of ``smooth``
   pixels; pixels above ``coverage`` are foreground. A pixel whose centre is covered can show a
   coverage of 0.5 (the image's pixel is a 2x2 sub-sample mean): ``coverage`` below 0.5 keeps
   those (recall first), at the price of about half of them being one pixel too many.

Speed: a chroma test on every fourth pixel gives each camera's region of interest (its box plus a
margin); the half-resolution regions of all cameras of a frame are stacked into one image,
separated by empty rows and columns wider than any filter's reach, and every image step runs once
on that stack; the full-resolution work touches only the outline's pixels (gathered). A camera's
result does not depend on the others (the same alone or with them).
"""
from __future__ import annotations

import functools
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
    "shadow_min": 0.38,
    "shadow_max": 1.12,
    "shadow_tolerance": 5.0,
    "luma_margin": 10.0,
    "min_area": 30,
    "hole_area": 30,
    "refine": True,
    "window": 5,
    "luma_noise": 3.0,
    "luma_bias": 0.15,
    "chroma_noise": 2.0,
    "chroma_blur": 0.25,
    "smooth": 0.6,
    "coverage": 0.35,
    "gap_chroma": 2.0,
    "gap_luma": 0.12,
    "shadow_step": 0.2,
    "shadow_depth": 0.35,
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
    tables: dict = field(default_factory=dict, repr=False)  # stacked per-pixel tables (see _tables)


def to_ycc(rgb: np.ndarray) -> np.ndarray:
    """YCrCb (uint8, OpenCV's BT.601 full range) of an RGB image ``(H, W, 3)``."""
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YCrCb)


def chroma_distance(ycc: np.ndarray, background_ycc: np.ndarray) -> np.ndarray:
    """Euclidean distance on (Cr, Cb) between an image and its background, ``(H, W)`` float32."""
    d = ycc[..., 1:].astype(np.float32) - background_ycc[..., 1:].astype(np.float32)
    return cv2.magnitude(np.ascontiguousarray(d[..., 0]), np.ascontiguousarray(d[..., 1]))


def clean_mask(mask: np.ndarray, min_area: int, hole_area: int) -> np.ndarray:
    """Remove foreground specks smaller than ``min_area`` and fill holes smaller than ``hole_area``.

    Foreground is 8-connected, background 4-connected; background regions touching the array's
    edge are never holes (the holes: what a flood fill of the background from outside leaves).
    Areas are counted over the few pixels concerned only (a count over the whole labelling, or
    OpenCV's statistics, cost several times the labelling).
    """
    m8 = mask.astype(np.uint8)
    if min_area > 0:
        n, lab = cv2.connectedComponentsWithAlgorithm(m8, 8, cv2.CV_32S, cv2.CCL_GRANA)
        if n > 1:
            small = np.bincount(lab[m8 > 0], minlength=n) < min_area
            small[0] = False
            if small.any():
                m8 = _relabel(lab, np.where(small, 0, 1).astype(np.uint8))
    if hole_area > 0:
        out = cv2.copyMakeBorder(m8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        cv2.floodFill(out, None, (0, 0), 2, flags=4)
        holes = out[1:-1, 1:-1] == 0
        if holes.any():
            h8 = holes.view(np.uint8)
            n, lab = cv2.connectedComponentsWithAlgorithm(h8, 4, cv2.CV_32S, cv2.CCL_DEFAULT)
            fill = np.bincount(lab[holes], minlength=n) < hole_area
            fill[0] = False
            if fill.any():
                m8 = _relabel(lab, fill.astype(np.uint8)) | m8
    return m8.astype(bool)


def _relabel(lab: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``table[lab]`` as uint8, label 0 (the other class) mapped to 0; by an OpenCV lookup table
    when there are at most 256 labels (numpy's gather is several times slower)."""
    if len(table) <= 256:
        t = np.zeros((1, 256), np.uint8)
        t[0, : len(table)] = table
        if table[0]:  # (label 0 = the other class: keep it as it was)
            t[0, 0] = 0
        return cv2.LUT(lab.astype(np.uint8), t)
    out = table[lab]
    out[lab == 0] = 0
    return out


def _square(r: int) -> np.ndarray:
    return np.ones((2 * r + 1, 2 * r + 1), np.uint8)


_SQUARES = (np.arange(256, dtype=np.float32) ** 2).reshape(1, 256)
_CHROMA_SUM = np.array([[0.0, 1.0, 1.0]], np.float32)
_NEUTRAL = np.array([0, 128, 128], np.uint8)  # YCrCb of black: the stacked image's padding
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_BLOCK = np.ones((2, 2), np.uint8)
_V3 = np.dtype("V3")  # a pixel's 3 bytes as one item (numpy's take of (N, 3) rows is slower)


def _chroma_d2(ycc: np.ndarray, background_ycc: np.ndarray) -> np.ndarray:
    """Squared (Cr, Cb) distance of two YCrCb images, float32 (exact integers)."""
    return cv2.transform(cv2.LUT(cv2.absdiff(ycc, background_ycc), _SQUARES), _CHROMA_SUM)


def _subsampled(images: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th pixel of each image ``(C, H, W, 3)`` -> ``(C, H/step, W/step, 3)``."""
    C, H, W = images.shape[:3]
    out = np.empty((C, H // step, W // step, 3), np.uint8)
    for c in range(C):  # (cv2.resize: a strided numpy copy is several times slower)
        cv2.resize(images[c], (W // step, H // step), dst=out[c], interpolation=cv2.INTER_NEAREST)
    return out


def coarse_distances(images: np.ndarray, halves: np.ndarray) -> np.ndarray:
    """Half-resolution chroma distances ``(C, H/2, W/2)`` float32 of all cameras' images
    ``(C, H, W, 3)``; ``halves`` the stacked :attr:`Background.half`."""
    h = to_ycc(_subsampled(np.ascontiguousarray(images), 2).reshape(-1, images.shape[2] // 2, 3))
    d = cv2.absdiff(h, halves.reshape(h.shape)).astype(np.float32)
    return np.sqrt(d[..., 1] ** 2 + d[..., 2] ** 2).reshape(halves.shape[:3])


def auto_threshold(coarse: np.ndarray, p: dict) -> float:
    """``noise_factor`` x the median chroma distance (most pixels being backdrop: its noise), of a
    half-resolution distance image ``coarse`` (every other pixel of it)."""
    q = np.asarray(coarse, np.float32)[::2, ::2]
    return float(_auto_thresholds((q * q)[None], p)[0])


def _auto_thresholds(d2: np.ndarray, p: dict) -> np.ndarray:
    """:func:`auto_threshold` of each camera from squared quarter-resolution distances ``(C, h, w)``."""
    q = d2.reshape(len(d2), -1).astype(np.int32)  # (exact integers: the same order, a faster partition)
    med = np.sqrt(np.partition(q, q.shape[1] // 2, axis=1)[:, q.shape[1] // 2].astype(np.float32))
    return np.clip(p["noise_factor"] * med, p["min_threshold"], p["max_threshold"])


def _reach(p: dict) -> int:
    """How far (half-resolution samples) the refinement's filters reach from a region's pixels."""
    return max(p["window"] // 2, (_smooth_radius(p) + 1) // 2, 1) + 1


def _rois(d2: np.ndarray, half_shape: tuple[int, int], p: dict) -> list[tuple[int, int, int, int] | None]:
    """Per camera ``(r0, r1, c0, c1)`` at half resolution: the bounding box of the quarter-resolution
    test ``d2`` (a pixel counts when one of its 8 neighbours differs too: isolated noise ignored),
    plus a margin for thin parts between the samples and the refinement's reach; None if empty."""
    C, h, w = d2.shape
    hit = np.zeros((C, h + 1, w), np.uint8)  # (a zero row after each camera's)
    hit[:, :h] = d2 > np.float32(p["min_threshold"]) ** 2
    n = cv2.boxFilter(hit.reshape(-1, w), cv2.CV_8U, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    hit = cv2.bitwise_and(hit.reshape(-1, w), (n > 1).view(np.uint8)).reshape(C, h + 1, w)[:, :h]
    rows, cols = hit.any(axis=2), hit.any(axis=1)
    m = _reach(p) + 2  # (+ the samples at every fourth pixel: thin parts between them)
    hh, hw = half_shape
    found = rows.any(axis=1).tolist()
    y0, y1 = rows.argmax(axis=1).tolist(), (h - rows[:, ::-1].argmax(axis=1)).tolist()
    x0, x1 = cols.argmax(axis=1).tolist(), (w - cols[:, ::-1].argmax(axis=1)).tolist()
    return [(max(2 * y0[c] - m, 0), min(2 * y1[c] + m, hh), max(2 * x0[c] - m, 0), min(2 * x1[c] + m, hw))
            if found[c] else None for c in range(C)]


def _tables(backgrounds: list[Background], p: dict, cache: dict | None) -> dict:
    """The backgrounds' per-pixel tables for parameters ``p``, stacked over cameras (cached in
    ``cache``): YCrCb at half and quarter resolution ``half`` (C, h, w, 3), ``quarter``; at half
    resolution the integer luma bounds ``dark``, ``bright``, ``shadow_lo``, ``shadow_hi`` (C, h, w)
    uint8 and the float rows
    ``packed_h`` (C*h*w, 8): cr, cb, ur, ub, lo * y, hi * y, y, 0; at full resolution ``ycc4``
    (C*H*W,) uint32 (:func:`_ycc4`)."""
    key = ("tables4", p["shadow_min"], p["shadow_max"], p["luma_margin"])
    if cache is not None and key in cache:
        return cache[key]
    for bg in backgrounds:
        if bg.ycc is None:  # a Background made by an older version
            bg.ycc = np.ascontiguousarray(np.dstack([bg.y, bg.cr + 128.0, bg.cb + 128.0]).astype(np.uint8))
            bg.y8 = np.ascontiguousarray(bg.ycc[..., 0])
    H, W = backgrounds[0].y.shape
    h, w = H // 2, W // 2
    bounds = [bg.luma_bounds(*key[1:]) for bg in backgrounds]
    half = lambda a: np.ascontiguousarray(a[: 2 * h: 2, : 2 * w: 2])  # noqa: E731  (as INTER_NEAREST)
    # per sample, what the shadow test reads: cr, cb, ur, ub, lo * y, hi * y, y, 0
    packed = [np.stack([half(a) for a in (bg.cr, bg.cb, bg.ur, bg.ub, b[0], b[1], bg.y, np.zeros_like(bg.y))],
                       axis=-1).reshape(-1, 8) for bg, b in zip(backgrounds, bounds)]
    halves = np.stack([bg.half for bg in backgrounds])
    t = {"half": halves,
         "quarter": np.ascontiguousarray(halves[:, : h // 2 * 2: 2, : w // 2 * 2: 2]),
         "dark": np.stack([half(b[4]) for b in bounds]), "bright": np.stack([half(b[5]) for b in bounds]),
         # integer luma bounds of a shadow: Y > lo * y iff Y > floor(lo * y), Y < hi * y iff Y < ceil(hi * y)
         "shadow_lo": np.stack([half(np.clip(np.floor(b[0]), 0, 255).astype(np.uint8)) for b in bounds]),
         "shadow_hi": np.stack([half(np.clip(np.ceil(b[1]), 0, 255).astype(np.uint8)) for b in bounds]),
         "packed_h": np.concatenate(packed), "ycc4": _ycc4(np.stack([bg.ycc for bg in backgrounds]))}
    if cache is not None:
        cache[key] = t
    return t


def _ycc4(ycc: np.ndarray) -> np.ndarray:
    """YCrCb images ``(..., 3)`` uint8 as one uint32 per pixel: bytes Y, Cr - 128 and Cb - 128 (int8), 0."""
    out = np.zeros(ycc.shape[:-1] + (4,), np.uint8)
    out[..., 0] = ycc[..., 0]
    out[..., 1:3] = ycc[..., 1:] ^ np.uint8(128)  # (two's complement of v - 128)
    return out.reshape(-1).view(np.uint32)


@dataclass
class _Stack:
    """The cameras' half-resolution regions of interest stacked into one image (module docstring)."""

    cams: list[int]  # camera of each region
    boxes: list[tuple[int, int, int, int]]  # (r0, r1, c0, c1) at half resolution in its image
    top: list[int]  # first row of each region in the stack
    gap: int  # empty rows/columns around each region
    shape: tuple[int, int]  # (rows, cols) of the stack
    row_cam: np.ndarray  # (rows,) int: the row's camera (-1 in gaps)
    row_img: np.ndarray  # (rows,) int: the row's row in its image (half resolution)
    col_off: np.ndarray  # (rows,) int: image column minus stack column
    inside: np.ndarray  # (rows, cols) uint8: 1 in the regions, 0 in the gaps


def _stack(rois: list, gap: int) -> _Stack | None:
    cams = [c for c, r in enumerate(rois) if r is not None]
    if not cams:
        return None
    boxes = [rois[c] for c in cams]
    g = gap
    width = max(b[3] - b[2] for b in boxes) + 2 * g
    top, r = [], g
    for b in boxes:
        top.append(r)
        r += b[1] - b[0] + g
    row_cam = np.full(r, -1, np.int64)
    row_img = np.zeros(r, np.int64)
    col_off = np.zeros(r, np.int64)
    inside = np.zeros((r, width), np.uint8)
    for c, b, t in zip(cams, boxes, top):
        n = b[1] - b[0]
        row_cam[t: t + n] = c
        row_img[t: t + n] = np.arange(b[0], b[1])
        col_off[t: t + n] = b[2] - g
        inside[t: t + n, g: g + b[3] - b[2]] = 1
    return _Stack(cams, boxes, top, g, (r, width), row_cam, row_img, col_off, inside)


def _paste(st: _Stack, arrays, fill) -> np.ndarray:
    """The cameras' half-resolution arrays (each ``(h, w, ...)``) cut to their regions, stacked."""
    a0 = arrays[st.cams[0]]
    out = np.empty(st.shape + a0.shape[2:], a0.dtype)
    if np.ndim(fill):  # a pixel value: fill row by row (numpy broadcasts a short vector slowly)
        out.reshape(st.shape[0], -1)[:] = np.tile(np.asarray(fill, a0.dtype), st.shape[1])
    else:
        out[...] = fill
    for c, (r0, r1, c0, c1), t in zip(st.cams, st.boxes, st.top):
        out[t: t + r1 - r0, st.gap: st.gap + c1 - c0] = arrays[c][r0:r1, c0:c1]
    return out


def _nonzero_rc(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64, raster order) of the nonzero pixels of a 2-d uint8 array."""
    pts = cv2.findNonZero(a)
    if pts is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pts = pts.reshape(-1, 2).astype(np.int64)
    return pts[:, 1], pts[:, 0]


def _shadow(px: np.ndarray, bgp: np.ndarray, p: dict) -> np.ndarray:
    """Which pixels (YCrCb rows ``px``, background rows ``bgp`` of ``packed_h``, :func:`_tables`) are
    the backdrop in shadow or under another exposure: chroma on the backdrop's line through grey,
    scaled like the luma."""
    lo, hi = p["shadow_min"], p["shadow_max"]
    px = px.astype(np.float32)
    Yc, cr, cb = px[:, 0], px[:, 1] - 128.0, px[:, 2] - 128.0
    br, bb = bgp[:, 0], bgp[:, 1]
    s_c = cr * bgp[:, 2] + cb * bgp[:, 3]
    k_ = np.clip(s_c, lo, hi)
    er, eb = cr - k_ * br, cb - k_ * bb
    return (Yc > bgp[:, 4]) & (Yc < bgp[:, 5]) & (s_c > lo - 0.1) & ((er * er + eb * eb) < p["shadow_tolerance"] ** 2)


@functools.lru_cache(maxsize=8)
def _smoothing_kernel(sigma: float) -> np.ndarray:
    """The smoothing's 1-d Gaussian (radius :func:`_smooth_radius`) over sqrt(255): the coverage
    image holds 0..255, the smoothed one 0..1."""
    r = _smooth_radius({"smooth": sigma})
    k = cv2.getGaussianKernel(2 * r + 1, sigma, cv2.CV_32F) / np.float32(np.sqrt(255.0))
    k.setflags(write=False)
    return k


def _smooth_radius(p: dict) -> int:
    """Radius of the smoothing kernel (1.5 sigma: the weights beyond are below 1/50 of the centre's)."""
    return max(int(np.ceil(1.5 * p["smooth"])), 1)


def _masks(images: np.ndarray, backgrounds: list[Background], p: dict, cache: dict | None = None) -> np.ndarray:
    """Silhouettes ``(C, H, W)`` bool of one frame's images ``(C, H, W, 3)``: the test at half
    resolution on the stacked regions of interest, the outline re-decided at full resolution."""
    C, H, W = images.shape[:3]
    out = np.zeros((C, H, W), bool)
    tab = _tables(backgrounds, p, cache)
    if H % 4 == 0:  # every fourth row of the cameras' rows stacked is every fourth of each camera's
        q = to_ycc(cv2.resize(images.reshape(C * H, W, 3), (W // 4, C * H // 4), interpolation=cv2.INTER_NEAREST))
    else:
        q = to_ycc(_subsampled(images, 4).reshape(-1, W // 4, 3))
    dq = _chroma_d2(q, tab["quarter"].reshape(q.shape)).reshape(tab["quarter"].shape[:3])
    st = _stack(_rois(dq, (H // 2, W // 2), p), _reach(p))
    if st is None:
        return out
    if p["threshold"] is None:
        t = _auto_thresholds(dq, p)
    else:
        t = np.full(C, float(p["threshold"]))
    # squared chroma distance (exact integers) above t^2 (float32 t * t; gap rows: never)
    t2 = np.append(np.floor(np.float32(t) * np.float32(t)), np.inf).astype(np.float32)
    half = np.zeros(st.shape + (3,), np.uint8)
    for c, (r0, r1, c0, c1), t0 in zip(st.cams, st.boxes, st.top):
        cv2.resize(images[c, 2 * r0: 2 * r1, 2 * c0: 2 * c1], (c1 - c0, r1 - r0),
                   dst=half[t0: t0 + r1 - r0, st.gap: st.gap + c1 - c0], interpolation=cv2.INTER_NEAREST)
    ycc = to_ycc(half)
    bgc = _paste(st, tab["half"], _NEUTRAL)
    d2 = _chroma_d2(ycc, bgc)
    differs = d2 > t2[st.row_cam][:, None]
    # luma: far brighter or darker than any lit or shadowed backdrop (integer thresholds)
    Y8 = cv2.extractChannel(ycc, 0)
    luma = (Y8 > _paste(st, tab["bright"], 255)) | (Y8 < _paste(st, tab["dark"], 0))
    m = differs | luma
    # the shadow test where it can pass: chroma differs, luma within the shadow / exposure range
    maybe = differs > luma
    maybe &= (Y8 > _paste(st, tab["shadow_lo"], 255)) & (Y8 < _paste(st, tab["shadow_hi"], 0))
    rr, cc = _nonzero_rc(maybe.view(np.uint8))
    hh, hw = H // 2, W // 2
    gap = None
    if len(rr):
        g = (st.row_cam[rr] * hh + st.row_img[rr]) * hw + cc + st.col_off[rr]
        hidx = rr * st.shape[1] + cc
        px = np.take(ycc.reshape(-1).view(_V3), hidx).view(np.uint8).reshape(-1, 3)
        bgp = np.take(tab["packed_h"], g, axis=0)
        sh = _shadow(px, bgp, p)
        m.reshape(-1)[hidx[sh]] = False
        if p["refine"] and p["gap_chroma"] > 0:
            # not shadows but with the backdrop's luma and a weak chroma difference: maybe a narrow
            # gap (between the legs), which 4:2:0 gives the chroma of both sides; these and their
            # neighbours are re-decided with the outline
            k = ~sh & (px[:, 0] > (1.0 - p["gap_luma"]) * bgp[:, 6])
            k &= np.take(d2.reshape(-1), hidx) < np.float32(p["gap_chroma"] ** 2) * t2[st.row_cam[rr]]
            if k.any():
                gap = np.zeros(st.shape, np.uint8)
                gap.reshape(-1)[hidx[k]] = 1
    m8 = clean_mask(m.view(np.uint8), -(-p["min_area"] // 4), -(-p["hole_area"] // 4)).view(np.uint8)
    full = cv2.resize(m8, (2 * m8.shape[1], 2 * m8.shape[0]), interpolation=cv2.INTER_NEAREST)
    if p["refine"]:
        if p["gap_chroma"] > 0:  # (and the holes the clean-up filled)
            filled = cv2.subtract(m8, m.view(np.uint8))
            gap = cv2.bitwise_and(cv2.dilate(filled if gap is None else filled | gap, _square(1)), m8)
        _refine(full, m8, ycc, Y8, cv2.extractChannel(bgc, 0), images, st, tab, p, gap)
    o8 = out.view(np.uint8)  # (0/1 into the bool array's bytes: a plain copy)
    for c, (r0, r1, c0, c1), t0 in zip(st.cams, st.boxes, st.top):
        o8[c, 2 * r0: 2 * r1, 2 * c0: 2 * c1] = full[2 * t0: 2 * (t0 + r1 - r0), 2 * st.gap: 2 * (st.gap + c1 - c0)]
    # odd sizes: the half-resolution test covers rows and columns 0 .. 2 * (n // 2) - 1; the last
    # one takes its neighbour's answer (a body at the image's edge is not carved away there)
    if H % 2:
        out[:, H - 1] = out[:, H - 2]
    if W % 2:
        out[:, :, W - 1] = out[:, :, W - 2]
    return out


def _between(m8: np.ndarray, inside: np.ndarray, extra: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """The outline's samples of the half-resolution mask ``m8``: rows and columns (int64) of first
    the ``nb`` samples with a 4-neighbour that differs (or nonzero in ``extra``, uint8), whose 2x2
    blocks of full-resolution pixels are re-decided, then the other samples whose 2x2 block of
    samples (the sample, its right, lower and lower-right neighbours) disagrees, whose pixel between
    them (lower right) is; only samples nonzero in ``inside`` (uint8); each part in raster order."""
    ds = cv2.morphologyEx(m8, cv2.MORPH_GRADIENT, _CROSS)  # (the border: neutral)
    if extra is not None:
        cv2.bitwise_or(ds, extra, dst=ds)
    cv2.bitwise_and(ds, inside, dst=ds)
    # a sample without a 4-neighbour that differs, in a block that disagrees: its lower-right
    # neighbour differs (the last row and column: never, they are outside the regions)
    dd = np.zeros_like(m8)
    cv2.bitwise_xor(m8[:-1, :-1], m8[1:, 1:], dst=dd[:-1, :-1])
    cv2.bitwise_and(dd, inside, dst=dd)
    pts = [cv2.findNonZero(a) for a in (ds, cv2.subtract(dd, ds))]
    nb = 0 if pts[0] is None else len(pts[0])
    pts = [x.reshape(-1, 2) for x in pts if x is not None]
    if not pts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    pts = np.concatenate(pts).T.astype(np.int64, order="C")
    return pts[1], pts[0], nb


def _partner_luma(c0: np.ndarray, c1: np.ndarray, c2: np.ndarray, yp: np.ndarray, ybe: np.ndarray,
                  a_c: np.ndarray) -> np.ndarray:
    """Of three candidate foreground lumas per pixel, the one whose mix with the backdrop (luma
    ``ybe``) explains the pixel's luma ``yp`` with the coverage closest to the chroma's ``a_c``
    (coverages clipped to [-0.5, 1.5]: a candidate on the wrong side of the backdrop loses; ties
    go to the first). Selections by arithmetic: ``np.where`` on unpredictable masks is slow."""
    dp, ac = yp - ybe, np.clip(a_c, -0.5, 1.5)
    off = np.float32(1e-3) - ybe  # (a candidate equal to the backdrop: a large coverage, not a division by 0)
    e = []
    for c in (c0, c1, c2):  # |clip(dp / (c + off), -0.5, 1.5) - ac|, in place
        t = c + off
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(dp, t, out=t)
        np.clip(t, -0.5, 1.5, out=t)
        t -= ac
        e.append(np.abs(t, out=t))
    e0, e1, e2 = e
    d = c1 - c0
    d *= e1 < e0
    best = d.__iadd__(c0)  # c0 + (e1 < e0) * (c1 - c0)
    d = c2 - best
    d *= e2 < np.minimum(e0, e1, out=e0)
    return d.__iadd__(best)


def _refine(full: np.ndarray, m8: np.ndarray, ycc: np.ndarray, Y8: np.ndarray, bgY: np.ndarray,
            images: np.ndarray, st: _Stack, tab: dict, p: dict, extra: np.ndarray | None = None) -> None:
    """Re-decide, in ``full`` (the 0/1 full-resolution stack), the pixels near the outline of the
    half-resolution mask ``m8`` (:func:`_between`) from their estimated coverage (module
    docstring): the foreground from the inner samples of ``m8`` in a ``window`` of samples and the
    full-resolution luma around the pixel, the backdrop's shadow / exposure factor from the samples
    beyond the outline's neighbours.

    The window sums are gathered once per sample (a block's four pixels share them); the pixels are
    read and written by pairs (a block's upper and lower two, :func:`_get`; the result does not
    depend on the order)."""
    rs, cs, nb = _between(m8, st.inside, extra)  # (not the gaps: a region may touch its image's edge)
    if not len(rs):
        return
    w = p["window"]
    hw, Wf = m8.shape[1], full.shape[1]
    H, W = images.shape[1:3]
    sbg = cv2.bitwise_and(1 - cv2.dilate(m8, _square(1)), st.inside)
    # the foreground samples weighted 1, those whose 8 neighbours are foreground too (unmixed) 10
    wt = cv2.scaleAdd(cv2.erode(m8, _square(1), borderType=cv2.BORDER_CONSTANT, borderValue=0), 9.0, m8)
    # window sums (exact integers: w^2 * 2550 < 2^16 for w <= 5) at the samples: the weighted
    # foreground samples' Y, Cr, Cb sums, their weight, the backdrop samples' sums of luma and of
    # background luma
    depth = cv2.CV_16U if w <= 5 else cv2.CV_32F
    box = lambda a: cv2.boxFilter(a, depth, (w, w), normalize=False, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    hidx = rs * hw + cs
    fg = box(cv2.multiply(ycc, cv2.merge([wt, wt, wt]), dtype=cv2.CV_16U)).reshape(-1, 3)
    back = box(cv2.merge([wt, cv2.multiply(Y8, sbg), cv2.multiply(bgY, sbg)])).reshape(-1, 3)
    F = np.concatenate([np.take(fg, hidx, axis=0), np.take(back, hidx, axis=0)], axis=1)
    F = np.ascontiguousarray(F.astype(np.float32).T)
    # per sample: the weight's presence, the foreground's mean and the backdrop's shadow / exposure factor
    ok = F[3] > 0.5
    inv = 1.0 / np.maximum(F[3], 1.0)
    s = np.clip((F[4] + 0.5) / (F[5] + 0.5), 0.3, 1.3)  # (1 without backdrop samples)
    crf, cbf, mean = F[1] * inv - 128.0, F[2] * inv - 128.0, F[0] * inv

    def per_pixel(x: np.ndarray) -> np.ndarray:  # the samples' values at their pixels (order: _put)
        xb = np.repeat(x[:nb], 2)
        return np.concatenate([xb, xb, x[nb:]])

    # the pixels: in the images, in the full-resolution stack (pairs: first pixel // 2)
    row0 = (st.row_cam * H + 2 * st.row_img) * W + 2 * st.col_off  # (a stack row's first pixel in the images)
    gs = np.take(row0, rs) + 2 * cs
    fs = 2 * rs * Wf + 2 * cs
    fb = fs[:nb] // 2
    fidx = (fb, fb + Wf // 2, fs[nb:] + (Wf + 1))
    gb, gd = gs[:nb], gs[nb:] + (W + 1)
    if W % 2 == 0:
        gidx = (gb // 2, (gb + W) // 2, gd)
        rgb, bg4 = _get(images.reshape(-1).view(_V3), gidx), _get(tab["ycc4"], gidx)
    else:  # (a pixel pair is not one item of the images)
        pair = lambda g0: np.stack([g0, g0 + 1], axis=1).reshape(-1)  # noqa: E731
        g = np.concatenate([pair(gb), pair(gb + W), gd])
        rgb, bg4 = np.take(images.reshape(-1).view(_V3), g), np.take(tab["ycc4"], g)
    px = cv2.split(to_ycc(rgb.view(np.uint8).reshape(1, -1, 3)))
    bgp = cv2.split(bg4.view(np.uint8).reshape(1, -1, 4))
    yp, crp, cbp = (a.reshape(-1).astype(np.float32) for a in px)
    crp -= 128.0
    cbp -= 128.0
    s, crf, cbf, mean = (per_pixel(a) for a in (s, crf, cbf, mean))
    bgy, bgr, bgb = (a.reshape(-1).view(t).astype(np.float32) for a, t in zip(bgp[:3], (np.uint8, np.int8, np.int8)))
    ybe, bre, bbe = s * bgy, s * bgr, s * bgb
    ecr, ecb = crf - bre, cbf - bbe
    n2 = np.maximum(ecr * ecr + ecb * ecb, 1e-3)
    a_c = ((crp - bre) * ecr + (cbp - bbe) * ecb) / n2
    # the luma partner: the window's mean, or the darkest or brightest of the pixels around (3x3, of
    # those re-decided here: the outline's two sides) (stripes, checks, hair: the window's mean is
    # not the colour the outline mixes with); both by one dilation: the luma in one byte, 255 - luma
    # in the other, 0 elsewhere
    y16 = px[0].reshape(-1).astype(np.uint16)
    band = np.zeros(full.shape + (2,), np.uint8)
    _put(band.reshape(-1).view(np.uint16), fidx, y16 | ((255 - y16) << 8))  # (little-endian: the luma first)
    hl = _get(cv2.dilate(band, _square(1)).reshape(-1).view(np.uint16), fidx)
    hi = (hl & 255).astype(np.float32)
    lo = (255 - (hl >> 8)).astype(np.float32)
    dy = _partner_luma(mean, lo, hi, yp, ybe, a_c) + (np.float32(1e-3) - ybe)
    a_y = (yp - ybe) / dy
    # each estimate weighted by its inverse variance: noise over contrast, plus the luma partner's
    # error and the chroma's blur (4:2:0: the chroma of an outline pixel is its neighbours' too)
    w_y = 1.0 / (p["luma_noise"] ** 2 / (dy * dy) + p["luma_bias"] ** 2)
    w_c = 1.0 / (p["chroma_noise"] ** 2 / n2 + p["chroma_blur"] ** 2)
    alpha = (w_y * a_y + w_c * a_c) / (w_y + w_c)
    if p["shadow_step"] > 0:
        # the floor's shadow (contact shadows under the feet, darker than the backdrop nearby): a
        # pixel whose chroma is the backdrop's scaled by its own shade factor, that factor within the
        # shadow range, no pixel around lighter by more than shadow_step and not darker than the
        # backdrop nearby by more than shadow_depth. A mixed outline pixel of a dark object fails the
        # first (4:2:0: the chroma is its neighbours' too), or has a lighter backdrop pixel next to it
        inv_bg = 1.0 / np.maximum(bgy, 1.0)
        shade = yp * inv_bg  # (the lightest pixel around: its luma over this pixel's background luma)
        sh = (shade > p["shadow_min"]) & (shade < p["shadow_max"]) & (shade >= s - np.float32(p["shadow_depth"]))
        sh &= shade >= hi * inv_bg - np.float32(p["shadow_step"])
        er, eb = crp - shade * bgr, cbp - shade * bgb
        er *= er
        eb *= eb
        er += eb
        sh &= er < np.float32(p["shadow_tolerance"] ** 2)
        sh &= a_c < 0.5  # (not where the chroma says mostly foreground: a dark object's outline in a deep shadow)
        alpha[sh] = 0.0
    if not ok.all():  # (without foreground samples in the window: left as they are)
        alpha = alpha[per_pixel(ok)]
        fidx = (fidx[0][ok[:nb]], fidx[1][ok[:nb]], fidx[2][ok[nb:]])
    f8 = full.reshape(-1)
    if p["smooth"] > 0:  # the coverage image (0..255) smoothed by a Gaussian (the gaps wider than its reach)
        a = full * np.uint8(255)
        _put(a.reshape(-1), fidx, np.clip(alpha * 255.0 + 0.5, 0, 255).astype(np.uint8))
        k = _smoothing_kernel(p["smooth"])
        alpha = _get(cv2.sepFilter2D(a, cv2.CV_32F, k, k, borderType=cv2.BORDER_CONSTANT).reshape(-1), fidx)
    _put(f8, fidx, (alpha > p["coverage"]).view(np.uint8))


_PAIRS = {1: np.uint16, 2: np.uint32, 4: np.uint64, 3: np.dtype("V6")}


def _pairs(flat: np.ndarray) -> np.ndarray:
    """A flat per-pixel array seen as pixel pairs (items of twice the size)."""
    return flat.view(_PAIRS[flat.dtype.itemsize])


def _get(flat: np.ndarray, idx: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """The items of a flat per-pixel array at the outline's pixels ``idx``: the pairs (the upper and
    the lower pixels of the blocks, each pair as the index of its first pixel // 2) and the single
    pixels; in the order: upper pairs, lower pairs (each pair's two pixels in a row), singles."""
    pairs = _pairs(flat)
    return np.concatenate([np.take(pairs, idx[0]).view(flat.dtype), np.take(pairs, idx[1]).view(flat.dtype),
                           np.take(flat, idx[2])])


def _put(flat: np.ndarray, idx: tuple[np.ndarray, np.ndarray, np.ndarray], values: np.ndarray) -> None:
    """Write ``values`` (of the flat array's type, in :func:`_get`'s order) at the pixels ``idx``."""
    pairs, n = _pairs(flat), 2 * len(idx[0])
    pairs[idx[0]] = values[:n].view(pairs.dtype)
    pairs[idx[1]] = values[n: 2 * n].view(pairs.dtype)
    flat[idx[2]] = values[2 * n:]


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
    images = np.ascontiguousarray(image)[None]
    return _masks(images, [background], {**DEFAULTS, **params}, background._bounds)[0]


def silhouettes(images: np.ndarray, static: SilhouetteStatic) -> np.ndarray:
    """Silhouettes ``(C, H, W)`` bool of one frame's images ``(C, H, W, 3)``."""
    if not hasattr(static, "tables"):  # a SilhouetteStatic made by an older version
        static.tables = {}
    return _masks(np.ascontiguousarray(images), static.backgrounds, {**DEFAULTS, **static.params}, static.tables)


def check_params(params: dict[str, Any]) -> dict[str, Any]:
    """Validated parameters (defaults filled in); one-line :class:`GraphError` otherwise."""
    bad = set(params) - set(DEFAULTS)
    if bad:
        raise GraphError(f"silhouette.chroma: unknown parameter(s) {sorted(bad)}; known: {sorted(DEFAULTS)}")
    p = {**DEFAULTS, **params}
    for k in ("noise_factor", "min_threshold", "max_threshold", "shadow_min", "shadow_max", "shadow_tolerance",
              "luma_margin", "luma_noise", "luma_bias", "chroma_noise", "chroma_blur", "smooth", "coverage",
              "gap_chroma", "gap_luma", "shadow_step", "shadow_depth"):
        v = p[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1000:
            raise GraphError(f"silhouette.chroma: {k} must be a non-negative number, got {v!r}")
        p[k] = float(v)
    t = p["threshold"]
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t < 255):
        raise GraphError(f"silhouette.chroma: threshold must be a number in (0, 255) or absent (automatic), got {t!r}")
    for k in ("min_area", "hole_area", "window"):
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
    for noise, floor in (("luma_noise", "luma_bias"), ("chroma_noise", "chroma_blur")):
        if p[noise] == 0 and p[floor] == 0:
            raise GraphError(f"silhouette.chroma: {noise} and {floor} cannot both be 0 (an estimate without error)")
    if not p["gap_luma"] < 1:
        raise GraphError(f"silhouette.chroma: gap_luma must be below 1, got {p['gap_luma']}")
    return p


class ChromaSilhouette(FrameStage):
    """``silhouette.chroma``: foreground masks by background subtraction on Cr, Cb.

    Parameters are those of :data:`DEFAULTS` (``threshold`` absent = automatic).
    """

    name = "silhouette.chroma"
    inputs = ("frames/image",)
    version = "4"  # 4: the floor's shadows on the outline left out (outputs differ from 3)

    def __init__(self, **params: Any) -> None:
        super().__init__(**check_params(params))

    def outputs(self, ctx: Context) -> dict[str, Var]:
        return {"silhouettes/mask": Var(("camera", "row", "col"), "bool",
                                        attrs={"long_name": "foreground silhouette", "units": "1"})}

    def setup(self, ctx: Context) -> SilhouetteStatic:
        p = self.params
        bgs = [Background.from_rgb(b) for b in ctx.background]
        static = SilhouetteStatic(bgs, dict(p))
        _tables(bgs, {**DEFAULTS, **p}, static.tables)  # the per-pixel tables, computed once
        return static

    def compute(self, static: SilhouetteStatic, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"silhouettes/mask": silhouettes(np.asarray(inputs["frames/image"]), static)}
