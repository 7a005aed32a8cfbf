"""Convex solids with exact ray intersection, surface normals and inside tests.

Three shapes cover the body and its garments:

* :class:`Ellipsoid` -- an affine image ``c + M u`` of the unit ball (shear allowed);
* :class:`Capsule` -- the points within ``r`` of the segment ``a``-``b``;
* :class:`Frustum` -- an affine image of the canonical cone ``x^2 + y^2 <= (1 + s z)^2``,
  ``0 <= z <= 1`` (``s > -1``): an elliptic, possibly sheared, truncated cone.

Every shape also carries a ``part`` (a body-part name, or None for a garment), a material and
the rigid frame ``(origin, R)`` of the part it belongs to, so textures move with the body.
Rays start at a camera centre outside every solid; ``intersect`` returns the entry distance
(``inf`` when the ray misses).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

_INF = np.inf


def xt(X: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``X @ A.T`` for tall ``X`` (N, k) without BLAS (tall-skinny BLAS calls thrash threads)."""
    return np.einsum("ij,kj->ik", X, A)


def xv(X: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``X @ v`` for tall ``X`` (N, k) without BLAS."""
    return np.einsum("ij,j->i", X, v)


@dataclass(eq=False)
class Solid:
    """Common fields of a solid.

    Attributes
    ----------
    part : str or None
        Body part the solid belongs to (None for a garment).
    material : object
        Has ``albedo(local_points) -> (N, 3)``.
    origin, R : ndarray
        Rigid frame used for texturing: ``local = (p - origin) @ R``.
    """

    part: str | None = field(default=None, kw_only=True)
    material: Any = field(default=None, kw_only=True)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3), kw_only=True)
    R: np.ndarray = field(default_factory=lambda: np.eye(3), kw_only=True)

    @property
    def garment(self) -> bool:
        return self.part is None

    def local(self, p: np.ndarray) -> np.ndarray:
        """Points ``(N, 3)`` in the texture frame."""
        return xt(p - self.origin, self.R.T)

    def inside(self, X, Y, Z):
        """Whether the points lie in the solid (``implicit <= 1``; Frustum overrides)."""
        return self.implicit(X, Y, Z) <= 1.0


@dataclass(eq=False)
class Ellipsoid(Solid):
    """``{c + M u : |u| <= 1}``."""

    c: np.ndarray = None  # type: ignore[assignment]
    M: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.c = np.asarray(self.c, float)
        self.M = np.asarray(self.M, float)
        self.Minv = np.linalg.inv(self.M)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.linalg.norm(self.M, axis=1)
        return self.c - h, self.c + h

    def support(self, e: np.ndarray) -> np.ndarray:
        """Horizontal extent along unit directions ``e`` (K, 2)."""
        return e @ self.c[:2] + np.linalg.norm(e @ self.M[:2], axis=1)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oo = self.Minv @ (o - self.c)
        dd = xt(d, self.Minv)
        a = np.einsum("ij,ij->i", dd, dd)
        b = xv(dd, oo)
        c = oo @ oo - 1.0
        disc = b * b - a * c
        hit = disc >= 0
        t = np.full(len(d), _INF)
        t[hit] = (-b[hit] - np.sqrt(disc[hit])) / a[hit]
        t[t <= 0] = _INF
        return t

    def normal(self, p: np.ndarray) -> np.ndarray:
        u = xt(p - self.c, self.Minv)
        n = xt(u, self.Minv.T)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def implicit(self, X, Y, Z):
        """``|u|^2`` on broadcast coordinate arrays (inside when <= 1)."""
        dx, dy, dz = X - self.c[0], Y - self.c[1], Z - self.c[2]
        m = self.Minv
        u0 = m[0, 0] * dx + m[0, 1] * dy + m[0, 2] * dz
        u1 = m[1, 0] * dx + m[1, 1] * dy + m[1, 2] * dz
        u2 = m[2, 0] * dx + m[2, 1] * dy + m[2, 2] * dz
        return u0 * u0 + u1 * u1 + u2 * u2


@dataclass(eq=False)
class Capsule(Solid):
    """Points within ``r`` of the segment ``a``-``b``."""

    a: np.ndarray = None  # type: ignore[assignment]
    b: np.ndarray = None  # type: ignore[assignment]
    r: float = 0.05

    def __post_init__(self) -> None:
        self.a = np.asarray(self.a, float)
        self.b = np.asarray(self.b, float)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        return np.minimum(self.a, self.b) - self.r, np.maximum(self.a, self.b) + self.r

    def support(self, e: np.ndarray) -> np.ndarray:
        """Horizontal extent along unit directions ``e`` (K, 2)."""
        return np.maximum(e @ self.a[:2], e @ self.b[:2]) + self.r

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        # Inigo Quilez's ray-capsule intersection (d unit length).
        ba = self.b - self.a
        oa = o - self.a
        baba = ba @ ba
        bard = xv(d, ba)
        baoa = ba @ oa
        rdoa = xv(d, oa)
        oaoa = oa @ oa
        a = baba - bard * bard
        b = baba * rdoa - baoa * bard
        c = baba * oaoa - baoa * baoa - self.r * self.r * baba
        h = b * b - a * c
        t = np.full(len(d), _INF)
        ok = (h >= 0) & (a > 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (-b - np.sqrt(np.where(ok, h, 0.0))) / a
        y = baoa + tc * bard
        body = ok & (y > 0) & (y < baba)
        t[body] = tc[body]
        # the union's entry is the nearest of the lateral entry and the two end balls
        for oc in (oa, o - self.b):
            bb = xv(d, oc)
            hh = bb * bb - (oc @ oc - self.r * self.r)
            tr = np.where(hh >= 0, -bb - np.sqrt(np.maximum(hh, 0.0)), _INF)
            t = np.minimum(t, np.where(tr > 0, tr, _INF))
        t[t <= 0] = _INF
        return t

    def _closest(self, p: np.ndarray) -> np.ndarray:
        ba = self.b - self.a
        s = np.clip(xv(p - self.a, ba) / (ba @ ba), 0.0, 1.0)
        return self.a + s[:, None] * ba

    def normal(self, p: np.ndarray) -> np.ndarray:
        n = p - self._closest(p)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def implicit(self, X, Y, Z):
        """Squared distance to the segment over ``r^2`` (inside when <= 1)."""
        ba = self.b - self.a
        dx, dy, dz = X - self.a[0], Y - self.a[1], Z - self.a[2]
        s = np.clip((dx * ba[0] + dy * ba[1] + dz * ba[2]) / (ba @ ba), 0.0, 1.0)
        ex, ey, ez = dx - s * ba[0], dy - s * ba[1], dz - s * ba[2]
        return (ex * ex + ey * ey + ez * ez) / (self.r * self.r)


@dataclass(eq=False)
class Frustum(Solid):
    """``{c + M q : q_x^2 + q_y^2 <= (1 + s q_z)^2, 0 <= q_z <= 1}``."""

    c: np.ndarray = None  # type: ignore[assignment]
    M: np.ndarray = None  # type: ignore[assignment]
    s: float = 0.0

    def __post_init__(self) -> None:
        self.c = np.asarray(self.c, float)
        self.M = np.asarray(self.M, float)
        if not self.s > -1:
            raise ValueError(f"frustum flare must be > -1, got {self.s}")
        self.Minv = np.linalg.inv(self.M)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.hypot(self.M[:, 0], self.M[:, 1])
        top, bot = self.c, self.c + self.M[:, 2]
        rb = 1.0 + self.s
        return np.minimum(top - h, bot - h * rb), np.maximum(top + h, bot + h * rb)

    def support(self, e: np.ndarray) -> np.ndarray:
        """Horizontal extent along unit directions ``e`` (K, 2)."""
        ext = np.linalg.norm(e @ self.M[:2, :2], axis=1)
        bot = self.c + self.M[:, 2]
        return np.maximum(e @ self.c[:2] + ext, e @ bot[:2] + ext * (1.0 + self.s))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        s = self.s
        oo = self.Minv @ (o - self.c)
        dd = xt(d, self.Minv)
        dx, dy, dz = dd[:, 0], dd[:, 1], dd[:, 2]
        ox, oy, oz = oo
        k0 = 1.0 + s * oz
        A = dx * dx + dy * dy - s * s * dz * dz
        B = 2.0 * (ox * dx + oy * dy - s * dz * k0)
        C = ox * ox + oy * oy - k0 * k0
        best = np.full(len(d), _INF)
        disc = B * B - 4 * A * C
        ok = (disc >= 0) & (np.abs(A) > 1e-14)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            for sign in (-1.0, 1.0):
                t = (-B + sign * sq) / (2 * A)
                z = oz + t * dz
                good = ok & (t > 0) & (z >= 0) & (z <= 1)
                best = np.where(good & (t < best), t, best)
            # caps z = 0 (radius 1) and z = 1 (radius 1 + s)
            for zc, rc in ((0.0, 1.0), (1.0, 1.0 + s)):
                t = (zc - oz) / dz
                x, y = ox + t * dx, oy + t * dy
                good = (np.abs(dz) > 1e-14) & (t > 0) & (x * x + y * y <= rc * rc)
                best = np.where(good & (t < best), t, best)
        return best

    def normal(self, p: np.ndarray) -> np.ndarray:
        q = xt(p - self.c, self.Minv)
        s = self.s
        n = np.column_stack([q[:, 0], q[:, 1], -s * (1 + s * q[:, 2])])
        r = np.hypot(q[:, 0], q[:, 1])
        side = np.abs(r - (1 + s * q[:, 2]))
        bottom = np.abs(q[:, 2] - 1.0) < side
        top = np.abs(q[:, 2]) < side
        n[top] = (0.0, 0.0, -1.0)
        n[bottom] = (0.0, 0.0, 1.0)
        n = xt(n, self.Minv.T)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def _canon(self, X, Y, Z):
        dx, dy, dz = X - self.c[0], Y - self.c[1], Z - self.c[2]
        m = self.Minv
        return (
            m[0, 0] * dx + m[0, 1] * dy + m[0, 2] * dz,
            m[1, 0] * dx + m[1, 1] * dy + m[1, 2] * dz,
            m[2, 0] * dx + m[2, 1] * dy + m[2, 2] * dz,
        )

    def inside(self, X, Y, Z):
        qx, qy, qz = self._canon(X, Y, Z)
        rr = 1.0 + self.s * qz
        return (qz >= 0) & (qz <= 1) & (qx * qx + qy * qy <= rr * rr)
