"""Skin-coloured regions (face, hands) on the hull surface, and their tracking.

Detection. Without a model, a voxel is skin when its colour lies in the classic YCrCb box of
the paper's era; that box also takes red, pink, peach and brown cloth and misses shaded skin.
A take-adapted :class:`SkinModel` (:func:`learn_skin_model`) is learned at frame 0 from the
T-pose joints: the surface voxels where the face (front and lower part of the head) and the
hands must be give the skin colours (a robust Gaussian in CrCb keeps hair and cuffs out; the
samples are replicated a little darker and brighter, as shading and exposure scale RGB); the
voxels away from them give the take's cloth and hair colours, those next to the face and hands
weighted most. A colour is skin when the log ratio of the two smoothed YCrCb histograms beats
the prior odds. Where skin is expected (``near``: the predicted face and hands) only the
voxels around it are tested, with a higher prior: cloth of skin colour elsewhere (trousers, a
robe) then makes no regions. Regions of implausible size (relative to the frame-0 face and
hands) are dropped.

Tracking. The published tracker takes the skin region nearest each anchor's previous position.
The robust one (:func:`track_robust`) gates candidates around a *predicted* position and scores
them by distance, size and colour consistency with frame 0, so pink or striped cloth (large,
differently sized regions) is not taken for a hand.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from dancestream.errors import DanceError
from dancestream.model.skeleton import JOINTS

#: YCrCb skin box (Cr, Cb ranges), the classic one the paper's era used.
CR_RANGE = (133, 173)
CB_RANGE = (77, 127)
#: Histogram bins of the learned model: Y (8 levels per bin), Cr and Cb (4 levels per bin).
BINS = (32, 64, 64)
#: Skin share of the hull surface assumed by the learned model; and near expected skin.
PRIOR = 0.1
NEAR_PRIOR = 0.5
#: Weight of the whole surface's cloth colours in the non-skin model; the rest comes from the
#: cloth within ``local`` of the face and hands (collar, hair, cuffs), what skin regions touch.
GLOBAL_WEIGHT = 0.2
#: Gaussian smoothing (bins) of the skin and the non-skin histograms.
SMOOTH_SKIN = (1.5, 2.0, 2.0)
SMOOTH_NON = (1.0, 1.0, 1.0)
#: RGB gains the frame-0 skin samples are replicated with (shading and exposure).
GAINS = (0.8, 1.0, 1.15)


@dataclass
class SkinModel:
    """A take's skin colour model (learned at frame 0 by :func:`learn_skin_model`).

    Attributes
    ----------
    llr : BINS float32
        Log-likelihood ratio skin / not skin per YCrCb bin (no prior).
    mean, cov : (2,), (2, 2)
        Gaussian of the frame-0 skin colours in (Cr, Cb).
    face_size, hand_size : float
        Frame-0 skin voxels of the face and of the smaller hand (0 when not seen).
    prior : float
        Skin share of the surface the default threshold assumes.
    """

    llr: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    face_size: float = 0.0
    hand_size: float = 0.0
    prior: float = PRIOR

    def threshold(self, prior: float | None = None) -> float:
        """Log-likelihood ratio above which a colour is skin for the skin share ``prior``
        (default: the model's)."""
        p = self.prior if prior is None else prior
        return float(np.log((1.0 - p) / p))

    def to_array(self) -> np.ndarray:
        """Flat float64 vector (for a store's ``model`` group); inverse :meth:`from_array`."""
        return np.concatenate([np.ravel(self.llr).astype(np.float64), self.mean, np.ravel(self.cov), [self.face_size, self.hand_size, self.prior]]).astype(np.float64)

    @classmethod
    def from_array(cls, a: np.ndarray) -> "SkinModel":
        a = np.asarray(a, dtype=np.float64)
        n = int(np.prod(BINS))
        if a.shape != (n + 9,):
            raise DanceError(f"skin model: expected {n + 9} values, got {a.shape}")
        return cls(a[:n].reshape(BINS).astype(np.float32), a[n : n + 2].copy(), a[n + 2 : n + 6].reshape(2, 2).copy(), float(a[n + 6]), float(a[n + 7]), float(a[n + 8]))

    def size_range(self) -> tuple[float, float]:
        """Plausible region sizes (voxels): a fifth of the smaller frame-0 hand to four faces
        (a hand in front of the face makes one region); (0, inf) when not known."""
        lo = 0.2 * self.hand_size if self.hand_size > 0 else 0.0
        hi = 4.0 * max(self.face_size, self.hand_size) if max(self.face_size, self.hand_size) > 0 else np.inf
        return lo, hi


@dataclass
class SkinRegions:
    """Connected skin regions of one frame: per region centroid, size (voxels), mean RGB, and
    the index ``(n_k, 3)`` arrays of its voxels."""

    centroid: np.ndarray
    size: np.ndarray
    colour: np.ndarray
    voxels: list


def _ycrcb(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2YCrCb).reshape(-1, 3)


def _bins(ycc: np.ndarray) -> np.ndarray:
    y = ycc.astype(np.int64)
    return ((y[:, 0] * BINS[0] // 256) * BINS[1] + y[:, 1] * BINS[1] // 256) * BINS[2] + y[:, 2] * BINS[2] // 256


def skin_mask(rgb: np.ndarray, model: SkinModel | None = None, prior: float | np.ndarray | None = None) -> np.ndarray:
    """Skin test of RGB colours ``(N, 3)`` uint8: the take's ``model`` when given (with the
    skin share ``prior``, scalar or per colour; default the model's), else the YCrCb box."""
    if len(rgb) == 0:
        return np.zeros(0, dtype=bool)
    ycc = _ycrcb(rgb)
    if model is not None:
        p = model.prior if prior is None else np.asarray(prior, dtype=np.float64)
        return np.ravel(model.llr)[_bins(ycc)] > np.log((1.0 - p) / p)
    cr, cb = ycc[:, 1], ycc[:, 2]
    return (cr >= CR_RANGE[0]) & (cr <= CR_RANGE[1]) & (cb >= CB_RANGE[0]) & (cb <= CB_RANGE[1]) & (ycc[:, 0] > 40)


def skin_zones(pts: np.ndarray, joints: np.ndarray, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Where the face and hands are for joints ``(16, 3)`` (z up).

    Face: points ``(N, 3)`` within 0.75 head lengths of the head centre, in front of it (the
    forward direction from the shoulders) and below the crown's top 35% (hair covers the top
    and the back of the head). Hands: points beyond each wrist, from 1 cm before it to
    0.8 forearm lengths after, within 0.3 forearm lengths of the forearm's line. ``margin``
    (m) enlarges every zone. Returns the face mask and the hand code (0 none, 1 right, 2 left).
    """
    j = {n: joints[i] for i, n in enumerate(JOINTS)}
    hc = 0.5 * (j["head_top"] + j["neck"])
    hl = float(np.linalg.norm(j["head_top"] - j["neck"]))
    up = np.array([0.0, 0.0, 1.0])
    right = j["r_shoulder"] - j["l_shoulder"]
    fwd = np.cross(up, right)
    fwd = fwd / max(float(np.linalg.norm(fwd)), 1e-9)
    rel = pts - hc
    face = (np.linalg.norm(rel, axis=1) < 0.75 * hl + margin) & (rel @ fwd > -margin) & (pts[:, 2] < j["head_top"][2] - 0.35 * hl + margin)
    hand = np.zeros(len(pts), dtype=np.int64)
    for code, s in ((1, "r"), (2, "l")):
        e, w = j[f"{s}_elbow"], j[f"{s}_wrist"]
        fl = float(np.linalg.norm(w - e))
        u = (w - e) / max(fl, 1e-9)
        t = (pts - w) @ u
        rad = np.linalg.norm(pts - w - t[:, None] * u, axis=1)
        hand[(t > -0.01 - margin) & (t < 0.8 * fl + margin) & (rad < 0.3 * fl + margin)] = code
    return face, hand


def _surface_colours(surface: np.ndarray, rgb: np.ndarray, occupied: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    if occupied is None:
        flat = np.flatnonzero(np.asarray(surface).ravel())
        idx = np.stack(np.unravel_index(flat, np.shape(surface)), axis=1)
        return idx, np.asarray(rgb).reshape(-1, 3)[flat]
    on = np.asarray(surface)[occupied[:, 0], occupied[:, 1], occupied[:, 2]]
    idx = occupied[on]
    return idx, np.asarray(rgb)[idx[:, 0], idx[:, 1], idx[:, 2]]


def _histogram(ycc: np.ndarray, sigma: tuple[float, float, float]) -> np.ndarray:
    h = np.bincount(_bins(ycc), minlength=int(np.prod(BINS))).reshape(BINS).astype(np.float64)
    h = ndimage.gaussian_filter(h, sigma, mode="constant")
    return h / max(h.sum(), 1e-12)


def learn_skin_model(
    surface: np.ndarray,
    rgb: np.ndarray,
    grid,
    joints: np.ndarray,
    occupied: np.ndarray | None = None,
    prior: float | None = None,
    far: float = 0.06,
    local: float = 0.3,
    min_samples: int = 20,
) -> SkinModel:
    """Learn the take's skin colours at frame 0 from the T-pose ``joints`` ``(16, 3)``.

    Skin samples: surface voxels in :func:`skin_zones` whose (Cr, Cb) lie within 3 sigma of a
    robust Gaussian started from the YCrCb box (hair and cuffs fall out), Y > 25; replicated
    with the RGB gains :data:`GAINS`. Non-skin samples: surface voxels more than ``far`` m from
    the zones, those within ``local`` m of them weighted ``1 - GLOBAL_WEIGHT`` against
    ``GLOBAL_WEIGHT`` for all (the cloth next to the face and hands matters most). ``prior`` is the skin share assumed on the surface (default :data:`PRIOR`).

    Raises
    ------
    DanceError
        When fewer than ``min_samples`` skin voxels are found where the face and hands are.
    """
    idx, col = _surface_colours(surface, rgb, occupied)
    pts = grid.centres(idx)
    face, hand = skin_zones(pts, joints)
    zone = face | (hand > 0)
    ycc = _ycrcb(col)
    cc = ycc[:, 1:].astype(np.float64)
    sel = zone & skin_mask(col)
    if sel.sum() < min_samples:
        sel = zone & (ycc[:, 0] > 40)
    if sel.sum() < min_samples:
        raise DanceError(f"skin model: only {int(sel.sum())} surface voxels where the face and hands are at frame 0")
    mean = np.median(cc[sel], axis=0)
    cov = np.cov(cc[sel].T) + 4.0 * np.eye(2)
    for _ in range(3):
        d = cc - mean
        m2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
        new = zone & (m2 < 9.0) & (ycc[:, 0] > 25)
        if new.sum() < min_samples:
            break
        sel = new
        mean = np.median(cc[sel], axis=0)
        cov = np.cov(cc[sel].T) + 4.0 * np.eye(2)
    prior = PRIOR if prior is None else prior
    fz, hz = skin_zones(pts, joints, margin=far)
    neg = ~(fz | (hz > 0))
    lz, lh = skin_zones(pts, joints, margin=local)
    near = neg & (lz | (lh > 0))
    pos = np.vstack([np.clip(col[sel].astype(np.float64) * g, 0, 255).astype(np.uint8) for g in GAINS])
    hs = _histogram(_ycrcb(pos), SMOOTH_SKIN)
    flat = np.full(BINS, 1.0 / np.prod(BINS))
    hn_all = _histogram(ycc[neg], SMOOTH_NON) if neg.any() else flat
    hn_near = _histogram(ycc[near], SMOOTH_NON) if near.any() else hn_all
    hn = (1.0 - GLOBAL_WEIGHT) * hn_near + GLOBAL_WEIGHT * hn_all
    llr = (np.log(hs + 1e-12 / prior) - np.log(hn + 1e-9 / (1.0 - prior))).astype(np.float32)
    hands = [int(np.sum(sel & (hand == c))) for c in (1, 2)]
    return SkinModel(llr, mean, cov, float(np.sum(sel & face)), float(min(hands)), float(prior))


#: The 13 neighbour offsets of the 26-neighbourhood that come later in C order.
_LATER26 = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) > (0, 0, 0)])


def components26(idx: np.ndarray) -> tuple[np.ndarray, int]:
    """26-connected components of a sparse voxel set ``idx`` ``(N, 3)`` (distinct voxels):
    component ``(N,)`` (1..n) of each voxel and their number ``n``, numbered as
    ``ndimage.label`` numbers them on a dense box (by each component's first voxel in C
    order), without the box (the surface's skin voxels fill a small share of theirs)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(idx)
    lo = idx.min(axis=0) - 1
    loc = idx - lo
    sh = loc.max(axis=0) + 2
    flat = (loc[:, 0] * sh[1] + loc[:, 1]) * sh[2] + loc[:, 2]
    order = np.argsort(flat)
    fs = flat[order]  # C order of the voxels: neighbours found by search, edges on sorted positions
    src, dst = [], []
    for d in _LATER26:
        f2 = fs + (d[0] * sh[1] + d[1]) * sh[2] + d[2]
        pos = np.minimum(np.searchsorted(fs, f2), n - 1)
        hit = np.flatnonzero(fs[pos] == f2)
        src.append(hit)
        dst.append(pos[hit])
    src, dst = np.concatenate(src), np.concatenate(dst)
    graph = csr_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(n, n))
    nc, lab = connected_components(graph, directed=False)
    _, first = np.unique(lab, return_index=True)  # each component's first voxel in C order
    rank = np.empty(nc, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(1, nc + 1)
    out = np.empty(n, dtype=np.int64)
    out[order] = rank[lab]
    return out, int(nc)


def skin_regions(
    surface: np.ndarray,
    rgb: np.ndarray,
    grid,
    min_size: int = 8,
    occupied: np.ndarray | None = None,
    model: SkinModel | None = None,
    near: np.ndarray | None = None,
    near_radius: float = 0.2,
    near_prior: float | None = None,
    max_size: float | None = None,
) -> SkinRegions:
    """26-connected regions of skin-coloured surface voxels of one frame (dense grid inputs).

    Parameters
    ----------
    surface, rgb : dense surface flags and colours of one frame.
    min_size : int
        Smallest region (voxels).
    occupied : (N, 3) int, optional
        Indices of the hull voxels (a superset of the surface), to avoid scanning the grid.
    model : SkinModel, optional
        The take's colour model (else the YCrCb box); its :meth:`SkinModel.size_range` then
        bounds the region sizes too.
    near : (K, 3), optional
        Where skin is expected (e.g. the predicted face and hands); NaN rows are ignored (all
        NaN: no gating). Only
        surface voxels within ``near_radius`` m of one of them are considered, and with a model
        they are tested with the skin share ``near_prior`` (default :data:`NEAR_PRIOR`): cloth
        of a skin-like colour elsewhere (trousers, a robe) then makes no regions.
    max_size : float, optional
        Drop larger regions (voxels).
    """
    empty = SkinRegions(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), [])
    idx, col = _surface_colours(surface, rgb, occupied)
    lo_size, hi_size = (float(min_size), np.inf)
    if model is not None:
        a, b = model.size_range()
        lo_size, hi_size = max(lo_size, a), b
    if max_size is not None:
        hi_size = min(hi_size, float(max_size))
    prior = None
    ref = None if near is None else np.asarray(near, dtype=np.float64).reshape(-1, 3)
    if ref is not None:
        ref = ref[np.all(np.isfinite(ref), axis=1)]
    if ref is not None and len(ref) and len(idx):  # all-NaN: no gating
        pts = grid.centres(idx)
        d2 = np.min(((pts[:, None, :] - ref[None, :, :]) ** 2).sum(axis=2), axis=1)
        keep = d2 <= near_radius**2
        idx, col = idx[keep], col[keep]
        prior = NEAR_PRIOR if near_prior is None else near_prior
    m = skin_mask(col, model, prior if model is not None else None)
    idx, col = idx[m], col[m]
    if len(idx) == 0:
        return empty
    c, n = components26(idx)
    order = np.argsort(c, kind="stable")
    starts = np.searchsorted(c[order], np.arange(1, n + 2))
    cents, sizes, cols, vox = [], [], [], []
    for k in range(n):
        sel = order[starts[k] : starts[k + 1]]
        if len(sel) < lo_size or len(sel) > hi_size:
            continue
        cents.append(grid.centres(idx[sel]).mean(axis=0))
        sizes.append(len(sel))
        cols.append(col[sel].mean(axis=0))
        vox.append(idx[sel])
    if not cents:
        return empty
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
    allowed: np.ndarray | None = None,
) -> np.ndarray:
    """Robust: regions within ``gate`` of the predicted anchor position, scored by distance,
    log size ratio to frame 0 and RGB distance to the frame-0 colour; greedy by cost, distinct.
    ``allowed`` ``(A, R)`` bool, optional: the regions each anchor may take.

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
    if allowed is not None:
        cost[~np.asarray(allowed, dtype=bool)] = np.inf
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
