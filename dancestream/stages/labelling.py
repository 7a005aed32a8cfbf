"""Labelling of hull voxels: provisional labels, connectivity clean-up, volume step, final labels.

All functions work on the occupied voxels only: ``idx`` ``(N, 3)`` grid indices (C order of the
grid), ``pts`` their world centres, and ``labels`` ``(N,)`` uint8 (0 = undecided). Dense arrays
are built only on the bounding box of the voxels involved.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from dancestream.model import shape as shp

N_PARTS = 11
_NB6 = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64)


def occupied_voxels(occ: np.ndarray) -> np.ndarray:
    """Grid indices ``(N, 3)`` of the True voxels of a dense ``(X, Y, Z)`` array (C order)."""
    occ = np.asarray(occ)
    flat = np.flatnonzero(occ)  # one pass over the grid (cheaper than a bounding box first)
    if occ.ndim != 3:
        return np.stack(np.unravel_index(flat, occ.shape), axis=1).astype(np.int64)
    _, ny, nz = occ.shape
    row, z = np.divmod(flat, nz)  # np.unravel_index's result, twice as fast
    x, y = np.divmod(row, ny)
    return np.stack([x, y, z], axis=1).astype(np.int64, copy=False)


class Box:
    """A dense sub-box (padded by one voxel) of the grid around a voxel set."""

    def __init__(self, idx: np.ndarray, pad: int = 1) -> None:
        self.lo = idx.min(axis=0) - pad
        self.shape = tuple(int(s) for s in idx.max(axis=0) - self.lo + 1 + pad)
        self.local = idx - self.lo

    def dense(self, values: np.ndarray, fill: int = 0, dtype=np.uint8) -> np.ndarray:
        a = np.full(self.shape, fill, dtype=dtype)
        a[self.local[:, 0], self.local[:, 1], self.local[:, 2]] = values
        return a

    def gather(self, a: np.ndarray, local: np.ndarray | None = None) -> np.ndarray:
        l = self.local if local is None else local
        return a[l[:, 0], l[:, 1], l[:, 2]]


def grow_into(box: Box, labels: np.ndarray, mask: np.ndarray | None = None, max_iter: int = 200) -> np.ndarray:
    """Give undecided voxels (label 0, restricted to ``mask``) the label reached first through
    6-connected occupied voxels (majority of decided neighbours at each layer)."""
    lab = labels.copy()
    dense = box.dense(lab).reshape(-1)  # flat: neighbours are constant offsets
    sy, sz = box.shape[1] * box.shape[2], box.shape[2]
    steps = [int(d[0] * sy + d[1] * sz + d[2]) for d in _NB6]
    todo = np.flatnonzero(lab == 0) if mask is None else np.flatnonzero((lab == 0) & mask)
    loc = np.take(box.local, todo, axis=0)
    flat = loc[:, 0] * sy + loc[:, 1] * sz + loc[:, 2]
    for _ in range(max_iter):
        if len(todo) == 0:
            break
        counts = np.zeros((len(todo), N_PARTS + 1), dtype=np.int32)
        rows = np.arange(len(todo))
        for st in steps:
            nl = np.take(dense, flat + st)
            counts[rows, nl] += 1
        counts[:, 0] = 0
        best = np.argmax(counts, axis=1)
        got = counts[rows, best] > 0
        if not got.any():
            break
        sel = todo[got]
        lab[sel] = best[got]
        dense[flat[got]] = best[got]
        todo = todo[~got]
        flat = flat[~got]
    return lab


def voxel_components(loc: np.ndarray) -> tuple[np.ndarray | None, int]:
    """6-connected components (``ndimage.label``) of distinct voxels ``loc`` ``(N, 3)``, on their
    bounding box: each voxel's component (1..n) and ``n``; None instead of the components when
    ``n`` <= 1 (callers need them only for several pieces)."""
    lo = loc.min(axis=0)
    shape = tuple(int(v) for v in loc.max(axis=0) - lo + 1)
    ll = loc - lo
    flat = (ll[:, 0] * shape[1] + ll[:, 1]) * shape[2] + ll[:, 2]  # flat box indices: cheaper than 3-d ones
    sub = np.zeros(shape[0] * shape[1] * shape[2], dtype=bool)
    sub[flat] = True
    comp, n = ndimage.label(sub.reshape(shape))
    return (np.take(comp.reshape(-1), flat) if n > 1 else None), int(n)


def two_largest_below(pts: np.ndarray, idx: np.ndarray, top: float, min_points: int = 40,
                      min_share: float = 0.25) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The hull voxels (centres ``pts``, indices ``idx``) below height ``top`` (m) when they form
    two 6-connected blobs of similar size: their rows ``sel``, each one's component ``comp``
    and the two largest components ``big`` (largest first); None for fewer than ``min_points``
    voxels, a single blob, or a second blob under ``min_share`` of the first."""
    sel = np.flatnonzero(pts[:, 2] < top)
    if len(sel) < min_points:
        return None
    comp, n = voxel_components(np.take(idx, sel, axis=0))
    if n < 2:
        return None
    sizes = np.bincount(comp, minlength=n + 1)
    sizes[0] = 0
    big = np.argsort(sizes)[::-1][:2]
    if sizes[big[1]] < min_share * sizes[big[0]]:
        return None
    return sel, comp, big


def keep_largest(box: Box, labels: np.ndarray, fixed: np.ndarray | None = None) -> np.ndarray:
    """Constraint (1): each part keeps its largest 6-connected piece; the other voxels take the
    nearest connected label (:func:`grow_into`); voxels unreachable keep the nearest label."""
    lab = labels.copy()
    local = box.local
    # each part's voxels in increasing order (one stable sort instead of a pass per part)
    order = np.argsort(lab, kind="stable")
    starts = np.searchsorted(lab[order], np.arange(1, N_PARTS + 2))
    for p in range(1, N_PARTS + 1):
        sel = order[starts[p - 1] : starts[p]]
        if len(sel) == 0:
            continue
        c, n = voxel_components(np.take(local, sel, axis=0))
        if n <= 1:
            continue
        sizes = np.bincount(c, minlength=n + 1)
        sizes[0] = 0
        drop = c != int(np.argmax(sizes))
        if fixed is not None:
            drop &= ~fixed[sel]
        lab[sel[drop]] = 0
    lab = grow_into(box, lab)
    left = lab == 0
    if left.any() and (~left).any():
        got = _nearest_label_local(box, lab, left, margin=8)
        if got is None:
            lab[left] = lab[_nearest_labelled(box, left, margin=8)]
        else:
            tied = got == 0  # equally near voxels of different parts: the KD-tree decides
            if tied.any():
                got[tied] = lab[_nearest_labelled(box, left, margin=8, only=tied)]
            lab[left] = got
    return lab


def _ball_offsets(margin: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer offsets ``(B, 3)`` within Euclidean distance ``margin``, by squared distance
    ``(B,)`` (ascending)."""
    r = np.arange(-margin, margin + 1)
    off = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    d2 = (off * off).sum(axis=1)
    order = np.argsort(d2, kind="stable")
    off, d2 = off[order], d2[order]
    keep = d2 <= margin * margin
    return off[keep], d2[keep]


_BALLS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _nearest_label_local(box: Box, lab: np.ndarray, left: np.ndarray, margin: int, max_queries: int = 512) -> np.ndarray | None:
    """Label of the nearest labelled voxel for every voxel in ``left``, 0 where its nearest
    labelled voxels (at the same distance) carry different labels (:func:`_nearest_labelled`'s
    KD-tree then picks one); None when a query has no labelled voxel within ``margin`` or there
    are more than ``max_queries``. A scan of the ball of offsets around each of the few
    queries, cheaper than a KD-tree of the labelled voxels near them."""
    nq = int(left.sum())
    if nq > max_queries:
        return None
    if margin not in _BALLS:
        _BALLS[margin] = _ball_offsets(margin)
    off, d2 = _BALLS[margin]
    q = box.local[left]
    lo = q.min(axis=0) - margin
    hi = q.max(axis=0) + margin
    # the labels of the box around the queries, zero outside the grid box
    sub = np.zeros(tuple(hi - lo + 1), dtype=np.uint8)
    src_lo = np.maximum(lo, 0)
    src_hi = np.minimum(hi + 1, np.array(box.shape))
    full = box.dense(np.where(left, 0, lab).astype(np.uint8))
    sub[tuple(slice(a - l, b - l) for a, b, l in zip(src_lo, src_hi, lo))] = full[tuple(slice(a, b) for a, b in zip(src_lo, src_hi))]
    p = (q - lo)[:, None, :] + off[None, :, :]
    vals = sub[p[..., 0], p[..., 1], p[..., 2]]  # (Q, B), offsets by distance
    has = vals > 0
    if not has.any(axis=1).all():
        return None
    first = np.argmax(has, axis=1)
    best = d2[first]
    tied = has & (d2[None, :] == best[:, None])
    lab0 = vals[np.arange(nq), first]
    lab0[np.any(tied & (vals != lab0[:, None]), axis=1)] = 0
    return lab0


def _nearest_labelled(box: Box, left: np.ndarray, margin: int, only: np.ndarray | None = None) -> np.ndarray:
    """Index of the nearest voxel not in ``left`` for every voxel in ``left`` (exact), or for
    the voxels of ``left`` selected by ``only`` (a mask over them; the same answers).

    Labelled voxels within ``margin`` of the bounding box of ``left`` answer the queries they
    answer within ``margin``; the rest query the labelled set's boundary (the nearest voxel of a
    set to a point outside it lies on its boundary)."""
    local = box.local
    q = local[left]
    lo, hi = q.min(axis=0) - margin, q.max(axis=0) + margin
    if only is not None:
        q = q[only]
    near = np.flatnonzero(~left & np.all((local >= lo) & (local <= hi), axis=1))
    out = np.full(len(q), -1, dtype=np.int64)
    if len(near):
        d, j = cKDTree(local[near]).query(q, distance_upper_bound=margin + 0.5)
        ok = np.isfinite(d) & (d <= margin)
        out[ok] = near[j[ok]]
    if np.any(out < 0):
        rest = out < 0
        dense = box.dense(~left, dtype=bool)
        cand = np.flatnonzero(~left & ~box.gather(ndimage.binary_erosion(dense)))
        _, j = cKDTree(local[cand]).query(q[rest])
        out[rest] = cand[j]
    return out


def nearest_labels(prev_idx: np.ndarray, prev_labels: np.ndarray, idx: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Step 1 of the paper: each voxel at t takes the label of the nearest labelled voxel at t-1.

    Voxels occupied at both times keep their label (their nearest voxel is themselves); the others
    query a KD-tree of the t-1 boundary voxels (the nearest voxel of a set to an outside point is
    on its boundary), so the result equals a query against all t-1 voxels.
    """
    prev_flat = np.ravel_multi_index(prev_idx.T, shape)
    flat = np.ravel_multi_index(idx.T, shape)
    order = np.argsort(prev_flat, kind="stable")
    pos = np.searchsorted(prev_flat[order], flat)
    pos = np.minimum(pos, len(order) - 1)
    same = prev_flat[order][pos] == flat
    out = np.zeros(len(idx), dtype=np.uint8)
    out[same] = prev_labels[order][pos[same]]
    new = np.flatnonzero(~same)
    if len(new):
        box = Box(prev_idx)
        dense = box.dense(np.ones(len(prev_idx), dtype=bool), fill=0, dtype=bool)
        interior = ndimage.binary_erosion(dense)
        boundary = ~box.gather(interior)
        tree = cKDTree(prev_idx[boundary])
        _, j = tree.query(idx[new])
        out[new] = prev_labels[boundary][j]
    return out


def volume_step(
    box: Box,
    labels: np.ndarray,
    ratio0: np.ndarray,
    fixed: np.ndarray | None = None,
    tol: float = 0.1,
    max_pass: int = 30,
) -> tuple[np.ndarray, int]:
    """Constraint (2): the part furthest below its frame-0 volume ratio (relative deficit) takes
    the adjacent voxels of other parts, one layer per pass, until every deficit is below ``tol``
    or ``max_pass`` passes. Returns the labels and the number of passes made."""
    lab = labels.copy()
    n = len(lab)
    dense = box.dense(lab)
    free = np.ones(n, dtype=bool) if fixed is None else ~fixed
    passes = 0
    for passes in range(1, max_pass + 1):
        vol = np.bincount(lab, minlength=N_PARTS + 1)[1:].astype(np.float64)
        ratio = vol / max(vol.sum(), 1.0)
        deficit = np.where(ratio0 > 0, (ratio0 - ratio) / np.maximum(ratio0, 1e-12), -np.inf)
        p = int(np.argmax(deficit))
        if deficit[p] < tol:
            passes -= 1
            break
        cand = np.flatnonzero((lab != p + 1) & free)
        loc = box.local[cand]
        touch = np.zeros(len(cand), dtype=bool)
        for d in _NB6:
            q = loc + d
            touch |= dense[q[:, 0], q[:, 1], q[:, 2]] == p + 1
        take = cand[touch]
        if len(take) == 0:
            break
        need = int(np.ceil((ratio0[p] - ratio[p]) * vol.sum()))
        if len(take) > need:  # never overshoot the target within one pass
            take = take[:need]
        lab[take] = p + 1
        dense[box.local[take, 0], box.local[take, 1], box.local[take, 2]] = p + 1
    return lab, passes


def mahalanobis_labels(pts: np.ndarray, g_w: np.ndarray, R_w: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Eq. (5): label of the part with the smallest Mahalanobis distance, ``(N,)`` uint8."""
    d = np.stack([shp.mahalanobis(pts, g_w[i], R_w[i], variance[i]) for i in range(len(g_w))], axis=1)
    return (np.argmin(d, axis=1) + 1).astype(np.uint8)


def key_labels_blocked(
    pts: np.ndarray, inv: np.ndarray, block_pts: np.ndarray, W: np.ndarray, o: np.ndarray, section: np.ndarray, n_cand: int = 3
) -> np.ndarray:
    """:func:`key_labels` where each voxel only weighs the ``n_cand`` parts with the smallest key
    at its block's centroid (``block_pts`` ``(M, 3)``, ``inv`` ``(N,)`` block of each voxel)."""
    kb = np.stack([shp.section_key(block_pts, W[i], o[i], section[i]) for i in range(len(W))], axis=1)
    cand = np.take(np.argsort(kb, axis=1, kind="stable")[:, :n_cand], inv, axis=0)
    n = cand.shape[1]
    # the voxel-candidate pairs grouped by part (radix sort of the small part codes)
    flat = cand.ravel().astype(np.int16)
    order = np.argsort(flat, kind="stable")
    starts = np.searchsorted(flat[order], np.arange(len(W) + 1))
    key = np.empty(len(flat))
    for i in range(len(W)):
        pair = order[starts[i] : starts[i + 1]]
        if len(pair):
            key[pair] = shp.section_key(np.take(pts, pair // n, axis=0), W[i], o[i], section[i])  # take: 3x faster than pts[...]
    key = key.reshape(cand.shape)
    # the smallest key wins; ties go to the lower part
    lab = cand[:, 0].copy()
    best = key[:, 0].copy()
    for c in range(1, n):
        better = (key[:, c] < best) | ((key[:, c] == best) & (cand[:, c] < lab))
        lab[better] = cand[better, c]
        best[better] = key[better, c]
    return (lab + 1).astype(np.uint8)


def key_labels(pts: np.ndarray, W: np.ndarray, o: np.ndarray, section: np.ndarray) -> np.ndarray:
    """Label of the part with the smallest :func:`dancestream.model.shape.section_key`."""
    k = np.stack([shp.section_key(pts, W[i], o[i], section[i]) for i in range(len(W))], axis=1)
    return (np.argmin(k, axis=1) + 1).astype(np.uint8)


def section_labels(pts: np.ndarray, W: np.ndarray, o: np.ndarray, section: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label of the part with the smallest normalised capsule distance and that distance."""
    d = np.stack([shp.section_distance(pts, W[i], o[i], section[i]) for i in range(len(W))], axis=1)
    lab = np.argmin(d, axis=1)
    return (lab + 1).astype(np.uint8), d[np.arange(len(pts)), lab]
