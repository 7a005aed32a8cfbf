"""A simple capsule body on the skeleton, for unit tests of labelling and fitting."""
from __future__ import annotations

import numpy as np

from dancestream.model.kinematics import BONE_END, BONE_ORIGIN
from dancestream.model.skeleton import JOINTS, PARTS

#: Capsule radius of each part (metres, for a 1.7 m body).
RADIUS: dict[str, float] = {
    "Head": 0.085, "Body": 0.13, "R-UpperArm": 0.045, "R-ForeArm": 0.038, "L-UpperArm": 0.045,
    "L-ForeArm": 0.038, "Waist": 0.12, "R-Thigh": 0.075, "R-Shin": 0.05, "L-Thigh": 0.075, "L-Shin": 0.05,
}


def tpose_joints(height: float = 1.7, centre: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """Joints ``(16, 3)`` of a T-pose facing +y (rotated by ``yaw`` about z), feet on the floor."""
    s = height / 1.7
    j = {
        "head_top": (0, 0, 1.70), "neck": (0, 0, 1.48), "spine": (0, 0, 1.20), "pelvis": (0, 0, 0.95),
        "r_shoulder": (0.18, 0, 1.42), "r_elbow": (0.46, 0, 1.42), "r_wrist": (0.72, 0, 1.42),
        "l_shoulder": (-0.18, 0, 1.42), "l_elbow": (-0.46, 0, 1.42), "l_wrist": (-0.72, 0, 1.42),
        "r_hip": (0.09, 0, 0.92), "r_knee": (0.09, 0, 0.50), "r_ankle": (0.09, 0, 0.08),
        "l_hip": (-0.09, 0, 0.92), "l_knee": (-0.09, 0, 0.50), "l_ankle": (-0.09, 0, 0.08),
    }
    a = np.array([j[n] for n in JOINTS], dtype=np.float64) * s
    c, si = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]])
    a = a @ Rz.T
    a[:, :2] += np.asarray(centre)
    return a


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points ``(N, 3)`` to the segment ``a``-``b``."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def capsule_labels(points: np.ndarray, joints: np.ndarray, radius: dict[str, float] | None = None) -> np.ndarray:
    """Label ``(N,)`` of each point: the part whose capsule surface is nearest (0 when outside all)."""
    r = RADIUS if radius is None else radius
    d = np.stack(
        [segment_distance(points, joints[BONE_ORIGIN[i]], joints[BONE_END[i]]) - r[p] for i, p in enumerate(PARTS)], 1
    )
    lab = np.argmin(d, axis=1) + 1
    lab[d.min(axis=1) > 0] = 0
    return lab.astype(np.uint8)


def capsule_volume(grid, joints: np.ndarray, radius: dict[str, float] | None = None) -> np.ndarray:
    """Dense ``grid.shape`` uint8 true labels of the capsule body (computed on its bounding box)."""
    r = RADIUS if radius is None else radius
    m = max(r.values()) + grid.voxel
    lo = np.maximum(grid.index(joints.min(axis=0) - m), 0)
    hi = np.minimum(grid.index(joints.max(axis=0) + m) + 1, grid.shape)
    ii = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    lab = capsule_labels(grid.centres(ii), joints, r)
    out = np.zeros(grid.shape, dtype=np.uint8)
    out[ii[:, 0], ii[:, 1], ii[:, 2]] = lab
    return out
