"""Pinhole cameras with OpenCV lens distortion, and the EasyMocap calibration files.

Convention (EasyMocap / ZJU-MoCap): ``x_cam = R @ X_world + T``, pixels from ``K`` and the
5-coefficient distortion ``(k1, k2, p1, p2, k3)``; projection goes through ``cv2.projectPoints``.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from dancestream.errors import TakeError

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated static camera.

    Parameters
    ----------
    name : str
        Plain camera name (no path separators).
    K : (3, 3) ndarray
        Intrinsic matrix.
    dist : (5,) ndarray
        Distortion ``k1, k2, p1, p2, k3``.
    R : (3, 3) ndarray
        World-to-camera rotation.
    T : (3,) ndarray
        World-to-camera translation (metres).
    width, height : int
        Image size in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    T: np.ndarray
    width: int = 320
    height: int = 240
    rvec: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=np.float64).reshape(-1)[:5])
        if self.dist.size < 5:
            object.__setattr__(self, "dist", np.pad(self.dist, (0, 5 - self.dist.size)))
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "T", np.asarray(self.T, dtype=np.float64).reshape(3))
        object.__setattr__(self, "rvec", cv2.Rodrigues(self.R)[0].reshape(3))

    @property
    def centre(self) -> np.ndarray:
        """Optical centre in world coordinates."""
        return -self.R.T @ self.T

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` to camera coordinates ``(N, 3)``."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.T

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(N, 2)`` (x = column, y = row) of world points ``(N, 3)``.

        Points behind the camera get NaN.
        """
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if len(pts) == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(pts, self.rvec, self.T, self.K, self.dist)
        uv = uv.reshape(-1, 2)
        z = self.to_camera(pts)[:, 2]
        uv[z <= 1e-9] = np.nan
        return uv

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit world directions ``(N, 3)`` of the rays through pixel coordinates ``(N, 2)``."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            norm = cv2.undistortPointsIter(px, self.K, self.dist, None, None, crit)
        else:  # OpenCV 5: undistortPoints takes the criteria
            norm = cv2.undistortPoints(px, self.K, self.dist, None, None, None, crit)
        norm = norm.reshape(-1, 2)
        # R^T applied to rows; einsum avoids OpenBLAS thread contention on tall (N, 3) products
        d = np.einsum("ni,ij->nj", np.column_stack([norm, np.ones(len(norm))]), self.R)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def as_dict(self) -> dict[str, np.ndarray]:
        return {"K": self.K, "dist": self.dist, "R": self.R, "T": self.T}


def look_at(name: str, eye, target, fx: float, width: int = 320, height: int = 240, dist=None, up=(0, 0, 1)) -> Camera:
    """A camera at ``eye`` looking at ``target`` with focal length ``fx`` pixels (square pixels)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])
    return Camera(name, K, np.zeros(5) if dist is None else dist, R, -R @ eye, width, height)


# --------------------------------------------------------------------------- file I/O


def check_name(name: str, source: str) -> str:
    """Refuse camera names that are not plain (path separators, '..', empty)."""
    if not name or name in {".", ".."} or not _NAME.match(name):
        raise TakeError(f"{source}: camera name {name!r} is not a plain name (letters, digits, '_', '-', '.')")
    return name


def _names(fs: cv2.FileStorage, path: Path) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise TakeError(f"{path}: no 'names' list")
    names = [node.at(i).string() for i in range(node.size())]
    return [check_name(n, str(path)) for n in names if n and n.lower() != "none"]


def _mat(fs: cv2.FileStorage, key: str, path: Path, shape: tuple[int, ...] | None, required: bool = True):
    node = fs.getNode(key)
    if node.empty():
        if required:
            raise TakeError(f"{path}: missing {key}")
        return None
    m = node.mat()
    if m is None:
        raise TakeError(f"{path}: {key} is not a matrix")
    m = np.asarray(m, dtype=np.float64)
    if shape is not None and m.size != int(np.prod(shape)):
        raise TakeError(f"{path}: {key} has {m.size} values, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(m)):
        raise TakeError(f"{path}: {key} has NaN or infinite values")
    return m if shape is None else m.reshape(shape)


def _open(path: Path) -> cv2.FileStorage:
    if not path.is_file():
        raise TakeError(f"{path}: calibration file missing")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:  # pragma: no cover - message depends on OpenCV
        raise TakeError(f"{path}: unreadable calibration file ({str(e).splitlines()[0]})") from None
    if not fs.isOpened():
        raise TakeError(f"{path}: unreadable calibration file")
    return fs


def _check_rotation(R: np.ndarray, what: str) -> np.ndarray:
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-4)):
        raise TakeError(f"{what} is not a rotation (not orthonormal with determinant 1)")
    return R


def read_calibration(take: Path, sizes: dict[str, tuple[int, int]] | None = None) -> list[Camera]:
    """Read ``intri.yml`` and ``extri.yml`` of a take.

    Parameters
    ----------
    take : Path
        The take folder.
    sizes : dict, optional
        ``name -> (width, height)`` image sizes; 320x240 when absent.

    Returns
    -------
    list of Camera
        In the order of ``intri.yml``'s names.
    """
    take = Path(take)
    ipath, epath = take / "intri.yml", take / "extri.yml"
    fi, fe = _open(ipath), _open(epath)
    names = _names(fi, ipath)
    if not names:
        raise TakeError(f"{ipath}: no cameras in 'names'")
    if len(set(names)) != len(names):
        raise TakeError(f"{ipath}: duplicate camera names")
    enames = set(_names(fe, epath))
    cams = []
    for n in names:
        if n not in enames:
            raise TakeError(f"{epath}: camera {n} of intri.yml is missing")
        K = _mat(fi, f"K_{n}", ipath, (3, 3))
        dist = _mat(fi, f"dist_{n}", ipath, None, required=False)
        if dist is None:
            dist = _mat(fi, f"D_{n}", ipath, None, required=False)
        dist = np.zeros(5) if dist is None else dist.reshape(-1)
        if dist.size not in (4, 5, 8, 12, 14):
            raise TakeError(f"{ipath}: dist_{n} has {dist.size} values")
        dist = dist[:5] if dist.size >= 5 else np.pad(dist, (0, 5 - dist.size))
        if K[2, 2] == 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise TakeError(f"{ipath}: K_{n} is not a camera matrix")
        rraw = _mat(fe, f"R_{n}", epath, None, required=False)
        Rot = _mat(fe, f"Rot_{n}", epath, (3, 3), required=False)
        T = _mat(fe, f"T_{n}", epath, (3,))
        if rraw is None and Rot is None:
            raise TakeError(f"{epath}: missing R_{n}")
        if Rot is not None:
            _check_rotation(Rot, f"{epath}: Rot_{n}")
        if rraw is not None and rraw.size == 9:  # some writers store R_ as a matrix
            R = _check_rotation(rraw.reshape(3, 3), f"{epath}: R_{n}")
        elif rraw is not None and rraw.size == 3:
            R = cv2.Rodrigues(rraw.reshape(3, 1))[0]
        elif rraw is not None:
            raise TakeError(f"{epath}: R_{n} has {rraw.size} values, expected 3 (Rodrigues) or 9")
        else:
            R = Rot
        if Rot is not None and not np.allclose(R, Rot, atol=1e-4):
            raise TakeError(f"{epath}: Rot_{n} disagrees with R_{n} (Rodrigues)")
        w, h = (sizes or {}).get(n, (320, 240))
        cams.append(Camera(n, K, dist, R, T, w, h))
    return cams


def write_calibration(take: Path, cameras: list[Camera]) -> None:
    """Write ``intri.yml`` and ``extri.yml`` in the EasyMocap layout."""
    take = Path(take)
    take.mkdir(parents=True, exist_ok=True)
    fi = cv2.FileStorage(str(take / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    fe = cv2.FileStorage(str(take / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    for fs in (fi, fe):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for c in cameras:
            fs.write("", c.name)
        fs.endWriteStruct()
    for c in cameras:
        fi.write(f"K_{c.name}", c.K)
        fi.write(f"dist_{c.name}", c.dist.reshape(1, 5))
        fe.write(f"R_{c.name}", c.rvec.reshape(3, 1))
        fe.write(f"Rot_{c.name}", c.R)
        fe.write(f"T_{c.name}", c.T.reshape(3, 1))
    fi.release()
    fe.release()
