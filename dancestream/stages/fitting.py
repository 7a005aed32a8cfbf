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

from dataclasses import dataclass

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.body import ANCHOR_PART, BodyModel

P = 11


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

    n_iter: int = 6
    cauchy: float = 1.2  # robust scale of the normalised capsule distance
    cutoff: float = 3.0  # voxels further than this (normalised) from every part are ignored
    prior: float = 0.02  # per-joint rotation prior, as a share of the data weight (per rad^2)
    twist_prior: float = 0.2  # extra prior on rotation about the bone axis
    root_prior: float = 0.02  # prior on root translation (per 10 cm)
    anchor_sigma: float = 0.03  # metres
    anchor_weight: float = 0.05  # share of the data weight per anchor
    max_step: float = 0.35  # radians per iteration and joint


def coarse_points(idx: np.ndarray, pts: np.ndarray, factor: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Block-average the voxels in ``factor``^3 blocks: centroids ``(M, 3)`` and voxel counts ``(M,)``."""
    key = idx // factor
    flat = (key[:, 0] * 4096 + key[:, 1]) * 4096 + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    c = np.stack([np.bincount(inv, weights=pts[:, k]) for k in range(3)], axis=1) / cnt[:, None]
    return c, cnt


def _section_residuals(q: np.ndarray, sec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals ``(N, 3)`` (x = overshoot, y, z) and their derivative ``(N, 3, 3)`` wrt ``q``."""
    a, b, cy, cz, ry, rz, re = sec
    n = len(q)
    e = np.zeros((n, 3))
    G = np.zeros((n, 3, 3))
    lo, hi = q[:, 0] < a, q[:, 0] > b
    e[:, 0] = np.where(lo, (a - q[:, 0]) / re, np.where(hi, (q[:, 0] - b) / re, 0.0))
    G[:, 0, 0] = np.where(lo, -1.0 / re, np.where(hi, 1.0 / re, 0.0))
    e[:, 1] = (q[:, 1] - cy) / ry
    e[:, 2] = (q[:, 2] - cz) / rz
    G[:, 1, 1] = 1.0 / ry
    G[:, 2, 2] = 1.0 / rz
    return e, G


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


def assign(pts: np.ndarray, W: np.ndarray, o: np.ndarray, section: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Part index ``(N,)`` (0-based) of the nearest section and the normalised distance."""
    d = np.stack([shp.section_distance(pts, W[i], o[i], section[i]) for i in range(P)], axis=1)
    a = np.argmin(d, axis=1)
    return a, d[np.arange(len(pts)), a]


def fit_articulated(
    model: BodyModel,
    pts: np.ndarray,
    weight: np.ndarray,
    angles: np.ndarray,
    root: np.ndarray,
    anchors: np.ndarray | None = None,
    params: FitParams = FitParams(),
    active: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Articulated Gauss-Newton fit of the model to (coarse) hull points.

    Parameters
    ----------
    pts, weight : (N, 3), (N,) hull points and their weights (voxel counts).
    angles, root : previous pose (also the prior).
    anchors : (3, 3) observed skin-anchor centroids (NaN rows when not found).
    active : (11,) bool, parts whose joint may move (default all).

    Returns
    -------
    angles, root, info (``assign`` (N,) part indices, ``dist`` (N,) normalised distances).
    """
    ang = np.asarray(angles, dtype=np.float64).copy()
    rt = np.asarray(root, dtype=np.float64).copy()
    acc = np.zeros((P, 3))  # accumulated joint increments since the prior
    acc_t = np.zeros(3)
    sec = model.section
    wtot = float(weight.sum())
    act = np.ones(P, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    colmask = np.concatenate([[act[0]] * 3, np.repeat(act, 3)])
    for _ in range(params.n_iter):
        W, o = model.frames(ang, rt)
        part, dist = assign(pts, W, o, sec)
        keep = dist < params.cutoff
        H = np.zeros((3 + 3 * P, 3 + 3 * P))
        g = np.zeros(3 + 3 * P)
        for i in range(P):
            sel = np.flatnonzero(keep & (part == i))
            if len(sel) == 0:
                continue
            p = pts[sel]
            q = (p - o[i]) @ W[i]
            e, G = _section_residuals(q, sec[i])
            w = weight[sel] / (1.0 + (dist[sel] / params.cauchy) ** 2)
            # dq/dt = -W^T ; dq_k/d delta_a = W[:, k] x (p - o_a)
            GW = np.einsum("nkl,ml->nkm", G, W[i])  # (n, 3, 3): rows of G W^T
            chain = kin.CHAIN[i]
            J = np.zeros((len(sel), 3, 3 + 3 * P))
            J[:, :, 0:3] = -GW
            for a in chain:
                v = p - o[a]
                J[:, :, 3 + 3 * a : 6 + 3 * a] = np.cross(GW, v[:, None, :])
            Jw = J * w[:, None, None]
            H += np.einsum("nki,nkj->ij", Jw, J)
            g += np.einsum("nki,nk->i", Jw, e)
        # skin anchors: point x = o_i + W_i s should sit on the observed centroid
        if anchors is not None:
            wa = params.anchor_weight * wtot / params.anchor_sigma**2
            for k, i in enumerate(ANCHOR_PART):
                obs = anchors[k]
                s = model.skin_offset[i]
                if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(s))):
                    continue
                x = o[i] + W[i] @ s
                Ja = np.zeros((3, 3 + 3 * P))
                Ja[:, 0:3] = np.eye(3)
                for a in kin.CHAIN[i]:
                    Ja[:, 3 + 3 * a : 6 + 3 * a] = -kin.skew(x - o[a])
                H += wa * Ja.T @ Ja
                g += wa * Ja.T @ (x - obs)
        # priors: stay near the previous pose; twist about the bone costs more
        lam = params.prior * wtot
        for a in range(P):
            sl = slice(3 + 3 * a, 6 + 3 * a)
            xa = W[a][:, 0]
            Pa = lam * (np.eye(3) + params.twist_prior / params.prior * np.outer(xa, xa))
            H[sl, sl] += Pa
            g[sl] += Pa @ acc[a]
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
    part, dist = assign(pts, W, o, sec)
    return ang, rt, {"assign": part, "dist": dist}
