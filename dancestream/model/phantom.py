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


SKIN_RGB = (224, 172, 140)
CLOTH_RGB = (50, 70, 170)


def hand_extension(joints: np.ndarray, length: float = 0.08) -> np.ndarray:
    """Joints with the wrists moved ``length`` further along the forearms (the hand's capsule)."""
    j = np.array(joints, dtype=np.float64)
    for e, w in (("r_elbow", "r_wrist"), ("l_elbow", "l_wrist")):
        a, b = j[JOINTS.index(e)], j[JOINTS.index(w)]
        j[JOINTS.index(w)] = b + length * (b - a) / np.linalg.norm(b - a)
    return j


def phantom_frame(grid, joints: np.ndarray, dilate: int = 2) -> dict[str, np.ndarray]:
    """One frame of a capsule body: true labels, a hull (truth dilated by ``dilate`` voxels),
    surface voxels and flat colours (skin on the face and hands, cloth elsewhere)."""
    from scipy import ndimage

    truth = capsule_volume(grid, hand_extension(joints))
    occ = truth > 0
    if dilate:
        occ = ndimage.binary_dilation(occ, iterations=dilate)
    surface = occ & ~ndimage.binary_erosion(occ)
    ii = np.argwhere(surface)
    pts = grid.centres(ii)
    near = capsule_labels(pts, hand_extension(joints), {k: v + (dilate + 1) * grid.voxel for k, v in RADIUS.items()})
    rgb = np.zeros(grid.shape + (3,), dtype=np.uint8)
    col = np.tile(np.array(CLOTH_RGB, dtype=np.uint8), (len(ii), 1))
    # face: front half of the head; hands: beyond the wrist
    ht, nk = joints[JOINTS.index("head_top")], joints[JOINTS.index("neck")]
    lat = joints[JOINTS.index("l_shoulder")] - joints[JOINTS.index("r_shoulder")]
    fwd = np.cross(lat, ht - nk)
    fwd /= np.linalg.norm(fwd)
    face = (near == PARTS.index("Head") + 1) & (((pts - 0.5 * (ht + nk)) @ fwd) > 0.01)
    col[face] = SKIN_RGB
    for e, w, p in (("r_elbow", "r_wrist", "R-ForeArm"), ("l_elbow", "l_wrist", "L-ForeArm")):
        a, b = joints[JOINTS.index(e)], joints[JOINTS.index(w)]
        u = (b - a) / np.linalg.norm(b - a)
        hand = (near == PARTS.index(p) + 1) & (((pts - b) @ u) > 0.0)
        col[hand] = SKIN_RGB
    rgb[ii[:, 0], ii[:, 1], ii[:, 2]] = col
    return {"hull/occupancy": occ, "colour/rgb": rgb, "colour/surface": surface, "truth": truth}


def phantom_motion(n_frames: int, seed: int = 0, fps: float = 30.0, amplitude: float = 1.0) -> np.ndarray:
    """Joints ``(T, 16, 3)`` of a capsule body moving smoothly from a T-pose (arms, legs, twist, walk)."""
    from dancestream.model import kinematics as kin

    rng = np.random.default_rng(seed)
    j0 = tpose_joints(yaw=float(rng.uniform(-np.pi, np.pi)))
    W, o = kin.frames_from_joints(j0)
    r0, J = kin.pose_from_frames(W, o)
    L = kin.bone_lengths(j0)
    amp = {"Head": 0.2, "Body": 0.25, "R-UpperArm": 0.9, "R-ForeArm": 0.9, "L-UpperArm": 0.9, "L-ForeArm": 0.9,
           "Waist": 0.15, "R-Thigh": 0.5, "R-Shin": 0.6, "L-Thigh": 0.5, "L-Shin": 0.6}
    freq = rng.uniform(0.2, 0.5, size=(len(PARTS), 3))
    phase = rng.uniform(0, 2 * np.pi, size=(len(PARTS), 3))
    t = np.arange(n_frames) / fps
    out = np.zeros((n_frames, len(JOINTS), 3))
    vel = rng.normal(size=2) * 0.1
    for f in range(n_frames):
        ang = r0.copy()
        for i, p in enumerate(PARTS):
            d = amplitude * amp[p] * np.sin(2 * np.pi * freq[i] * t[f] + phase[i]) - amplitude * amp[p] * np.sin(phase[i])
            if p in ("R-Shin", "L-Shin", "R-ForeArm", "L-ForeArm"):
                d = d * np.array([0.2, 0.2, 1.0])
            ang[i] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(r0[i]) @ kin.rotvec_to_matrix(d))
        root = o[0] + np.array([vel[0] * t[f], vel[1] * t[f], 0.0])
        out[f] = kin.pose_joints(ang, root, J, L)
        out[f, :, 2] -= min(out[f, :, 2].min() - 0.06, 0.0)  # keep the feet above the floor
    return out
