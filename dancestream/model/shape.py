"""Shape statistics of the parts (METHOD eq. 2-5) and the capsule distance used for labelling.

A part's *shape* is the spatial distribution of its voxels: centroid ``g``, axis rotation ``T``
(columns = principal axes) and per-axis variances ``V``, stored in the part's own frame. In the
world: ``g_W = o + W g``, ``R(tau_W) = W T`` and ``K = R(tau_W) diag(V) R(tau_W)^T``.

A part's *section* is a capsule-like description in its local frame used to label voxels:
along-bone extent ``[a, b]``, cross-section centre ``(cy + ty x, cz + tz x)`` (a line that may
tilt from the bone), cross-section axes turned by ``phi`` about x, radii ``(ry, rz)`` on them and
end radii ``re`` (start) and ``rb`` (end) for the overshoot beyond ``[a, b]``. The normalised distance of a
point is 1 on the part's nominal surface.
"""
from __future__ import annotations

import numpy as np

#: Section parameters per part: a, b, cy, cz, ry, rz, re, ty, tz, phi, rb.
N_SECTION = 11


def section_coords(q: np.ndarray, section: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Overshoot along the bone, normalised by the end radii, and the offsets ``(dy, dz)`` from
    the section centre, on the section's cross-section axes (metres), of local points ``q``."""
    a, b, cy, cz, ry, rz, re, ty, tz, phi, rb = section
    c, s = np.cos(phi), np.sin(phi)
    x = q[:, 0]
    over = np.maximum(a - x, 0.0) / re + np.maximum(x - b, 0.0) / rb
    dy = c * q[:, 1] + s * q[:, 2] - cy - ty * x
    dz = -s * q[:, 1] + c * q[:, 2] - cz - tz * x
    return over, dy, dz

from dancestream.model.kinematics import PARENT_INDEX as _PI  # noqa: E402

#: Whether each part's section extends beyond its bone at the start (root) / end (leaves).
EXTEND: list[tuple[bool, bool]] = [(bool(_PI[i] < 0), bool(i not in set(_PI.tolist()))) for i in range(len(_PI))]


def pca_shape(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (2): centroid ``(3,)``, axes ``(3, 3)`` (columns, descending variance, right-handed)
    and variances ``(3,)`` of a point set ``(N, 3)``."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        raise ValueError(f"a part needs at least 4 voxels for its shape, got {len(p)}")
    g = p.mean(axis=0)
    c = np.cov((p - g).T)
    v, e = np.linalg.eigh(c)
    order = np.argsort(v)[::-1]
    v, e = v[order], e[:, order]
    for k in range(3):  # deterministic signs: largest component positive
        if e[np.argmax(np.abs(e[:, k])), k] < 0:
            e[:, k] = -e[:, k]
    if np.linalg.det(e) < 0:
        e[:, 2] = -e[:, 2]
    return g, e, np.maximum(v, 1e-8)


def shape_to_local(g_w: np.ndarray, axes_w: np.ndarray, W: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World centroid/axes of one part to its local frame (eq. 2)."""
    return W.T @ (g_w - o), W.T @ axes_w


def world_ellipsoids(
    W: np.ndarray, o: np.ndarray, centroid: np.ndarray, axes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World centroids ``(P, 3)`` and world axes ``(P, 3, 3)`` of all parts."""
    g_w = o + np.einsum("pij,pj->pi", W, centroid)
    R_w = np.einsum("pij,pjk->pik", W, axes)
    return g_w, R_w


def covariance(R_w: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Eq. (4): ``K = R diag(V) R^T`` for each part ``(P, 3, 3)``."""
    return np.einsum("pij,pj,pkj->pik", R_w, variance, R_w)


def mahalanobis(points: np.ndarray, g_w: np.ndarray, R_w: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Eq. (5): squared Mahalanobis distance of points ``(N, 3)`` to one part's ellipsoid."""
    u = (np.asarray(points) - g_w) @ R_w
    return (u * u / variance).sum(axis=1)


def inside_ellipsoid(points: np.ndarray, g_w: np.ndarray, R_w: np.ndarray, variance: np.ndarray, k: float = 2.0) -> np.ndarray:
    """Eq. (3): points inside the ellipsoid with radii ``k`` sigma."""
    return mahalanobis(points, g_w, R_w, variance) <= k * k


def section_distance(points: np.ndarray, W: np.ndarray, o: np.ndarray, section: np.ndarray) -> np.ndarray:
    """Normalised capsule distance of points ``(N, 3)`` to one part (1 = nominal surface)."""
    q = (np.asarray(points) - o) @ W
    over, dy, dz = section_coords(q, section)
    ry, rz = section[4], section[5]
    dy, dz = dy / ry, dz / rz
    return np.sqrt(dy * dy + dz * dz + over**2)


def section_key(points: np.ndarray, W: np.ndarray, o: np.ndarray, section: np.ndarray) -> np.ndarray:
    """Labelling key of points for one part (smaller wins), as a person would label a body:
    parts whose section contains the point come first, then parts whose bone the point projects
    onto, then the distance to the bone (metres)."""
    q = (np.asarray(points) - o) @ W
    over, dy, dz = section_coords(q, section)
    ry, rz = section[4], section[5]
    dn = (dy / ry) ** 2 + (dz / rz) ** 2 + over**2
    return 10.0 * (dn > 1.0) + 1.0 * (over > 0) + np.sqrt(dy * dy + dz * dz)


def fit_section(
    q: np.ndarray, length: float, extend_start: bool = False, extend_end: bool = False, pct: float = 98.0
) -> np.ndarray:
    """Section parameters from a part's voxels ``q`` in its local frame ``(N, 3)``.

    The extent is the bone ``[0, length]``, stretched to the voxels' 1st/99th percentile at the
    start (root part) or the end (leaf parts: hands and feet) when asked; the radii are the
    ``pct`` percentile of the voxels' distance from the section centre on each axis.
    """
    a, b = np.percentile(q[:, 0], [1.0, 99.0])
    a = min(a, 0.0) if extend_start else 0.0
    b = max(b, length) if extend_end else length
    cy, cz = np.median(q[:, 1]), np.median(q[:, 2])
    ry = max(np.percentile(np.abs(q[:, 1] - cy), pct), 0.02)
    rz = max(np.percentile(np.abs(q[:, 2] - cz), pct), 0.02)
    re = 0.5 * (ry + rz)
    return np.array([a, b, cy, cz, ry, rz, re, 0.0, 0.0, 0.0, re])
