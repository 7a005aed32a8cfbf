"""Model-to-hull terms of the articulated fit: the body lies inside the hull, so a part of the
model outside it is misplaced, whatever the clothes.

* :class:`HullLookup` — the frame's hull as a dense occupancy box and a KD-tree of its points.
* :func:`add_inside_term` — Gauss-Newton terms pulling centre-line samples outside the hull in.
* :func:`outside_share` — per part, the share of its centre line outside the hull.
* :func:`shin_lines` — under a robe, a line per shin from the two leg blobs below the hem.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.body import BodyModel
from dancestream.stages.labelling import two_largest_below

P = 11


@dataclass
class HullLookup:
    """The frame's hull for model-to-data terms: a dense occupancy box and a KD-tree of the
    (coarse) hull points. The body lies inside the hull, so a part of the model outside it is
    certainly misplaced, whatever the clothes."""

    lo: np.ndarray  # world position of the box's voxel (0, 0, 0) centre
    voxel: float
    occupied: np.ndarray  # dense bool box
    pts: np.ndarray
    _tree: cKDTree | None = None

    @classmethod
    def build(cls, idx: np.ndarray, grid, pts: np.ndarray) -> "HullLookup":
        lo = idx.min(axis=0)
        shape = tuple(int(v) for v in idx.max(axis=0) - lo + 1)
        occ = np.zeros(shape, dtype=bool)
        loc = idx - lo
        occ.reshape(-1)[(loc[:, 0] * shape[1] + loc[:, 1]) * shape[2] + loc[:, 2]] = True  # flat: cheaper than 3-d indices
        return cls(grid.centres(lo[None])[0], float(grid.voxel), occ, pts)

    @property
    def tree(self) -> cKDTree:
        """KD-tree of the hull points, built on first use (only the inside term queries it)."""
        if self._tree is None:
            self._tree = cKDTree(self.pts)
        return self._tree

    def inside(self, x: np.ndarray) -> np.ndarray:
        """Whether world points ``(N, 3)`` fall in occupied voxels."""
        i = np.floor((x - self.lo) / self.voxel + 0.5).astype(np.int64)
        ok = np.all((i >= 0) & (i < np.array(self.occupied.shape)), axis=1)
        out = np.zeros(len(x), dtype=bool)
        out[ok] = self.occupied[i[ok, 0], i[ok, 1], i[ok, 2]]
        return out

def shin_lines(pts: np.ndarray, idx: np.ndarray, model: BodyModel, W: np.ndarray, o: np.ndarray,
               step: float = 0.04, top: float = 0.6, gate: float = 0.15) -> np.ndarray:
    """Observed lower legs under a robe: the two separate blobs of hull voxels nearest the
    floor, grown upward while they stay separate, give each shin a point its core centre line
    passes through (the centroid of the blob above the foot) when they merge below the
    predicted knees (bare legs stay separate up to the knees and need no such help).

    Returns ``(11, 3)`` points (NaN rows for parts without one, and when the legs are not
    seen as two blobs near the predicted shins)."""
    out = np.full((P, 3), np.nan)
    shins = np.flatnonzero(np.isfinite(model.slab_top))
    if len(shins) != 2:
        return out
    z0 = float(pts[:, 2].min())
    foot = float(np.nanmax(model.slab_top)) - z0  # height of the feet band at frame 0
    knee = min(o[i][2] for i in shins) - 0.05  # stop below the predicted knees
    def two_blobs(h: float, min_points: int = 40):
        """The hull points below ``z0 + h`` if they form two blobs of similar size (with each
        point's component and the two largest components), else None."""
        blobs = two_largest_below(pts, idx, z0 + h, min_points)
        return None if blobs is None else (*blobs, h)

    hmax = min(top, knee - z0)
    if hmax <= foot or two_blobs(hmax) is not None:  # bare legs up to the knees: no help needed
        return out
    best = None
    h = foot + step
    covered = False  # the legs merge into one blob below the knees (a robe)
    while z0 + h <= min(z0 + top, knee):
        blobs = two_blobs(h, min_points=1)  # never empty: z0 is the lowest point
        if blobs is None:
            covered = True
            break
        best = blobs
        h += step
    if best is None or not covered:  # bare legs: the shins' own voxels tell them well enough
        return out
    sel, c, big, h = best
    band = pts[sel][:, 2] >= z0 + foot
    cents = []
    for b in big:
        m = (c == b) & band
        if m.sum() < 20:
            return out
        cents.append(pts[sel][m].mean(axis=0))
    cents = np.array(cents)
    # match to the shins by the distance of each centroid to each predicted shin bone
    def dline(i, x):
        v = x - o[i]
        t = np.clip(v @ W[i][:, 0], 0.0, model.bone_length[i])
        return float(np.linalg.norm(v - t * W[i][:, 0]))
    d = np.array([[dline(i, x) for x in cents] for i in shins])
    match = (0, 1) if d[0, 0] + d[1, 1] <= d[0, 1] + d[1, 0] else (1, 0)
    for k, i in enumerate(shins):
        if d[k, match[k]] < gate:
            out[i] = cents[match[k]]
    return out

def centre_samples(model: BodyModel, n: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Points on the parts' core centre lines, in the parts' frames: part index ``(S,)`` and
    local points ``(S, 3)``; free ends stop half a radius short of the surface."""
    parts, loc = [], []
    for i in range(P):
        a, b, cy, cz, ry, rz, re, ty, tz, phi, rb = model.core[i]
        start, end = shp.EXTEND[i]
        x0 = a + 0.5 * re if start else 0.0
        x1 = b - 0.5 * rb if end else model.bone_length[i]
        x = np.linspace(x0, x1, n)
        c, sn = np.cos(phi), np.sin(phi)
        yr, zr = cy + ty * x, cz + tz * x  # centre on the turned axes
        loc.append(np.stack([x, c * yr - sn * zr, sn * yr + c * zr], axis=1))
        parts += [i] * n
    return np.array(parts), np.concatenate(loc)

def add_inside_term(H: np.ndarray, g: np.ndarray, model: BodyModel, W: np.ndarray, o: np.ndarray, hull: HullLookup, w: float, act: np.ndarray, chain: bool = False) -> None:
    """Gauss-Newton terms pulling centre-line samples that lie outside the hull onto the nearest
    hull point (only samples of parts that may move). Each sample moves its own part's joint
    only (the head: also the root), so a limb thrown out does not drag the torso with it;
    with ``chain`` (a whole-body re-seed) it moves the whole chain."""
    sp, loc = centre_samples(model)
    keep = act[sp]
    sp, loc = sp[keep], loc[keep]
    x = o[sp] + np.einsum("sij,sj->si", W[sp], loc)
    out = ~hull.inside(x)
    if not out.any():
        return
    _, j = hull.tree.query(x[out])
    for s_, xs, target in zip(sp[out], x[out], hull.pts[j]):
        Ja = np.zeros((3, 3 + 3 * P))
        if s_ == 0 or chain:
            Ja[:, 0:3] = np.eye(3)
        for a in kin.CHAIN[s_] if chain else [s_]:
            Ja[:, 3 + 3 * a : 6 + 3 * a] = -kin.skew(xs - o[a])
        H += w * Ja.T @ Ja
        g += w * Ja.T @ (xs - target)

def outside_share(model: BodyModel, W: np.ndarray, o: np.ndarray, hull: HullLookup) -> np.ndarray:
    """Share ``(11,)`` of each part's centre-line samples outside the hull (0 for a part that
    sits in the body; a part mostly outside is lost)."""
    sp, loc = centre_samples(model)
    x = o[sp] + np.einsum("sij,sj->si", W[sp], loc)
    return np.bincount(sp, weights=(~hull.inside(x)).astype(float), minlength=P) / np.bincount(sp, minlength=P)
