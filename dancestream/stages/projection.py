"""Fast projection of many world points, numerically the model of ``cv2.projectPoints``.

``cv2.projectPoints`` always computes the Jacobian as well (about 1.7 µs per point), which is far
too slow for millions of voxel centres. The functions here evaluate the same pinhole model with
the 5-coefficient distortion ``(k1, k2, p1, p2, k3)`` in float64 numpy and agree with
:meth:`dancestream.take.calibration.Camera.project` to ~1e-10 px (tested).

Pixel convention used by every stage: pixel ``(row, col)`` covers ``[col - 0.5, col + 0.5)`` x
``[row - 0.5, row + 0.5)``, i.e. ``col = floor(u + 0.5)``, ``row = floor(v + 0.5)``.
"""
from __future__ import annotations

import cv2
import numpy as np

#: flat pixel index given to points outside the image or behind the camera
OUTSIDE = -1


def project_camera_coords(camera, xc: np.ndarray, yc: np.ndarray, zc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(u, v)`` of camera-frame points; NaN behind the camera.

    Parameters
    ----------
    camera : Camera
    xc, yc, zc : ndarray
        Camera-frame coordinates (any equal shapes; float64).
    """
    k1, k2, p1, p2, k3 = (float(d) for d in camera.dist)
    fx, fy, cx, cy = (float(camera.K[a, b]) for a, b in ((0, 0), (1, 1), (0, 2), (1, 2)))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.divide(1.0, zc)
    inv[~(zc > 1e-9)] = np.nan
    x = xc * inv
    y = np.multiply(yc, inv, out=inv)
    if k1 == k2 == p1 == p2 == k3 == 0.0:
        x *= fx
        x += cx
        y *= fy
        y += cy
        return x, y
    # in place, same operation order as OpenCV's projectPoints (for equal rounding)
    x2 = x * x
    y2 = y * y
    r2 = x2 + y2
    radial = r2 * k3
    radial += k2
    radial *= r2
    radial += k1
    radial *= r2
    radial += 1.0
    xy2 = x * y
    xy2 *= 2.0
    xd = x * radial
    t = np.multiply(xy2, p1)
    xd += t
    np.multiply(x2, 2.0, out=t)
    t += r2
    t *= p2
    xd += t
    yd = np.multiply(y, radial, out=radial)
    np.multiply(y2, 2.0, out=t)
    t += r2
    t *= p1
    yd += t
    np.multiply(xy2, p2, out=t)
    yd += t
    xd *= fx
    xd += cx
    yd *= fy
    yd += cy
    return xd, yd


def _rotation(camera) -> np.ndarray:
    # cv2.projectPoints rebuilds R from the Rodrigues vector: use the same matrix.
    return cv2.Rodrigues(camera.rvec)[0]


def project(camera, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (u = column, v = row) of world points ``(N, 3)``; NaN behind."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    R = _rotation(camera)
    pc = pts @ R.T + camera.T
    u, v = project_camera_coords(camera, pc[:, 0], pc[:, 1], pc[:, 2])
    return np.column_stack([u, v])


def pixel_of(camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Flat pixel index ``row * width + col`` (int32) of pixel coordinates, ``OUTSIDE`` if off-image."""
    with np.errstate(invalid="ignore"):
        col = np.floor(u + 0.5)
        row = np.floor(v + 0.5)
        inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    flat = np.full(np.shape(u), OUTSIDE, dtype=np.int32)
    flat[inside] = (row[inside] * camera.width + col[inside]).astype(np.int32)
    return flat
