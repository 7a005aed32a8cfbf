"""Pose estimation: the published ellipsoid-count search, and the articulated fit to the hull.

* :func:`fit_published` — step 2 of the paper: from the head down the tree, each part's joint
  angles (the head also its position) maximise the number of its provisionally labelled voxels
  inside its 2-sigma ellipsoid (eq. 3, 4), searched in a box around the previous values.
* :func:`fit_articulated` — the recovering variant: all parts at once, by a few Gauss-Newton
  (ICP) iterations that pull every part's capsule section onto the hull voxels nearest to it,
  with the previous pose as a prior, the skin anchors as point constraints, and the twist of a
  part fixed by its children (shoulder line, hips) because the whole tree is solved jointly.

The model-to-hull terms are in :mod:`dancestream.stages.hull_terms`, limb and whole-body
re-seeding in :mod:`dancestream.stages.reseed`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.body import ANCHOR_PART, BodyModel
from dancestream.stages import fit_kernels as fk
from dancestream.stages.hull_terms import HullLookup, add_inside_term
from dancestream.stages.torso_yaw import add_yaw_term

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
    foot_gain: float = 1.0  # weight of the points below the frame-0 feet slab (model.slab_top) relative to the others' (bare feet below a robe)
    knee_min: float = 0.05  # radians: the knees bend forward only (flexion about the thigh's local y)
    knee_limit: float = 2.0  # weight of the one-sided knee limit (share of the data weight per rad^2)
    torso_guard: float = 0.0  # > 0: hull points this deep in the Body/Waist core are not the arms' (off: 1.0 helps plain takes, not kimono)
    yaw_weight: float = 0.0  # share of the data weight per yaw_sigma^2 of a measured torso heading's error (torso_yaw; 0: off)
    yaw_sigma: float = 0.1  # radians
    face_scale: float = 0.0  # metres: the face anchor's weight is 1 / (1 + (r / face_scale)^2) for its residual r at the start pose (skin-like cloth touching the face drags its centroid; 0: full weight)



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


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]_x`` of one vector (3,) (``kinematics.skew`` without its
    batch overhead: the fit builds a few hundred per frame)."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _point_jacobian(x: np.ndarray, o: np.ndarray, i: int) -> np.ndarray:
    """Jacobian ``(3, 3 + 3 * 11)`` of a point ``x`` (3,) fixed in part ``i``'s frame with respect to
    the root's translation and the rotations ``delta`` of ``i``'s chain (joints ``o``)."""
    Ja = np.zeros((3, 3 + 3 * P))
    Ja[:, 0:3] = np.eye(3)
    for a in kin.CHAIN[i]:
        Ja[:, 3 + 3 * a : 6 + 3 * a] = -_skew(x - o[a])
    return Ja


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
    return fk.core_distances(pts, Ws, os_, secs)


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


def foot_weighted(model: BodyModel, pts: np.ndarray, weight: np.ndarray, gain: float) -> np.ndarray:
    """Point weights ``(N,)`` of the fit: ``weight`` times ``gain`` for the points below the
    frame-0 feet slab (the highest ``model.slab_top``; the floor does not move), where a robe
    leaves the feet and lower shins bare; ``weight`` itself when ``gain`` is 1 or the model has
    no slab."""
    top = model.slab_top[np.isfinite(model.slab_top)]
    if gain == 1.0 or len(top) == 0:
        return weight
    return np.where(pts[:, 2] < float(top.max()), weight * gain, weight)


def face_pull(residual: float, scale: float) -> float:
    """Weight ``1 / (1 + (residual / scale)^2)`` of the face anchor, from its residual at the
    fit's start pose (the prediction; fixed over the iterations: re-weighted at every iteration
    the anchor would still win wherever the hull's points hardly resist, as in a robe); 1 when
    ``scale`` is 0.

    Under a robe, skin-coloured stripes touching the collar split from or merge with the face
    region and shift its centroid sideways by up to ~9 cm from frame to frame; a full-weight
    anchor drags the head (and the chest below it) after it. The weighted anchor still pulls a
    pose a few centimetres off onto the face but lets a centroid far from the prediction fade."""
    if scale <= 0:
        return 1.0
    return 1.0 / (1.0 + (residual / scale) ** 2)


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
    yaw: np.ndarray | None = None,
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
    yaw : (11,) measured headings of the shoulder and hip lines (NaN: none;
        :func:`dancestream.stages.torso_yaw.torso_yaws`), weighted by ``params.yaw_weight``.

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
    wfit = foot_weighted(model, pts, weight, params.foot_gain)
    face_w = 1.0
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
        fk.add_section_terms(H, g, pts, wfit, dist, sidx, keep, cut, parts, Ws, os_, secs, flags, o, params.head_gain)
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
                Ja = _point_jacobian(x, o, i)
                if wrist:
                    dv = x - obs
                    dn = max(float(np.linalg.norm(dv)), 1e-6)
                    u = dv / dn
                    Jd = u @ Ja
                    H += wa * np.outer(Jd, Jd)
                    g += wa * Jd * (dn - d0)
                else:
                    if it == 0:  # the face's weight from the start pose's residual (the prediction)
                        face_w = face_pull(float(np.linalg.norm(x - obs)), params.face_scale)
                    H += wa * face_w * Ja.T @ Ja
                    g += wa * face_w * Ja.T @ (x - obs)
        if feet is not None:
            wf = params.foot_weight * wtot / params.foot_sigma**2
            for i in range(P):
                s_ = model.foot_anchor[i]
                if not (np.all(np.isfinite(feet[i])) and np.all(np.isfinite(s_))):
                    continue
                x = o[i] + W[i] @ s_
                Ja = _point_jacobian(x, o, i)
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
                Ja = _point_jacobian(x, o, i)
                Pp = np.eye(3) - np.outer(u, u)
                Jp = Pp @ Ja
                H += wl * Jp.T @ Jp
                g += wl * Jp.T @ (Pp @ (x - lines[i]))
        if hull is not None and params.inside_weight > 0:
            add_inside_term(H, g, model, W, o, hull, params.inside_weight * wtot / params.inside_sigma**2, act, params.inside_chain)
        if yaw is not None and params.yaw_weight > 0:
            add_yaw_term(H, g, o, yaw, params.yaw_weight * wtot / params.yaw_sigma**2)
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
