"""Pose estimation: the published ellipsoid-count search, and the articulated fit to the hull.

* :func:`fit_published` — step 2 of the paper: from the head down the tree, each part's joint
  angles (the head also its position) maximise the number of its provisionally labelled voxels
  inside its 2-sigma ellipsoid (eq. 3, 4), searched in a box around the previous values.
* :func:`fit_articulated` — the recovering variant: all parts at once, by a few Gauss-Newton
  (ICP) iterations that pull every part's capsule section onto the hull voxels nearest to it,
  with the previous pose as a prior, the skin anchors as point constraints, and the twist of a
  part fixed by its children (shoulder line, hips) because the whole tree is solved jointly.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.body import ANCHOR_PART, BodyModel

P = 11
_TORSO = (1, 6)  # Body (neck joint), Waist (spine joint)
_HINGE = (3, 5, 8, 10)  # ForeArms (elbows) and Shins (knees) bend about the parent's local y
_OFF_HINGE = np.diag([1.0, 0.0, 1.0])
_KNEES = (8, 10)  # Shins: flexion is a positive rotation about the thigh's local y


# --------------------------------------------------------------------------------------- published
def ellipsoid_count(pts: np.ndarray, W: np.ndarray, o: np.ndarray, model: BodyModel, i: int, k: float = 2.0) -> int:
    """Eq. (3): voxels ``pts`` of part ``i`` inside its ``k``-sigma ellipsoid for frames ``(W, o)``."""
    g_w = o[i] + W[i] @ model.shape_centroid[i]
    R_w = W[i] @ model.shape_axes[i]
    return int(shp.inside_ellipsoid(pts, g_w, R_w, model.shape_variance[i], k).sum())


def fit_published(
    model: BodyModel,
    pts: np.ndarray,
    labels: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    angle_range: float = np.deg2rad(20.0),
    position_range: float = 0.05,
    levels: int = 4,
    rounds: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 of the paper: tree-ordered search of each part's parameters (Head: 6, others: 3).

    Each parameter is searched by coordinate descent on a shrinking grid of steps within
    ``+-angle_range`` (radians) / ``+-position_range`` (metres) of its previous value.
    """
    ang = angles.copy()
    rt = np.asarray(root, dtype=np.float64).copy()
    for i in range(P):  # PARTS order is topological (parents first)
        sel = pts[labels == i + 1]
        if len(sel) == 0:
            continue
        base_a, base_r = ang[i].copy(), rt.copy()

        def score(a_i: np.ndarray, r: np.ndarray) -> int:
            a = ang.copy()
            a[i] = a_i
            W, o = model.frames(a, r)
            return ellipsoid_count(sel, W, o, model, i)

        best = score(ang[i], rt)
        ndof = 6 if i == 0 else 3
        for _ in range(rounds):
            for lev in range(levels):
                for d in range(ndof):
                    rng = angle_range if d < 3 else position_range
                    step = rng / 2 ** (lev + 1)
                    for sgn in (-1.0, 1.0):
                        a_i, r = ang[i].copy(), rt.copy()
                        if d < 3:
                            a_i[d] = np.clip(a_i[d] + sgn * step, base_a[d] - rng, base_a[d] + rng)
                        else:
                            r[d - 3] = np.clip(r[d - 3] + sgn * step, base_r[d - 3] - rng, base_r[d - 3] + rng)
                        s = score(a_i, r)
                        if s > best:
                            best, ang[i], rt = s, a_i, r
    return ang, rt


# ------------------------------------------------------------------------------------- articulated
@dataclass(frozen=True)
class FitParams:
    """Weights of the articulated fit (all dimensionless except where noted)."""

    n_iter: int = 5
    cutoff: float = 1.4  # Tukey cut-off of the normalised core distance (last iterations)
    cutoff_start: float = 2.5  # cut-off of the first iteration (wider capture), shrinking
    prior: float = 0.02  # per-joint rotation prior, as a share of the data weight (per rad^2)
    twist_prior: float = 0.2  # extra prior on rotation about the bone axis
    root_prior: float = 0.02  # prior on root translation (per 10 cm)
    anchor_sigma: float = 0.03  # metres
    anchor_weight: float = 0.05  # share of the data weight per anchor
    max_step: float = 0.35  # radians per iteration and joint
    rest_torso: float = 0.05  # spring of the neck and spine joints toward the frame-0 pose
    rest_waist: float | None = None  # the spine joint's spring when it differs from rest_torso
    rest_limb: float = 0.0005  # the same for the limbs (only lifts degeneracies)
    hinge: float = 0.05  # knees and elbows: penalise rotation off the parent's local y axis
    foot_sigma: float = 0.04  # metres: the feet seen below loose clothes (foot anchors)
    foot_weight: float = 0.03
    line_weight: float = 0.03  # the lower legs seen as two blobs: a point on each shin's bone
    inside_weight: float = 0.0  # share of the data weight per centre-line sample outside the hull (tracking; 0.02 helps kimono takes for ~90 frames, hurts the wrists of plain ones)
    reseed_inside_weight: float = 0.02  # the same in whole-body re-seed fits (moving whole chains)
    inside_sigma: float = 0.02  # metres
    inside_chain: bool = False  # the inside term moves the sample's whole chain (whole-body re-seeds)
    head_gain: float = 1.0  # weight of the head's points relative to the others' (the head is never clothed)
    knee_min: float = 0.05  # radians: the knees bend forward only (flexion about the thigh's local y)
    knee_limit: float = 2.0  # weight of the one-sided knee limit (share of the data weight per rad^2)
    torso_guard: float = 0.0  # > 0: hull points this deep in the Body/Waist core are not the arms' (off: 1.0 helps plain takes, not kimono)


@dataclass
class HullLookup:
    """The frame's hull for model-to-data terms: a dense occupancy box and a KD-tree of the
    (coarse) hull points. The body lies inside the hull, so a part of the model outside it is
    certainly misplaced, whatever the clothes."""

    lo: np.ndarray  # world position of the box's voxel (0, 0, 0) centre
    voxel: float
    occupied: np.ndarray  # dense bool box
    tree: cKDTree
    pts: np.ndarray

    @classmethod
    def build(cls, idx: np.ndarray, grid, pts: np.ndarray) -> "HullLookup":
        lo = idx.min(axis=0)
        occ = np.zeros(tuple(idx.max(axis=0) - lo + 1), dtype=bool)
        occ[idx[:, 0] - lo[0], idx[:, 1] - lo[1], idx[:, 2] - lo[2]] = True
        return cls(grid.centres(lo[None])[0], float(grid.voxel), occ, cKDTree(pts), pts)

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
    from scipy import ndimage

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
        sel = np.flatnonzero(pts[:, 2] < z0 + h)
        if len(sel) < min_points:
            return None
        loc = idx[sel] - idx[sel].min(axis=0)
        dense = np.zeros(tuple(loc.max(axis=0) + 1), dtype=bool)
        dense[loc[:, 0], loc[:, 1], loc[:, 2]] = True
        comp, n = ndimage.label(dense)
        if n < 2:
            return None
        c = comp[loc[:, 0], loc[:, 1], loc[:, 2]]
        sizes = np.bincount(c, minlength=n + 1)
        sizes[0] = 0
        big = np.argsort(sizes)[::-1][:2]
        return None if sizes[big[1]] < 0.25 * sizes[big[0]] else (sel, c, big, h)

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


def coarse_points(idx: np.ndarray, pts: np.ndarray, factor: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Block-average the voxels in ``factor``^3 blocks: centroids ``(M, 3)`` and voxel counts ``(M,)``."""
    key = idx // factor
    flat = (key[:, 0] * 4096 + key[:, 1]) * 4096 + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    c = np.stack([np.bincount(inv, weights=pts[:, k]) for k in range(3)], axis=1) / cnt[:, None]
    return c, cnt


def _section_residuals(q: np.ndarray, sec: np.ndarray, start: bool = True, end: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``(N, 3)`` (x = overshoot, y, z) and their derivative ``(N, 3, 3)`` wrt ``q``.

    The overshoot beyond the start / end of the section counts only where ``start`` / ``end``
    (the extremities: head top, hands, feet); elsewhere the neighbouring part takes over."""
    a, b, cy, cz, ry, rz, re, ty, tz, phi, rb = sec
    n = len(q)
    over, dy, dz = shp.section_coords(q, sec)
    c, s = np.cos(phi), np.sin(phi)
    e = np.zeros((n, 3))
    G = np.zeros((n, 3, 3))
    lo, hi = (q[:, 0] < a) & start, (q[:, 0] > b) & end
    e[:, 0] = np.where(lo, (a - q[:, 0]) / re, np.where(hi, (q[:, 0] - b) / rb, 0.0))
    G[:, 0, 0] = np.where(lo, -1.0 / re, np.where(hi, 1.0 / rb, 0.0))
    e[:, 1] = dy / ry
    e[:, 2] = dz / rz
    G[:, 1] = np.array([-ty, c, s]) / ry
    G[:, 2] = np.array([-tz, -s, c]) / rz
    return e, G


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of a (3,) vector with (3,) or (N, 3) vectors (without np.cross's overhead)."""
    b = np.asarray(b)
    x, y, z = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a[1] * z - a[2] * y, a[2] * x - a[0] * z, a[0] * y - a[1] * x], axis=-1)


def apply_update(angles: np.ndarray, root: np.ndarray, W: np.ndarray, t: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply world increments: root translation ``t`` and per-joint world rotations ``delta`` (11, 3)
    about each part's joint (``W`` are the world frames the increments refer to)."""
    R = kin.rotvec_to_matrix(angles)
    E = kin.rotvec_to_matrix(delta)
    new = np.empty_like(R)
    for i in range(P):
        p = kin.PARENT_INDEX[i]
        Wp = np.eye(3) if p < 0 else W[p]
        new[i] = Wp.T @ E[i] @ Wp @ R[i]
    return kin.matrix_to_rotvec(new), root + t


def cores(model: BodyModel, W: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list]:
    """The sections the fit uses, in the world: one core per part plus the extra cores (feet)
    fixed in their part's frame. Returns part index ``(S,)``, frames ``(S, 3, 3)``, origins
    ``(S, 3)``, section parameters ``(S, N)`` and the free-end flags per section."""
    parts, Ws, os_, secs, flags = list(range(P)), list(W), list(o), list(model.core), list(shp.EXTEND)
    for p in range(P):
        if np.isfinite(model.extra_core[p, 0]):
            parts.append(p)
            Ws.append(W[p] @ model.extra_axes[p])
            os_.append(o[p] + W[p] @ model.extra_offset[p])
            secs.append(model.extra_core[p])
            flags.append((True, True))
    return np.array(parts), np.array(Ws), np.array(os_), np.array(secs), flags


def core_distances(pts: np.ndarray, Ws: np.ndarray, os_: np.ndarray, secs: np.ndarray) -> np.ndarray:
    """Normalised capsule distance ``(N, S)`` of points to every section."""
    return np.stack([shp.section_distance(pts, Ws[s], os_[s], secs[s]) for s in range(len(secs))], axis=1)


_ARMS = (2, 3, 4, 5)


def guard_torso(d: np.ndarray, parts: np.ndarray, guard: float) -> np.ndarray:
    """Core distances ``(N, S)`` with the arms' set to infinity for points deeper than ``guard``
    in the Body or Waist core: an arm held against the torso must not swallow torso points."""
    if guard <= 0:
        return d
    tor = np.isin(parts, _TORSO)
    arm = np.isin(parts, _ARMS)
    inside = d[:, tor].min(axis=1) < guard
    if not inside.any():
        return d
    d = d.copy()
    d[np.ix_(inside, arm)] = np.inf
    return d


def assign(pts: np.ndarray, W: np.ndarray, o: np.ndarray, model: BodyModel, guard: float = FitParams.torso_guard) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Part index ``(N,)`` (0-based) of the nearest core, the normalised distance, the core index."""
    parts, Ws, os_, secs, _ = cores(model, W, o)
    d = guard_torso(core_distances(pts, Ws, os_, secs), parts, guard)
    s = np.argmin(d, axis=1)
    return parts[s], d[np.arange(len(pts)), s], s


def calibrate_sections(
    model: BodyModel, pts: np.ndarray, weight: np.ndarray, angles: np.ndarray, root: np.ndarray,
    params: FitParams = FitParams(), n_iter: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Core centres, tilts and cross-section axes that make the frame-0 pose a fixed point of
    the fit; returns the new ``core`` and ``extra_core``.

    The fit pulls each core onto the robustly weighted points assigned to it; at frame 0 the
    weighted centre line (not the median of the labelled voxels) must sit on the section, and
    its cross-section axes on the points' principal axes, or the fit drifts from the first frame
    on (garments hang asymmetrically around the bones)."""
    m = replace(model, core=model.core.copy(), extra_core=model.extra_core.copy())
    W, o = m.frames(angles, root)
    for _ in range(n_iter):
        parts, Ws, os_, secs, flags = cores(m, W, o)
        d = core_distances(pts, Ws, os_, secs)
        sidx = np.argmin(d, axis=1)
        dist = d[np.arange(len(pts)), sidx]
        keep = dist < params.cutoff
        extra = 0
        for k in range(len(secs)):
            sec = secs[k].copy()
            sel = np.flatnonzero(keep & (sidx == k))
            if len(sel) >= 4:
                q = (pts[sel] - os_[k]) @ Ws[k]
                w = weight[sel] * np.clip(1.0 - (dist[sel] / params.cutoff) ** 2, 0.0, None) ** 2
                # cross-section axes along the principal axes of the weighted (y, z) spread
                yz = q[:, 1:] - np.average(q[:, 1:], axis=0, weights=w)
                C = (yz * w[:, None]).T @ yz
                phi = 0.5 * np.arctan2(2 * C[0, 1], C[0, 0] - C[1, 1])
                if abs(phi) > np.pi / 4:  # keep y' nearest y (the radii belong to the axes)
                    phi -= np.sign(phi) * np.pi / 2
                cs, sn = np.cos(phi), np.sin(phi)
                yr = cs * q[:, 1] + sn * q[:, 2]
                zr = -sn * q[:, 1] + cs * q[:, 2]
                # weighted line fit of the section centre along the bone: c(x) = c + t x
                X = np.stack([np.ones(len(q)), q[:, 0]], axis=1)
                A = X.T @ (X * w[:, None]) + 1e-9 * np.eye(2)
                cy, ty = np.linalg.solve(A, X.T @ (w * yr))
                cz, tz = np.linalg.solve(A, X.T @ (w * zr))
                ty, tz = np.clip(ty, -0.6, 0.6), np.clip(tz, -0.6, 0.6)
                sec[[2, 3, 7, 8, 9]] = cy, cz, ty, tz, phi
                # extremities: no point beyond the section's free ends at frame 0
                if flags[k][0]:
                    sec[0] = min(sec[0], q[:, 0].min())
                if flags[k][1]:
                    sec[1] = max(sec[1], q[:, 0].max())
            if k < P:
                m.core[k] = sec
            else:
                while not np.isfinite(model.extra_core[extra, 0]):
                    extra += 1
                m.extra_core[extra] = sec
                extra += 1
    return m.core, m.extra_core


def fit_articulated(
    model: BodyModel,
    pts: np.ndarray,
    weight: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    anchors: np.ndarray | None = None,
    params: FitParams = FitParams(),
    active: np.ndarray | None = None,
    feet: np.ndarray | None = None,
    hull: HullLookup | None = None,
    lines: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Articulated Gauss-Newton fit of the model to (coarse) hull points.

    Parameters
    ----------
    pts, weight : (N, 3), (N,) hull points and their weights (voxel counts).
    angles, root : previous pose (also the prior).
    anchors : (3, 3) observed skin-anchor centroids (NaN rows when not found).
    active : (11,) bool, parts whose joint may move (default all).
    feet : (11, 3) observed centroids of the feet near the floor (NaN rows elsewhere), matched to
        ``model.foot_anchor`` points fixed in the shins' frames.
    hull : the frame's hull; points on the parts' centre lines that fall outside it are pulled
        to the nearest hull point (the body is inside the hull).

    Returns
    -------
    angles, root, info (``assign`` (N,) part indices, ``dist`` (N,) normalised distances).
    """
    ang = np.asarray(angles, dtype=np.float64).copy()
    rt = np.asarray(root, dtype=np.float64).copy()
    acc = np.zeros((P, 3))  # accumulated joint increments since the prior
    acc_t = np.zeros(3)
    # priors and anchors scale with the data the body's cores explained at frame 0 (not with
    # the current hull, which loose garments inflate)
    wtot = float(model.core_weight.sum()) if np.sum(model.core_weight) > 0 else float(weight.sum())
    act = np.ones(P, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    colmask = np.concatenate([[act[0]] * 3, np.repeat(act, 3)])
    for it in range(params.n_iter):
        W, o = model.frames(ang, rt)
        parts, Ws, os_, secs, flags = cores(model, W, o)
        d = guard_torso(core_distances(pts, Ws, os_, secs), parts, params.torso_guard)
        sidx = np.argmin(d, axis=1)
        dist = d[np.arange(len(pts)), sidx]
        frac = min(1.0, it / max(params.n_iter - 2, 1))
        cut = params.cutoff_start + (params.cutoff - params.cutoff_start) * frac
        keep = dist < cut
        H = np.zeros((3 + 3 * P, 3 + 3 * P))
        g = np.zeros(3 + 3 * P)
        for k in range(len(secs)):
            sel = np.flatnonzero(keep & (sidx == k))
            if len(sel) == 0:
                continue
            i, Wk, ok = parts[k], Ws[k], os_[k]
            p = pts[sel]
            v = p - ok
            q = v @ Wk
            e, G = _section_residuals(q, secs[k], *flags[k])
            w = weight[sel] * np.clip(1.0 - (dist[sel] / cut) ** 2, 0.0, None) ** 2
            if i == 0:
                w = w * params.head_gain
            n = len(sel)
            chain = kin.CHAIN[i]
            cols = np.concatenate([np.arange(3)] + [np.arange(3 + 3 * a, 6 + 3 * a) for a in chain])
            # residual row r depends on q through u_r = W G_r: d e_r/dt = -u_r and
            # d e_r/d delta_a = u_r x (p - o_a) = u_r x v + u_r x (o_i - o_a)
            J = np.zeros((n, 3, len(cols)))
            for r in range(3):
                if r == 0:
                    g0 = G[:, 0, 0]
                    if not np.any(g0):
                        continue
                    u = Wk[:, 0]
                    J[:, 0, 0:3] = -g0[:, None] * u
                    cu = _cross(u, v)
                    for c, a in enumerate(chain):
                        J[:, 0, 3 + 3 * c : 6 + 3 * c] = g0[:, None] * (cu + _cross(u, ok - o[a]))
                else:
                    u = Wk @ G[0, r]
                    J[:, r, 0:3] = -u
                    cu = _cross(u, v)
                    for c, a in enumerate(chain):
                        J[:, r, 3 + 3 * c : 6 + 3 * c] = cu + _cross(u, ok - o[a])
            Jr = J.reshape(3 * n, -1)
            Jw = Jr * np.repeat(w, 3)[:, None]
            H[np.ix_(cols, cols)] += Jw.T @ Jr
            g[cols] += Jw.T @ e.reshape(-1)
        # skin anchors. Face: a point fixed on the head sits on the observed centroid. Hands: the
        # hand bends at the wrist, so only the wrist's distance to the hand centroid is kept.
        if anchors is not None:
            wa = params.anchor_weight * wtot / params.anchor_sigma**2
            for k, i in enumerate(ANCHOR_PART):
                obs = anchors[k]
                s = model.skin_offset[i]
                if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(s))):
                    continue
                wrist = kin.PARENT_INDEX[i] >= 0 and i not in set(kin.PARENT_INDEX.tolist())
                if wrist:
                    end = np.array([model.bone_length[i], 0.0, 0.0])
                    x = o[i] + W[i] @ end
                    d0 = float(np.linalg.norm(s - end))
                else:
                    x = o[i] + W[i] @ s
                Ja = np.zeros((3, 3 + 3 * P))
                Ja[:, 0:3] = np.eye(3)
                for a in kin.CHAIN[i]:
                    Ja[:, 3 + 3 * a : 6 + 3 * a] = -kin.skew(x - o[a])
                if wrist:
                    dv = x - obs
                    dn = max(float(np.linalg.norm(dv)), 1e-6)
                    u = dv / dn
                    Jd = u @ Ja
                    H += wa * np.outer(Jd, Jd)
                    g += wa * Jd * (dn - d0)
                else:
                    H += wa * Ja.T @ Ja
                    g += wa * Ja.T @ (x - obs)
        if feet is not None:
            wf = params.foot_weight * wtot / params.foot_sigma**2
            for i in range(P):
                s_ = model.foot_anchor[i]
                if not (np.all(np.isfinite(feet[i])) and np.all(np.isfinite(s_))):
                    continue
                x = o[i] + W[i] @ s_
                Ja = np.zeros((3, 3 + 3 * P))
                Ja[:, 0:3] = np.eye(3)
                for a in kin.CHAIN[i]:
                    Ja[:, 3 + 3 * a : 6 + 3 * a] = -kin.skew(x - o[a])
                H += wf * Ja.T @ Ja
                g += wf * Ja.T @ (x - feet[i])
        if lines is not None and params.line_weight > 0:
            # each observed lower-leg centroid lies on its shin's core centre line (the frame-0
            # centre of its voxels; perpendicular residual)
            wl = params.line_weight * wtot / params.foot_sigma**2
            for i in range(P):
                if not np.all(np.isfinite(lines[i])):
                    continue
                _, _, cy, cz, _, _, _, ty, tz, phi, _ = model.core[i]
                cs, sn = np.cos(phi), np.sin(phi)
                t = float(np.clip((lines[i] - o[i]) @ W[i][:, 0], 0.0, model.bone_length[i]))
                yr, zr = cy + ty * t, cz + tz * t
                x = o[i] + W[i] @ np.array([t, cs * yr - sn * zr, sn * yr + cs * zr])
                u = W[i] @ np.array([1.0, cs * ty - sn * tz, sn * ty + cs * tz])
                u /= np.linalg.norm(u)
                Ja = np.zeros((3, 3 + 3 * P))
                Ja[:, 0:3] = np.eye(3)
                for a in kin.CHAIN[i]:
                    Ja[:, 3 + 3 * a : 6 + 3 * a] = -kin.skew(x - o[a])
                Pp = np.eye(3) - np.outer(u, u)
                Jp = Pp @ Ja
                H += wl * Jp.T @ Jp
                g += wl * Jp.T @ (Pp @ (x - lines[i]))
        if hull is not None and params.inside_weight > 0:
            _add_inside_term(H, g, model, W, o, hull, params.inside_weight * wtot / params.inside_sigma**2, act, params.inside_chain)
        # priors: stay near the previous pose; twist about the bone costs more
        lam = params.prior * wtot
        for a in range(P):
            sl = slice(3 + 3 * a, 6 + 3 * a)
            xa = W[a][:, 0]
            Pa = lam * (np.eye(3) + params.twist_prior / params.prior * np.outer(xa, xa))
            H[sl, sl] += Pa
            g[sl] += Pa @ acc[a]
        # joint springs toward the frame-0 (rest) relative pose: keep neck, spine plausible
        Rrel = kin.rotvec_to_matrix(ang)
        Rrest = kin.rotvec_to_matrix(model.rest_angle)
        dev = kin.matrix_to_rotvec(np.einsum("pij,pkj->pik", Rrel, Rrest))
        for a in range(1, P):
            lr = (params.rest_torso if a in _TORSO else params.rest_limb) * wtot
            if a == 6 and params.rest_waist is not None:
                lr = params.rest_waist * wtot
            sl = slice(3 + 3 * a, 6 + 3 * a)
            H[sl, sl] += lr * np.eye(3)
            g[sl] += lr * (W[kin.PARENT_INDEX[a]] @ dev[a])
            if a in _HINGE and params.hinge > 0:
                Wp = W[kin.PARENT_INDEX[a]]
                lh = params.hinge * wtot
                H[sl, sl] += lh * Wp @ _OFF_HINGE @ Wp.T
                g[sl] += lh * Wp @ (_OFF_HINGE @ dev[a])
            if a in _KNEES and params.knee_limit > 0:
                # one-sided: a knee bent backwards is pushed to the smallest forward bend
                theta = float(ang[a, 1])
                if theta < params.knee_min:
                    y = W[kin.PARENT_INDEX[a]][:, 1]
                    lk = params.knee_limit * wtot
                    H[sl, sl] += lk * np.outer(y, y)
                    g[sl] += lk * y * (theta - params.knee_min)
        lt = params.root_prior * wtot / 0.01
        H[0:3, 0:3] += lt * np.eye(3)
        g[0:3] += lt * acc_t
        H += 1e-9 * wtot * np.eye(len(g))
        idx = np.flatnonzero(colmask)
        step = np.zeros_like(g)
        step[idx] = -np.linalg.solve(H[np.ix_(idx, idx)], g[idx])
        t, delta = step[0:3], step[3:].reshape(P, 3)
        nrm = np.linalg.norm(delta, axis=1)
        delta *= np.minimum(1.0, params.max_step / np.maximum(nrm, 1e-12))[:, None]
        ang, rt = apply_update(ang, rt, W, t, delta)
        acc += delta
        acc_t += t
    W, o = model.frames(ang, rt)
    part, dist, _ = assign(pts, W, o, model, params.torso_guard)
    return ang, rt, {"assign": part, "dist": dist}


def _add_inside_term(H: np.ndarray, g: np.ndarray, model: BodyModel, W: np.ndarray, o: np.ndarray, hull: HullLookup, w: float, act: np.ndarray, chain: bool = False) -> None:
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


#: Limb chains (root part, child part) that can be lost and re-seeded.
LIMBS: tuple[tuple[int, int], ...] = ((2, 3), (4, 5), (7, 8), (9, 10))


def inlier_weight(part: np.ndarray, dist: np.ndarray, weight: np.ndarray, cutoff: float) -> np.ndarray:
    """Weight ``(11,)`` of the points each part explains (normalised core distance < cutoff)."""
    ok = dist < cutoff
    return np.bincount(part[ok], weights=weight[ok], minlength=P)


def _turn_towards(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """World rotation vector turning unit ``x`` onto unit ``d``."""
    ax = np.cross(x, d)
    s, c = np.linalg.norm(ax), float(np.clip(x @ d, -1.0, 1.0))
    if s < 1e-9:
        return np.zeros(3)
    return ax / s * np.arctan2(s, c)


def limb_reach(model: BodyModel, a: int, c: int, cut: float) -> float:
    """Radius about the joint of limb ``(a, c)`` holding every point within normalised distance
    ``cut`` of its cores (and the child's extra core), whatever the limb's angles."""

    def section_reach(sec: np.ndarray) -> float:
        lo, hi, cy, cz, ry, rz, re, ty, tz, _, rb = sec
        x = max(abs(lo) + cut * re, abs(hi) + cut * rb)
        return x + np.hypot(abs(cy) + abs(ty) * x, abs(cz) + abs(tz) * x) + cut * max(ry, rz)

    r = max(section_reach(model.core[a]), model.bone_length[a] + section_reach(model.core[c]))
    if np.isfinite(model.extra_core[c, 0]):
        r = max(r, model.bone_length[a] + np.linalg.norm(model.extra_offset[c]) + section_reach(model.extra_core[c]))
    return float(r)


def reseed_limbs(
    model: BodyModel,
    pts: np.ndarray,
    weight: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    info: dict,
    anchors: np.ndarray | None,
    params: FitParams = FitParams(),
    lost_ratio: float = 0.5,
    gain: float = 1.1,
    feet: np.ndarray | None = None,
    unexplained_ratio: float = 0.3,
    max_fits: int = 4,
    hull: HullLookup | None = None,
    lines: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """Detect limbs whose fit degraded and re-seed them.

    A limb (upper arm + forearm, thigh + shin) is *lost* when one of its parts explains less
    than ``lost_ratio`` of the point weight it explained at frame 0 (``model.core_weight``), when
    hull points nobody explains within the child's reach of its joint weigh more than
    ``unexplained_ratio`` of the child's frame-0 weight (a forearm stuck folded while the arm
    unfolds), or when its hand is seen away from the model's wrist. At most ``max_fits``
    candidate fits are tried per frame (the most deficient limbs first), bounding the cost.
    It is then re-seeded from the points nobody explains within its reach (the direction from
    its joint to their centroid) and from the principal axis of the points currently assigned
    to it (the paper found the PCA of a part's voxels robust), straightened, and re-fitted with
    only that limb free. A candidate is kept when the limb explains ``gain`` times more weight.

    Returns angles, root, info and a ``(11,)`` uint8 mask of the re-seeded parts.
    """
    ang, rt = angles.copy(), root.copy()
    part, dist = info["assign"], info["dist"]
    have = inlier_weight(part, dist, weight, params.cutoff)
    ratio = have / np.maximum(model.core_weight, 1e-9)
    out = np.zeros(P, dtype=np.uint8)
    W, o = model.frames(ang, rt)
    far = {}
    if anchors is not None:  # a hand seen away from the model's wrist also tells a lost arm
        for k, i in enumerate(ANCHOR_PART):
            if np.all(np.isfinite(anchors[k])) and np.all(np.isfinite(model.skin_offset[i])):
                wrist = o[i] + W[i][:, 0] * model.bone_length[i]
                hand = np.linalg.norm(model.skin_offset[i] - np.array([model.bone_length[i], 0, 0]))
                if np.linalg.norm(anchors[k] - wrist) > hand + 0.12:
                    far[int(i)] = anchors[k]
    fits = 0
    order = sorted(LIMBS, key=lambda l: min(ratio[l[0]], ratio[l[1]]))
    cut = max(params.cutoff, params.cutoff_start)
    for a, c in order:
        if fits >= max_fits:
            break
        W, o = model.frames(ang, rt)
        joint, elbow = o[a], o[c]
        # only the points the limb can reach matter to a fit with only the limb free
        sub = np.flatnonzero(np.linalg.norm(pts - joint, axis=1) <= limb_reach(model, a, c, cut))
        reach = model.bone_length[a] + model.section[c, 1]
        near = np.linalg.norm(pts - joint, axis=1) < reach
        free = near & (dist > params.cutoff)
        near_c = np.linalg.norm(pts - elbow, axis=1) < model.section[c, 1]
        free_c = near_c & (dist > params.cutoff)
        unexplained = weight[free_c].sum() > unexplained_ratio * model.core_weight[c]
        if min(ratio[a], ratio[c]) >= lost_ratio and c not in far and not unexplained:
            continue
        cands = []  # (part to turn, direction, straighten the child)
        if c in far:  # try the seen hand first; keep it unless it explains clearly less
            cands.append((a, far[c] - joint, True))
        if weight[free_c].sum() > 0:  # the child alone, toward what nobody explains near it
            cands.append((c, np.average(pts[free_c], axis=0, weights=weight[free_c]) - elbow, False))
        if weight[free].sum() > 0:
            cands.append((a, np.average(pts[free], axis=0, weights=weight[free]) - joint, True))
        mine = near & ((part == a) | (part == c))
        if mine.sum() >= 4:
            q = pts[mine] - np.average(pts[mine], axis=0, weights=weight[mine])
            ev = np.linalg.eigh((q * weight[mine, None]).T @ q)[1][:, -1]
            ctr = np.average(pts[mine], axis=0, weights=weight[mine]) - joint
            cands.append((a, ev if ev @ ctr >= 0 else -ev, True))
        best = ((have[a] + have[c]) * (0.9 / gain if c in far else 1.0), ang, rt, info)
        active = np.zeros(P, dtype=bool)
        active[[a, c]] = True
        for turn, d, straight in cands:
            nd = np.linalg.norm(d)
            if nd < 1e-6 or fits >= max_fits:
                continue
            fits += 1
            delta = np.zeros((P, 3))
            delta[turn] = _turn_towards(W[turn][:, 0], d / nd)
            a2, r2 = apply_update(ang, rt, W, np.zeros(3), delta)
            if straight:
                a2[c] = model.rest_angle[c]
            a2, r2, inf2 = fit_articulated(model, pts[sub], weight[sub], a2, r2, anchors, replace(params, n_iter=4), active=active, feet=feet, hull=hull, lines=lines)
            h2 = inlier_weight(inf2["assign"], inf2["dist"], weight[sub], params.cutoff)
            if h2[a] + h2[c] > gain * best[0]:
                best = (h2[a] + h2[c], a2, r2, inf2)
        if best[1] is not ang:
            _, ang, rt, _ = best
            W, o = model.frames(ang, rt)
            part, dist, _ = assign(pts, W, o, model, params.torso_guard)
            info = {"assign": part, "dist": dist}
            have = inlier_weight(part, dist, weight, params.cutoff)
            out[[a, c]] = 1
    return ang, rt, info, out


def hull_seeds(model: BodyModel, pts: np.ndarray, weight: np.ndarray, angles: np.ndarray, n_yaw: int = 8) -> list[tuple[np.ndarray, np.ndarray]]:
    """Whole-body starting poses from the hull alone: the head top at the top of the trunk (the
    highest points near the hull's vertical axis), the torso upright as at frame 0 and turned
    to ``n_yaw`` headings, the limbs as in ``angles``."""
    c = np.average(pts[:, :2], axis=0, weights=weight)
    near = np.linalg.norm(pts[:, :2] - c, axis=1) < 0.25
    if near.sum() < 4:
        return []
    top = float(pts[near, 2].max())
    cap = near & (pts[:, 2] > top - 0.1)
    # the head's core reaches -a above the head-top joint (the top of the frame-0 head voxels)
    root = np.r_[np.average(pts[cap, :2], axis=0, weights=weight[cap]), top + min(float(model.core[0, 0]), 0.0)]
    R0 = kin.rotvec_to_matrix(model.rest_angle[0])
    out = []
    for k in range(n_yaw):
        a = np.asarray(angles, dtype=np.float64).copy()
        a[0] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(np.array([0.0, 0.0, 2 * np.pi * k / n_yaw])) @ R0)
        a[1], a[6] = model.rest_angle[1], model.rest_angle[6]
        out.append((a, root.copy()))
    return out


def body_lost(model: BodyModel, W: np.ndarray, o: np.ndarray, have: np.ndarray, hull: HullLookup | None, lost_ratio: float = 0.75) -> bool:
    """Whether the body as a whole is lost: its cores explain less than ``lost_ratio`` of their
    frame-0 weight, the head explains less than a third of its own, or the head, body or waist
    centre line lies mostly outside the hull."""
    if have.sum() < lost_ratio * model.core_weight.sum() or have[0] < model.core_weight[0] / 3:
        return True
    return hull is not None and bool(outside_share(model, W, o, hull)[[0, 1, 6]].max() > 0.5)


def _body_score(model: BodyModel, ang: np.ndarray, rt: np.ndarray, info: dict, weight: np.ndarray, params: FitParams, hull: HullLookup | None) -> float:
    """Weight the cores explain, less the frame-0 weight of the parts lying outside the hull."""
    h = inlier_weight(info["assign"], info["dist"], weight, params.cutoff)
    if hull is None:
        return float(h.sum())
    W, o = model.frames(ang, rt)
    return float(h.sum() - (outside_share(model, W, o, hull) * model.core_weight).sum())


def reseed_body(
    model: BodyModel,
    pts: np.ndarray,
    weight: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    info: dict,
    anchors: np.ndarray | None,
    params: FitParams = FitParams(),
    feet: np.ndarray | None = None,
    lost_ratio: float = 0.75,
    n_yaw: int = 8,
    gain: float = 1.1,
    hull: HullLookup | None = None,
    lines: np.ndarray | None = None,
    skin: "Callable[[np.ndarray, np.ndarray], float] | None" = None,
    seed_angles: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict, bool]:
    """Re-seed the whole body when it is lost (:func:`body_lost`): candidates are the pose
    turned about the vertical through the pelvis by ``n_yaw`` angles (a spin the fit did not
    follow) and upright poses seeded from the hull (:func:`hull_seeds`, limbs from
    ``seed_angles``, default ``angles``: pass the pose before the fit), each re-fitted; the
    best (weight explained, less the parts outside the hull, plus ``skin(W, o)``: the share
    of the skin anchors seen where the pose puts them, times a tenth of the frame-0 weight) is
    kept when it scores ``gain`` times better. Returns angles, root, info and whether the body
    was re-seeded."""
    have = inlier_weight(info["assign"], info["dist"], weight, params.cutoff)
    W, o = model.frames(angles, root)
    if not body_lost(model, W, o, have, hull, lost_ratio):
        return angles, root, info, False
    pelvis = o[6] + W[6][:, 0] * model.bone_length[6]
    cands = []
    for k in range(1, n_yaw):
        delta = np.zeros((P, 3))
        delta[0] = np.array([0.0, 0.0, 2 * np.pi * k / n_yaw])
        # turning the root about the pelvis: rotate about the head top, then shift back
        Rz = kin.rotvec_to_matrix(delta[0])
        a2, r2 = apply_update(angles, root, W, np.zeros(3), delta)
        cands.append((a2, pelvis + Rz @ (root - pelvis)))
    cands += hull_seeds(model, pts, weight, angles if seed_angles is None else seed_angles, n_yaw)
    bonus = 0.1 * float(model.core_weight.sum())

    def score(a_, r_, inf_):
        sc = _body_score(model, a_, r_, inf_, weight, params, hull)
        return sc if skin is None else sc + bonus * skin(*model.frames(a_, r_))

    s0 = score(angles, root, info)
    best = (s0 + (gain - 1.0) * abs(s0), angles, root, info)
    for a2, r2 in cands:
        a2, r2, inf2 = fit_articulated(model, pts, weight, a2, r2, None, replace(params, n_iter=4, inside_chain=True, inside_weight=params.reseed_inside_weight), feet=feet, hull=hull, lines=lines)
        s2 = score(a2, r2, inf2)
        if s2 > best[0]:
            best = (s2, a2, r2, inf2)
    if best[1] is angles:
        return angles, root, info, False
    return best[1], best[2], best[3], True
