"""Skin-coloured regions (face, hands) on the hull surface, and their tracking.

The published tracker takes the skin region nearest each anchor's previous position. The
robust one (:func:`track_robust`) gates candidates around a *predicted* position and scores
them by distance, size and colour consistency with frame 0, so pink or striped cloth (large,
differently sized regions) is not taken for a hand.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

#: YCrCb skin box (Cr, Cb ranges), the classic one the paper's era used.
CR_RANGE = (133, 173)
CB_RANGE = (77, 127)


@dataclass
class SkinRegions:
    """Connected skin regions of one frame: per region centroid, size (voxels), mean RGB, and
    the index ``(n_k, 3)`` arrays of its voxels."""

    centroid: np.ndarray
    size: np.ndarray
    colour: np.ndarray
    voxels: list


def skin_mask(rgb: np.ndarray) -> np.ndarray:
    """Skin test of RGB colours ``(N, 3)`` uint8 (YCrCb box)."""
    if len(rgb) == 0:
        return np.zeros(0, dtype=bool)
    ycc = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2YCrCb).reshape(-1, 3)
    cr, cb = ycc[:, 1], ycc[:, 2]
    return (cr >= CR_RANGE[0]) & (cr <= CR_RANGE[1]) & (cb >= CB_RANGE[0]) & (cb <= CB_RANGE[1]) & (ycc[:, 0] > 40)


def skin_regions(surface: np.ndarray, rgb: np.ndarray, grid, min_size: int = 8, occupied: np.ndarray | None = None) -> SkinRegions:
    """26-connected regions of skin-coloured surface voxels of one frame (dense grid inputs).

    ``occupied`` ``(N, 3)``: indices of the hull voxels (a superset of the surface), to avoid
    scanning the whole grid."""
    if occupied is None:
        flat = np.flatnonzero(np.asarray(surface).ravel())
        idx = np.stack(np.unravel_index(flat, surface.shape), axis=1)
        col = np.asarray(rgb).reshape(-1, 3)[flat]
    else:
        on = np.asarray(surface)[occupied[:, 0], occupied[:, 1], occupied[:, 2]]
        idx = occupied[on]
        col = np.asarray(rgb)[idx[:, 0], idx[:, 1], idx[:, 2]]
    m = skin_mask(col)
    idx, col = idx[m], col[m]
    if len(idx) == 0:
        return SkinRegions(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), [])
    lo = idx.min(axis=0)
    loc = idx - lo
    dense = np.zeros(tuple(loc.max(axis=0) + 1), dtype=bool)
    dense[loc[:, 0], loc[:, 1], loc[:, 2]] = True
    comp, n = ndimage.label(dense, structure=np.ones((3, 3, 3), dtype=bool))
    c = comp[loc[:, 0], loc[:, 1], loc[:, 2]]
    order = np.argsort(c, kind="stable")
    c_sorted = c[order]
    starts = np.searchsorted(c_sorted, np.arange(1, n + 2))
    cents, sizes, cols, vox = [], [], [], []
    for k in range(n):
        sel = order[starts[k] : starts[k + 1]]
        if len(sel) < min_size:
            continue
        cents.append(grid.centres(idx[sel]).mean(axis=0))
        sizes.append(len(sel))
        cols.append(col[sel].mean(axis=0))
        vox.append(idx[sel])
    if not cents:
        return SkinRegions(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), [])
    return SkinRegions(np.array(cents), np.array(sizes, dtype=np.float64), np.array(cols), vox)


def track_nearest(regions: SkinRegions, previous: np.ndarray, max_dist: float = 0.3) -> np.ndarray:
    """Published: each anchor takes the region nearest its previous position (greedy, distinct).

    Returns the region index per anchor (-1 when none within ``max_dist`` or lost before)."""
    out = np.full(len(previous), -1, dtype=np.int64)
    if len(regions.size) == 0:
        return out
    d = np.linalg.norm(previous[:, None, :] - regions.centroid[None], axis=2)
    d[~np.isfinite(d)] = np.inf
    used: set[int] = set()
    for _ in range(len(previous)):
        a, r = np.unravel_index(np.argmin(d), d.shape)
        if not np.isfinite(d[a, r]) or d[a, r] > max_dist:
            break
        out[a] = r
        used.add(int(r))
        d[a, :] = np.inf
        d[:, r] = np.inf
    return out


def track_robust(
    regions: SkinRegions,
    predicted: np.ndarray,
    size0: np.ndarray,
    colour0: np.ndarray,
    gate: float = 0.15,
    sigma_dist: float = 0.05,
    sigma_size: float = 0.7,
    sigma_colour: float = 25.0,
    max_cost: float = 6.0,
) -> np.ndarray:
    """Robust: regions within ``gate`` of the predicted anchor position, scored by distance,
    log size ratio to frame 0 and RGB distance to the frame-0 colour; greedy by cost, distinct.

    Returns the region index per anchor (-1 when no region is acceptable)."""
    A = len(predicted)
    out = np.full(A, -1, dtype=np.int64)
    if len(regions.size) == 0:
        return out
    d = np.linalg.norm(predicted[:, None, :] - regions.centroid[None], axis=2)
    ls = np.abs(np.log(regions.size[None, :] / np.maximum(size0[:, None], 1.0)))
    dc = np.linalg.norm(regions.colour[None, :, :] - colour0[:, None, :], axis=2)
    cost = (d / sigma_dist) ** 2 + (ls / sigma_size) ** 2 + (dc / sigma_colour) ** 2
    cost[~(d <= gate)] = np.inf
    cost[~np.isfinite(cost)] = np.inf
    for _ in range(A):
        a, r = np.unravel_index(np.argmin(cost), cost.shape)
        if not np.isfinite(cost[a, r]) or cost[a, r] > max_cost:
            break
        out[a] = r
        cost[a, :] = np.inf
        cost[:, r] = np.inf
    return out


def region_voxels_mask(box, region_idx: np.ndarray, grow: int = 2) -> np.ndarray:
    """Occupied voxels (of ``box``) within ``grow`` voxels (chessboard) of a region's voxels."""
    loc = region_idx - box.lo
    ok = np.all((loc >= 0) & (loc < np.array(box.shape)), axis=1)
    loc = loc[ok]
    mark = np.zeros(box.shape, dtype=bool)
    if len(loc) == 0:
        return np.zeros(len(box.local), dtype=bool)
    lo = np.maximum(loc.min(axis=0) - grow, 0)
    hi = np.minimum(loc.max(axis=0) + grow + 1, np.array(box.shape))
    sub = np.zeros(tuple(hi - lo), dtype=bool)
    ll = loc - lo
    sub[ll[:, 0], ll[:, 1], ll[:, 2]] = True
    if grow > 0:
        sub = ndimage.binary_dilation(sub, structure=np.ones((3, 3, 3), bool), iterations=grow)
    mark[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = sub
    return box.gather(mark)
