"""Ground-truth volumes: part labels and garment occupancy on a voxel grid.

A voxel is inside the body when its centre is inside a body solid. Where solids of different
parts overlap, the voxel goes to the part whose bone it lies along: parts whose bone segment
(forearm: elbow to fingertips; shin: knee, ankle, toes) it projects onto come first, then the
smallest distance to that segment. Only each solid's bounding box is visited.
"""
from __future__ import annotations

import numpy as np

from dancestream.grid import Grid
from dancestream.model.skeleton import label_of
from dancestream.synth.body import Figure
from dancestream.synth.primitives import xv


def _index_range(grid: Grid, lo: np.ndarray, hi: np.ndarray):
    """Per axis the slice of voxel centres within ``[lo, hi]`` (None when empty)."""
    out = []
    for k in range(3):
        n = grid.shape[k]
        a = int(np.ceil((lo[k] - grid.lo[k]) / grid.voxel - 0.5))
        b = int(np.floor((hi[k] - grid.lo[k]) / grid.voxel - 0.5)) + 1
        a, b = max(a, 0), min(b, n)
        if a >= b:
            return None
        out.append(slice(a, b))
    return tuple(out)


def _bone_key(p: np.ndarray, segments) -> np.ndarray:
    """Distance to the nearest of ``segments``, plus 1 m when the point projects onto none of them."""
    dist = np.full(len(p), np.inf)
    along = np.zeros(len(p), bool)
    for a, b in segments:
        ab = b - a
        s = xv(p - a, ab) / (ab @ ab)
        along |= (s >= 0) & (s <= 1)
        q = a + np.clip(s, 0, 1)[:, None] * ab
        dist = np.minimum(dist, np.linalg.norm(p - q, axis=1))
    return dist + np.where(along, 0.0, 1.0)


def volumes(fig: Figure, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Label volume (uint8, 0 empty, 1..11 parts) and garment volume (bool) of ``fig``."""
    shape = grid.shape
    labels = np.zeros(shape, np.uint8)
    key = np.full(shape, np.inf, np.float32)
    axes = grid.axes
    for s in fig.body:
        sl = _index_range(grid, *s.aabb())
        if sl is None:
            continue
        X, Y, Z = axes[0][sl[0]][:, None, None], axes[1][sl[1]][None, :, None], axes[2][sl[2]][None, None, :]
        ins = s.inside(X, Y, Z)
        if not ins.any():
            continue
        idx = np.nonzero(ins)
        p = np.column_stack([X[idx[0], 0, 0], Y[0, idx[1], 0], Z[0, 0, idx[2]]])
        k = _bone_key(p, fig.segments[s.part]).astype(np.float32)
        gi = (idx[0] + sl[0].start, idx[1] + sl[1].start, idx[2] + sl[2].start)
        better = k < key[gi]
        if not better.any():
            continue
        gb = tuple(g[better] for g in gi)
        key[gb] = k[better]
        labels[gb] = label_of(s.part)
    garment = np.zeros(shape, bool)
    for s in fig.garments:
        sl = _index_range(grid, *s.aabb())
        if sl is None:
            continue
        X, Y, Z = axes[0][sl[0]][:, None, None], axes[1][sl[1]][None, :, None], axes[2][sl[2]][None, None, :]
        garment[sl] |= s.inside(X, Y, Z)
    garment &= labels == 0
    return labels, garment
