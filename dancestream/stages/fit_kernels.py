"""Vectorised inner loops of the articulated fit (:mod:`dancestream.stages.fitting`).

They compute exactly what the loops they replace computed, element by element (the same IEEE
operations in the same order; the matrix products are the same calls on the same arrays), so
the fit's results are bit-identical; they only batch the many small numpy calls of those loops.

* :func:`core_distances` — normalised capsule distance of points to every section.
* :func:`add_section_terms` — the Gauss-Newton terms of the points assigned to each section.
"""
from __future__ import annotations

import numpy as np

from dancestream.model import kinematics as kin

P = 11


def _section_frames(pts: np.ndarray, Ws: np.ndarray, os_: np.ndarray) -> np.ndarray:
    """Local coordinates ``(S, N, 3)`` of points ``(N, 3)`` in every section's frame (one
    matrix product per section, as :func:`dancestream.model.shape.section_distance`)."""
    out = np.empty((len(Ws), len(pts), 3))
    for s in range(len(Ws)):
        np.matmul(pts - os_[s], Ws[s], out=out[s])
    return out


def core_distances(pts: np.ndarray, Ws: np.ndarray, os_: np.ndarray, secs: np.ndarray) -> np.ndarray:
    """Normalised capsule distance ``(N, S)`` of points to every section: the values of
    :func:`dancestream.model.shape.section_distance`, all sections at once."""
    pts = np.asarray(pts)
    q = _section_frames(pts, Ws, os_)
    col = lambda j: secs[:, j][:, None]  # noqa: E731 - a section parameter per row
    a, b, cy, cz, ry, rz, re, ty, tz, rb = (col(j) for j in (0, 1, 2, 3, 4, 5, 6, 7, 8, 10))
    # cos/sin of each section's scalar angle, as section_coords takes them
    cs = np.array([[np.cos(p)] for p in secs[:, 9]])
    sn = np.array([[np.sin(p)] for p in secs[:, 9]])
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    over = np.maximum(a - x, 0.0) / re + np.maximum(x - b, 0.0) / rb
    dy = cs * y + sn * z - cy - ty * x
    dz = -sn * y + cs * z - cz - tz * x
    dy, dz = dy / ry, dz / rz
    return np.ascontiguousarray(np.sqrt(dy * dy + dz * dz + over**2).T)


def _cross_rows(U: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross products ``(N, R, 3)`` of rows ``U`` ``(R, 3)`` with vectors ``v`` ``(N, 3)``
    (fitting._cross's formula for each row)."""
    x, y, z = v[:, 0][:, None], v[:, 1][:, None], v[:, 2][:, None]
    return np.stack([U[:, 1] * z - U[:, 2] * y, U[:, 2] * x - U[:, 0] * z, U[:, 0] * y - U[:, 1] * x], axis=-1)


def _cross_small(U: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Cross products ``(R, L, 3)`` of rows ``U`` ``(R, 3)`` with rows ``D`` ``(L, 3)``."""
    u = U[:, None, :]
    x, y, z = D[None, :, 0], D[None, :, 1], D[None, :, 2]
    return np.stack([u[..., 1] * z - u[..., 2] * y, u[..., 2] * x - u[..., 0] * z, u[..., 0] * y - u[..., 1] * x], axis=-1)


def add_section_terms(
    H: np.ndarray, g: np.ndarray, pts: np.ndarray, weight: np.ndarray, dist: np.ndarray, sidx: np.ndarray, keep: np.ndarray,
    cut: float, parts: np.ndarray, Ws: np.ndarray, os_: np.ndarray, secs: np.ndarray, flags: list, o: np.ndarray, head_gain: float,
) -> None:
    """Add to ``H``, ``g`` the Gauss-Newton terms of the points kept (``keep``) for each section
    (``sidx``): residuals of :func:`dancestream.stages.fitting._section_residuals` with their
    derivatives wrt the root translation and the chain's joint rotations, Tukey weights."""
    S = len(secs)
    key = np.where(keep, sidx, S)
    order = np.argsort(key, kind="stable")
    starts = np.searchsorted(key[order], np.arange(S + 1))
    wall = weight * np.clip(1.0 - (dist / cut) ** 2, 0.0, None) ** 2
    for k in range(S):
        sel = order[starts[k] : starts[k + 1]]
        if len(sel) == 0:
            continue
        i, Wk, ok = parts[k], Ws[k], os_[k]
        start, end = flags[k]
        av, bv, cy, cz, ry, rz, re, ty, tz, phi, rb = secs[k]
        v = np.take(pts, sel, axis=0) - ok
        q = v @ Wk
        n = len(sel)
        c, s = np.cos(phi), np.sin(phi)
        x = q[:, 0]
        # residuals (fitting._section_residuals)
        e = np.empty((n, 3))
        lo, hi = (x < av) & start, (x > bv) & end
        e[:, 0] = np.where(lo, (av - x) / re, np.where(hi, (x - bv) / rb, 0.0))
        g0 = np.where(lo, -1.0 / re, np.where(hi, 1.0 / rb, 0.0))
        e[:, 1] = (c * q[:, 1] + s * q[:, 2] - cy - ty * x) / ry
        e[:, 2] = (-s * q[:, 1] + c * q[:, 2] - cz - tz * x) / rz
        w = wall[sel]
        if i == 0:
            w = w * head_gain
        chain = kin.CHAIN[i]
        L = len(chain)
        cols = np.concatenate([np.arange(3)] + [np.arange(3 + 3 * a, 6 + 3 * a) for a in chain])
        D = ok - o[chain]  # (L, 3)
        J = np.zeros((n, 3, 1 + L, 3))
        # rows y, z: u_r = W G_r; d e_r/dt = -u_r, d e_r/d delta_a = u_r x v + u_r x (o_i - o_a)
        U = np.stack([Wk @ (np.array([-ty, c, s]) / ry), Wk @ (np.array([-tz, -s, c]) / rz)])
        J[:, 1:, 0, :] = -U
        J[:, 1:, 1:, :] = _cross_rows(U, v)[:, :, None, :] + _cross_small(U, D)[None]
        if np.any(g0):
            u = Wk[:, 0]
            J[:, 0, 0, :] = -g0[:, None] * u
            J[:, 0, 1:, :] = g0[:, None, None] * (_cross_rows(u[None], v)[:, 0, None, :] + _cross_small(u[None], D)[0][None])
        Jr = J.reshape(3 * n, -1)
        Jw = Jr * np.repeat(w, 3)[:, None]
        H[np.ix_(cols, cols)] += Jw.T @ Jr
        g[cols] += Jw.T @ e.reshape(-1)
