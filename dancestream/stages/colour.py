"""Colour of the surface voxels: per camera the voxels it really sees, closest-to-mean candidate.

Surface voxels are occupied voxels with an empty 6-neighbour (outside the grid counts as empty).
A camera *sees* a surface voxel when the voxel's depth is within ``depth_tolerance`` of the
nearest surface voxel at the pixel of its centre, in a z-buffer where every voxel covers the
2x2 pixels around its projection (so voxels behind cannot slip through pixels no front voxel
centre hits). The seen pixels' colours are the candidates, except pixels on the silhouette
border (within ``border`` pixels of the outline: mixed with the backdrop) and pixels whose
chroma is within ``background_distance`` of the background's, scaled for shadow or exposure
(the backdrop seen through a loose hull, or the shadowed floor inside a silhouette). Colours are
balanced between the cameras (exposure gains that make the cameras agree on the voxels they share,
:mod:`colour_balance`, measured once per take on frames spread over it; each frame's colours
follow each camera's exposure against its own background) and the
candidate closest to the candidates' mean is kept (the published rule). A voxel no camera
sees within the tolerance takes the least-occluded camera's candidate (within
``fallback_tolerance``); one with no usable candidate at all takes the colour of the nearest
coloured surface voxel (``fill``). The output grids are allocated lazily (only the pages written
cost anything) and rows are gathered with ``np.take`` (faster than fancy indexing of rows).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Iterable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from dancestream.engine.stage import Context, FrameStage, Var
from dancestream.errors import GraphError
from dancestream.stages.colour_balance import frame_exposure, view_gains
from dancestream.stages.hull import zeros_lazy
from dancestream.stages.projection import _rotation, project_camera_coords

#: BT.601 full-range YCrCb (what cv2.COLOR_RGB2YCrCb computes), rows Y, Cr, Cb
_YCRCB = np.array([[0.299, 0.587, 0.114], [0.5, -0.418688, -0.081312], [-0.168736, -0.331264, 0.5]], np.float32)


@dataclass
class ColourStatic:
    """Per-take constants of the colour stage."""

    cameras: list  # Camera objects (intrinsics, distortion)
    cam_matrix: np.ndarray  # (3C, 3) float32: voxel index -> camera coordinates, linear part (R * voxel)
    cam_offset: np.ndarray  # (3C, 1) float32: camera coordinates of voxel index (0, 0, 0)
    background_crcb: np.ndarray  # (C, 2, H*W) float32
    background_luma: np.ndarray  # (C, H*W) float32
    depth_tolerance: float
    fallback_tolerance: float
    border: int
    background_distance: float
    balance: bool
    fill: bool = True
    backdrop: list | None = None  # per camera :func:`backdrop_rows` (made on first use)
    gains: np.ndarray | None = None  # (C,) the take's exposure gains (:func:`take_gains`); None: per frame
    sample_frames: tuple = ()  # the frames the stage's calibration reads


def surface(occupancy: np.ndarray) -> np.ndarray:
    """Occupied voxels with at least one empty 6-neighbour (outside the grid is empty)."""
    occ = np.asarray(occupancy, dtype=bool)
    out = np.zeros(occ.shape, dtype=bool)  # (calloc: zeros_like writes every byte)
    box = _bbox(occ)
    if box is None:
        return out
    sl = tuple(slice(a, b) for a, b in box)
    out[sl] = _surface_box(occ[sl])
    return out


def _any_rows(a: np.ndarray) -> np.ndarray:
    """``a.any(axis=1)`` of a 2-d bool array, eight bytes at a time when the rows allow it."""
    if a.shape[1] % 8 == 0 and a.flags.c_contiguous:
        return a.view(np.uint64).any(axis=1)  # (no temporary)
    return a.any(axis=1)


def _bbox(occ: np.ndarray) -> list[tuple[int, int]] | None:
    """Index bounds ``[(lo, hi)] * 3`` of the occupied voxels, None if there are none."""
    xs = np.flatnonzero(_any_rows(occ.reshape(len(occ), -1)))
    if len(xs) == 0:
        return None
    plane = np.bitwise_or.reduce(occ[xs[0]: xs[-1] + 1], axis=0)  # (Y, Z)
    ys = np.flatnonzero(_any_rows(plane))
    zs = np.flatnonzero(plane.any(axis=0))
    return [(int(xs[0]), int(xs[-1]) + 1), (int(ys[0]), int(ys[-1]) + 1), (int(zs[0]), int(zs[-1]) + 1)]


def _surface_box(occ: np.ndarray, padded: np.ndarray | None = None) -> np.ndarray:
    p = np.pad(occ, 1) if padded is None else padded
    inner = p[:-2, 1:-1, 1:-1] & p[2:, 1:-1, 1:-1]
    inner &= p[1:-1, :-2, 1:-1]
    inner &= p[1:-1, 2:, 1:-1]
    inner &= p[1:-1, 1:-1, :-2]
    inner &= p[1:-1, 1:-1, 2:]
    return occ & ~inner


def _crcb(rgb: np.ndarray) -> np.ndarray:
    """``(..., 2)`` Cr, Cb (offset removed) of float RGB ``(..., 3)``."""
    return rgb @ _YCRCB[1:].T


def backdrop_like(rgb: np.ndarray, background_crcb: np.ndarray, distance: float,
                  scale: tuple[float, float] = (0.3, 1.15)) -> np.ndarray:
    """Colours ``(n, 3)`` whose (Cr, Cb) lie within ``distance`` of the backdrop's chroma
    (``(2, n)``) scaled by a factor in ``scale`` (the backdrop lit, in shadow or under another
    exposure)."""
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    cr = 0.5 * r - 0.418688 * g - 0.081312 * b
    cb = -0.168736 * r - 0.331264 * g + 0.5 * b
    br, bb = background_crcb[0], background_crcb[1]
    n2 = np.maximum(br * br + bb * bb, 1.0)
    k = np.clip((cr * br + cb * bb) / n2, *scale)
    er, eb = cr - k * br, cb - k * bb
    return er * er + eb * eb < distance * distance


def backdrop_rows(background_crcb: np.ndarray) -> np.ndarray:
    """Per pixel ``(n, 4)`` float32 rows Cr, Cb, max(Cr^2 + Cb^2, 1), 0 of the backdrop's chroma
    ``(2, n)`` (what :func:`backdrop_like` reads, gathered in one ``np.take``)."""
    br, bb = background_crcb[0], background_crcb[1]
    return np.ascontiguousarray(np.stack([br, bb, np.maximum(br * br + bb * bb, 1.0), np.zeros_like(br)], axis=1))


def _backdrop_like_rows(rgb: np.ndarray, rows: np.ndarray, distance: float,
                        scale: tuple[float, float] = (0.3, 1.15)) -> np.ndarray:
    """:func:`backdrop_like` with the backdrop given as :func:`backdrop_rows` (same values)."""
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    cr = 0.5 * r - 0.418688 * g - 0.081312 * b
    cb = -0.168736 * r - 0.331264 * g + 0.5 * b
    br, bb = rows[:, 0], rows[:, 1]
    k = np.clip((cr * br + cb * bb) / rows[:, 2], *scale)
    er, eb = cr - k * br, cb - k * bb
    return er * er + eb * eb < distance * distance


def make_static(cameras: list, grid, background: np.ndarray, depth_tolerance: float = 0.02,
                fallback_tolerance: float = 0.1, border: int = 1, background_distance: float = 12.0,
                balance: bool = True, fill: bool = True) -> ColourStatic:
    """Precompute the colour stage's per-take tables."""
    C = len(cameras)
    bg = background.reshape(C, -1, 3).astype(np.float32)
    # R as rebuilt from the Rodrigues vector (as OpenCV); x_cam = R (lo + (ijk + 0.5) voxel) + T
    R = np.stack([_rotation(c) for c in cameras])
    centre0 = np.asarray(grid.lo, np.float64) + 0.5 * float(grid.voxel)
    offset = R @ centre0 + np.stack([np.asarray(c.T, np.float64).reshape(3) for c in cameras])
    static = ColourStatic(list(cameras), (R * float(grid.voxel)).reshape(3 * C, 3).astype(np.float32),
                        offset.reshape(3 * C, 1).astype(np.float32), np.ascontiguousarray(_crcb(bg).transpose(0, 2, 1)),
                        bg @ _YCRCB[0], float(depth_tolerance),
                        max(float(fallback_tolerance), float(depth_tolerance)), int(border), float(background_distance),
                        bool(balance), bool(fill))
    static.backdrop = [backdrop_rows(b) for b in static.background_crcb]
    return static


_SPLAT = np.ones((2, 2), np.uint8)


def depth_slack(u: np.ndarray, v: np.ndarray, depth: np.ndarray, height: int,
                width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far behind the nearest surface each projected voxel is, from a splatted z-buffer.

    Each voxel writes its depth to the 2x2 pixels around its projection (so a surface leaves no
    holes for voxels behind it to show through); a voxel's slack is its depth minus the nearest
    depth at the pixel of its centre (0 for the front voxel). The z-buffer covers only the box of
    the projected voxels.

    Returns
    -------
    idx : (n,) int
        Voxels whose centre projects inside the image.
    pixels : (n,) int
        Flat pixel index of their centres.
    slack : (n,) float32
        Metres behind the nearest voxel at that pixel.
    """
    with np.errstate(invalid="ignore"):
        fu, fv = np.floor(u), np.floor(v)
        ok = (fu >= -1) & (fu < width) & (fv >= -1) & (fv < height)
    if ok.all():  # the usual case (hull voxels project inside every image): no gathers
        idx = np.arange(len(ok))
        d, uu, vv = depth, u, v
    else:
        idx = np.flatnonzero(ok)
        fu, fv, d, uu, vv = fu[idx], fv[idx], depth[idx], u[idx], v[idx]
    c0, r0 = fu.astype(np.int32), fv.astype(np.int32)
    if len(d) == 0:
        return idx, np.zeros(0, np.int32), np.zeros(0, np.float32)
    # the z-buffer over the box of the projected voxels only (one pixel of margin: the splat and
    # the nearest pixel reach one pixel down and right of a voxel's floor position)
    ra, ca = int(r0.min()), int(c0.min())
    h2, w2 = int(r0.max()) - ra + 3, int(c0.max()) - ca + 3
    zbuf = np.full(h2 * w2, np.inf, dtype=np.float32)
    base = r0 - (ra - 1)
    base *= w2
    base += c0
    base -= ca - 1
    np.minimum.at(zbuf, base, d)
    # the 2x2 splat: pixel (r, c) takes the nearest voxel whose floor position is (r-1..r, c-1..c)
    zbuf = cv2.erode(zbuf.reshape(h2, w2), _SPLAT, anchor=(1, 1), borderType=cv2.BORDER_CONSTANT,
                     borderValue=np.inf).reshape(-1)
    # nearest pixel (the fractional part u - floor(u) is exact in the inputs' precision)
    col = c0 + (uu - fu >= 0.5)
    row = r0 + (vv - fv >= 0.5)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    if not inside.all():
        idx, row, col, d = idx[inside], row[inside], col[inside], d[inside]
    at = row - (ra - 1)
    at *= w2
    at += col
    at -= ca - 1
    slack = d - np.take(zbuf, at)
    return idx, row * width + col, slack


@dataclass
class Candidates:
    """One frame's surface voxels and the colours the cameras give them."""

    ijk: np.ndarray  # (3, N) float32 voxel indices of the surface voxels
    flat: np.ndarray  # (N,) their flat indices in the grid
    vox: np.ndarray  # (P,) surface voxel of each candidate (camera-major)
    cols: np.ndarray  # (P, 3) float32 RGB
    cams: np.ndarray  # (P,) camera
    use: np.ndarray  # indices of the candidates used (seen within the tolerance, or the least occluded)

    @property
    def n(self) -> int:
        return int(self.ijk.shape[1])


def candidates(images: np.ndarray, masks: np.ndarray, occ: np.ndarray, box: list[tuple[int, int]],
               static: ColourStatic) -> Candidates:
    """The surface voxels of ``occ`` within ``box`` (its occupied bounds) and their candidates."""
    X, Y, Z = occ.shape
    sl = tuple(slice(a, b) for a, b in box)
    padded = np.pad(occ[sl], 1)
    sb = _surface_box(occ[sl], padded)
    i, j, k = np.unravel_index(np.flatnonzero(sb), sb.shape)
    N, C = len(i), len(static.cameras)
    ijk = np.empty((3, N), np.float32)  # voxel indices, one row per axis
    for a, (ix, (start, _)) in enumerate(zip((i, j, k), box)):
        ijk[a] = ix
        ijk[a] += start
    flat = ((i + box[0][0]) * Y + (j + box[1][0])) * Z + (k + box[2][0])
    H, W = images.shape[1:3]
    # camera coordinates of the voxel centres, all cameras in one product (3C, 3) @ (3, N) (rows
    # per camera and axis: the layout the loop reads)
    cam_xyz = np.matmul(static.cam_matrix, ijk)
    cam_xyz += static.cam_offset
    cam_xyz = cam_xyz.reshape(C, 3, N)
    bkernel = np.ones((2 * static.border + 1,) * 2, np.uint8)
    # candidates as (voxel, camera) pairs; per-camera tables are (C, N) so reductions over the
    # cameras run along contiguous rows
    pair_vox, pair_col = [], []
    if static.background_distance > 0 and getattr(static, "backdrop", None) is None:
        static.backdrop = [backdrop_rows(b) for b in static.background_crcb]
    backdrop = static.backdrop
    slack = np.full((C, N), np.inf, dtype=np.float32)
    for c, cam in enumerate(static.cameras):
        xc, yc, zc = cam_xyz[c]
        u, v = project_camera_coords(cam, xc, yc, zc)
        seen, p, sl_ = depth_slack(u, v, zc, H, W)
        m8 = masks[c].view(np.uint8) if masks.dtype == bool else masks[c].astype(np.uint8)
        if static.border > 0:
            m8 = cv2.erode(m8, bkernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        ok = np.flatnonzero((np.take(m8.reshape(-1), p) > 0) & (sl_ <= static.fallback_tolerance))
        seen, p, sl_ = np.take(seen, ok), np.take(p, ok), np.take(sl_, ok)
        col = np.take(images[c].reshape(-1, 3), p, axis=0).astype(np.float32)  # (take: faster than [p] for rows)
        if static.background_distance > 0:
            rows = np.take(backdrop[c], p, axis=0)
            fg = np.flatnonzero(~_backdrop_like_rows(col, rows, static.background_distance))
            seen, col, sl_ = np.take(seen, fg), np.take(col, fg, axis=0), np.take(sl_, fg)
        pair_vox.append(seen)
        pair_col.append(col)
        slack[c, seen] = sl_
    valid = slack <= static.depth_tolerance
    # voxels no camera sees within the tolerance: the least occluded camera's candidate
    lone = np.flatnonzero(~valid.any(axis=0))
    if len(lone):
        pick = np.argmin(slack[:, lone], axis=0)
        valid[pick, lone] = np.isfinite(slack[pick, lone])
    vox = np.concatenate(pair_vox)
    cols = np.concatenate(pair_col).reshape(-1, 3)
    cams_of = np.repeat(np.arange(C), [len(x) for x in pair_vox])
    use = np.flatnonzero(valid[cams_of, vox])
    return Candidates(ijk, flat, vox, cols, cams_of, use)


def _gain_samples(cand: Candidates, sel: np.ndarray, exposure: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxels, colours and cameras of the candidates ``sel`` for :func:`view_gains`, each colour
    divided by its camera's ``exposure`` (:func:`frame_exposure`)."""
    c = np.take(cand.cams, sel)
    return np.take(cand.vox, sel), np.take(cand.cols, sel, axis=0) / np.take(exposure, c)[:, None], c


def take_gains(frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], static: ColourStatic) -> np.ndarray:
    """The cameras' exposure gains ``(C,)`` from the voxels they share over several frames.

    Each frame's candidates are first divided by their camera's :func:`frame_exposure` (its
    exposure against its own background, which follows the lighting and any exposure change
    over time); :func:`view_gains` then pools the frames' shared voxels, so a camera's gain is
    measured on many more voxels than one frame holds and does not jitter from frame to frame.

    Parameters
    ----------
    frames : iterable of (images, masks, occupancy)
        ``(C, H, W, 3)`` uint8, ``(C, H, W)`` bool, ``(X, Y, Z)`` bool.
    static : ColourStatic

    Returns
    -------
    (C,) float32
        Gains with geometric mean 1; a frame's colours are balanced by ``gains / frame_exposure``.
    """
    C = len(static.cameras)
    vox, cols, cams, n = [], [], [], 0
    for images, masks, occ in frames:
        occ = np.asarray(occ, dtype=bool)
        box = _bbox(occ)
        if box is None:
            continue
        cand = candidates(images, masks, occ, box, static)
        v, x, c = _gain_samples(cand, cand.use, frame_exposure(images, masks, static.background_luma))
        vox.append(v + n)
        cols.append(x)
        cams.append(c)
        n += cand.n
    if not vox:
        return np.ones(C, np.float32)
    return view_gains(np.concatenate(vox), np.concatenate(cols), np.concatenate(cams), C, n)


def colour_surface(images: np.ndarray, masks: np.ndarray, occupancy: np.ndarray,
                   static: ColourStatic) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Colours of the surface voxels of one frame.

    Parameters
    ----------
    images : (C, H, W, 3) uint8 RGB
    masks : (C, H, W) bool
        Silhouettes.
    occupancy : (X, Y, Z) bool
    static : ColourStatic
        With ``gains`` (the take's, :func:`take_gains`) the colours are balanced with them;
        without, with gains measured on this frame alone (every 3rd voxel).

    Returns
    -------
    rgb : (X, Y, Z, 3) uint8
        Colour of each surface voxel, 0 elsewhere.
    surf : (X, Y, Z) bool
        Surface voxels.
    info : dict
        ``n_surface``, ``uncoloured`` (surface voxels no camera sees usably: with ``fill`` they
        take the colour of the nearest coloured surface voxel within 8 voxels, else stay black).
    """
    occ = np.asarray(occupancy, dtype=bool)
    X, Y, Z = occ.shape
    rgb = zeros_lazy((X, Y, Z, 3), np.uint8)
    surf = zeros_lazy(occ.shape, bool)
    box = _bbox(occ)
    if box is None:
        return rgb, surf, {"n_surface": 0, "uncoloured": 0}
    cand = candidates(images, masks, occ, box, static)
    ijk, flat, vox, cols, cams_of, use, N = cand.ijk, cand.flat, cand.vox, cand.cols, cand.cams, cand.use, cand.n
    surf.reshape(-1)[flat] = True  # (touches only the pages holding surface voxels)
    vox_u = np.take(vox, use)
    if static.balance:
        exposure = frame_exposure(images, masks, static.background_luma)
        gains = static.gains
        if gains is None:  # this frame's own (every 3rd voxel, taken before the copies)
            v, x, c = _gain_samples(cand, np.compress(vox_u % 3 == 0, use), exposure)
            gains = view_gains(v, x, c, len(exposure), N)
        cols *= np.take(np.asarray(gains, np.float32) / exposure, cams_of)[:, None]
    n = np.bincount(vox_u, minlength=N)
    ninv = (1.0 / np.maximum(n, 1)).astype(np.float32)
    d2 = np.zeros(len(use), dtype=np.float32)
    for ch in range(3):
        x = cols[use, ch]
        mean = np.bincount(vox_u, weights=x, minlength=N).astype(np.float32) * ninv
        e = x - mean[vox_u]
        d2 += e * e
    # per voxel the candidate closest to the mean (ties: the first camera, pairs being camera-major)
    dmin = np.full(N, np.inf, dtype=np.float32)
    np.minimum.at(dmin, vox_u, d2)
    tie = d2 == dmin[vox_u]
    best = np.full(N, len(cols), dtype=np.int64)
    np.minimum.at(best, np.compress(tie, vox_u), np.compress(tie, use))
    coloured = n > 0
    out = np.zeros((N, 3), dtype=np.uint8)
    cidx = np.flatnonzero(coloured)
    out[cidx] = np.clip(np.rint(np.take(cols, np.take(best, cidx), axis=0)), 0, 255).astype(np.uint8)
    lone = ~coloured
    if static.fill and lone.any() and coloured.any():
        # surface voxels no camera sees usably take the colour of the nearest coloured one
        pts = ijk.T.astype(np.float64)  # (what cKDTree works in)
        lidx = np.flatnonzero(lone)
        tree = cKDTree(np.take(pts, cidx, axis=0), balanced_tree=False, compact_nodes=False)
        d, near = tree.query(np.take(pts, lidx, axis=0), k=1, eps=1.0, distance_upper_bound=8.0)
        got = np.isfinite(d)
        src = np.take(cidx, np.compress(got, near))
        out.view("V3").reshape(-1)[np.compress(got, lidx)] = out.view("V3").reshape(-1)[src]
    rgb.reshape(-1, 3).view("V3").reshape(-1)[flat] = out.view("V3").reshape(-1)  # (3-byte items: one scatter)
    n = n.astype(int)
    return rgb, surf, {"n_surface": int(N), "uncoloured": int((n == 0).sum())}


def _number(name: str, v: Any, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
        raise GraphError(f"colour.closest_to_mean: {name} must be a number in [{lo}, {hi}], got {v!r}")
    return float(v)


class ClosestToMeanColour(FrameStage):
    """``colour.closest_to_mean``: colours of the surface voxels (the published rule, guarded).

    Parameters
    ----------
    depth_tolerance : float
        Metres behind the nearest surface voxel of a pixel's neighbourhood still seen (0.02).
    border : int
        Pixels along the silhouette outline whose colours are not used (1).
    background_distance : float
        Candidates whose (Cr, Cb) is closer than this to the background's are dropped (12; 0: off).
    balance : bool
        Balance the cameras' exposure on the voxels they share (True): once per take, on
        ``calibration_frames`` frames spread over it (:func:`take_gains`, written to
        ``colour_balance/gain``), each frame's colours then following every camera's exposure
        against its own background.
    fill : bool
        Give surface voxels no camera sees usably the colour of a nearby coloured one (True).
    calibration_frames : int
        How many frames the take's gains are measured on (16).
    """

    name = "colour.closest_to_mean"
    inputs = ("frames/image", "silhouettes/mask", "hull/occupancy")
    version = "3"  # 2: cameras balanced on the voxels they share, not on their backgrounds; 3: once per take

    def __init__(self, **params: Any) -> None:
        known = {"depth_tolerance", "border", "background_distance", "balance", "fill", "calibration_frames"}
        bad = set(params) - known
        if bad:
            raise GraphError(f"colour.closest_to_mean: unknown parameter(s) {sorted(bad)}; known: {sorted(known)}")
        p = {
            "depth_tolerance": _number("depth_tolerance", params.get("depth_tolerance", 0.02), 0.0, 1.0),
            "background_distance": _number("background_distance", params.get("background_distance", 12.0), 0.0, 255.0),
        }
        border = params.get("border", 1)
        if isinstance(border, bool) or not isinstance(border, int) or not 0 <= border <= 10:
            raise GraphError(f"colour.closest_to_mean: border must be an integer in [0, 10], got {border!r}")
        balance = params.get("balance", True)
        if not isinstance(balance, bool):
            raise GraphError(f"colour.closest_to_mean: balance must be true or false, got {balance!r}")
        fill = params.get("fill", True)
        if not isinstance(fill, bool):
            raise GraphError(f"colour.closest_to_mean: fill must be true or false, got {fill!r}")
        sample = params.get("calibration_frames", 16)
        if isinstance(sample, bool) or not isinstance(sample, int) or not 1 <= sample <= 1000:
            raise GraphError(f"colour.closest_to_mean: calibration_frames must be an integer in [1, 1000], got {sample!r}")
        p.update(border=border, balance=balance, fill=fill, calibration_frames=sample)
        super().__init__(**p)

    def outputs(self, ctx: Context) -> dict[str, Var]:
        return {
            "colour/rgb": Var(("x", "y", "z", "channel"), "uint8",
                              attrs={"long_name": "surface voxel colour", "units": "1",
                                     "description": "RGB of surface voxels (0 elsewhere)"}),
            "colour/surface": Var(("x", "y", "z"), "bool",
                                  attrs={"long_name": "surface voxels", "units": "1",
                                         "description": "occupied voxels with an empty 6-neighbour"}),
        }

    def static_outputs(self, ctx: Context) -> dict[str, Var]:
        return {
            "colour_balance/gain": Var(("camera",), "float64",
                                       attrs={"long_name": "exposure gain", "units": "1",
                                              "description": "per camera, the take's gain that makes the cameras agree on the "
                                                             "voxels they share (geometric mean 1; 1 without balance)"}),
            "colour_balance/sample_frame": Var(("sample",), "int64", sizes={"sample": len(self.calibration_frames(ctx))},
                                               attrs={"long_name": "frames the gains were measured on"}),
        }

    def calibration_frames(self, ctx: Context) -> list[int]:
        n = min(ctx.n_frames, int(self.params["calibration_frames"]))
        return sorted({int(f) for f in np.linspace(0, ctx.n_frames - 1, n).round()})

    def calibrate(self, static: ColourStatic, samples: Iterable[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        frames = ((np.asarray(x["frames/image"]), np.asarray(x["silhouettes/mask"], bool), np.asarray(x["hull/occupancy"], bool))
                  for x in samples)
        gains = take_gains(frames, static) if static.balance else np.ones(len(static.cameras))
        return {"colour_balance/gain": np.asarray(gains, np.float64),
                "colour_balance/sample_frame": np.asarray(static.sample_frames, np.int64)}

    def setup(self, ctx: Context) -> ColourStatic:
        static = make_static(ctx.cameras, ctx.grid, ctx.background,
                             **{k: v for k, v in self.params.items() if k != "calibration_frames"})
        static.sample_frames = tuple(self.calibration_frames(ctx))
        return static

    def calibrated(self, static: ColourStatic, values: dict[str, np.ndarray]) -> ColourStatic:
        return replace(static, gains=np.asarray(values["colour_balance/gain"], np.float32))

    def compute(self, static: ColourStatic, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rgb, surf, _ = colour_surface(np.asarray(inputs["frames/image"]), np.asarray(inputs["silhouettes/mask"], bool),
                                      np.asarray(inputs["hull/occupancy"], bool), static)
        return {"colour/rgb": rgb, "colour/surface": surf}
