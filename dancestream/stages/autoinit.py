"""Frame-0 joints without any input (``init="auto"``): from the T-pose hull and its skin colours.

Measured on the hull: the head top (highest voxels), the floor (lowest voxels), the arm span
direction (principal axis of the widest slice at shoulder height), the finger tips (extremes
along it), the torso axis (centroid of the chest slices) and the lower shins (slices just above
the feet). Front and back come from the feet (they point forward) and the face (skin on the
front of the head). The joints between are placed with standard adult proportions scaled to
the measured height.
"""
from __future__ import annotations

import numpy as np

from dancestream.errors import DanceError
from dancestream.model.skeleton import JOINTS

#: Standard proportions (fractions of a 1.71 m body; the synthetic dancers use the same adult
#: measures, varied per seed by a few per cent).
HEIGHT = 1.71
HEAD_LEN, BODY_LEN, WAIST_LEN = 0.24, 0.32, 0.20
SHOULDER_DX, SHOULDER_DZ = 0.18, -0.04
UPPER_ARM, FOREARM, HAND = 0.29, 0.25, 0.18
HIP_DX, HIP_DZ = 0.09, -0.05
THIGH, SHIN, ANKLE_H = 0.41, 0.41, 0.08
PELVIS_H = ANKLE_H + SHIN + THIGH - HIP_DZ
#: A standing person's hip-ankle distance as a share of the leg's length: the knees are a few
#: degrees bent (4 degrees here), not locked straight.
STANDING_REACH = 0.997


def _slice(pts: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return pts[(pts[:, 2] >= lo) & (pts[:, 2] < hi)]


def _clipped(tip_idx: np.ndarray, grid) -> bool:
    """Whether voxels ``(N, 3)`` of a finger tip touch the side of the grid (index 0, or the
    last index when ``grid`` is known): the hand then reaches out of the capture volume."""
    if len(tip_idx) == 0:
        return False
    lo = np.any(tip_idx[:, :2] <= 0)
    hi = grid is not None and bool(np.any(tip_idx[:, :2] >= np.array(grid.shape[:2]) - 1))
    return bool(lo or hi)


def auto_joints(idx: np.ndarray, pts: np.ndarray, regions=None, grid=None) -> np.ndarray:
    """Joints ``(16, 3)`` of a T-pose from its hull voxels ``pts`` ``(N, 3)`` (metres, z up).

    ``idx`` ``(N, 3)``: the voxels' grid indices. ``regions``
    (:class:`dancestream.stages.skin.SkinRegions`) break a tie on front/back when the feet do not
    show it. ``grid``: when given, a hand reaching past the grid's side is recognised and its
    wrist placed from the arm's proportions instead of from the (cut) finger tip.
    """
    if len(pts) < 500:
        raise DanceError(f"init='auto': the frame-0 hull has only {len(pts)} voxels")
    up = np.array([0.0, 0.0, 1.0])
    z0, z1 = float(pts[:, 2].min()), float(pts[:, 2].max())
    H = z1 - z0
    s = H / HEIGHT
    top = _slice(pts, z1 - 0.03 * s, z1 + 1.0)
    head_top = np.r_[top[:, :2].mean(axis=0), z1]
    # arm span: the widest slice around shoulder height
    best, band, band_sel = None, None, None
    for zc in np.arange(z0 + 0.72 * H, z0 + 0.92 * H, 0.01):
        in_sl = (pts[:, 2] >= zc - 0.03 * s) & (pts[:, 2] < zc + 0.03 * s)
        sl = pts[in_sl]
        if len(sl) < 20:
            continue
        c = sl[:, :2] - sl[:, :2].mean(axis=0)
        ext = np.linalg.eigvalsh(c.T @ c / len(c))[-1]
        if best is None or ext > best:
            best, band, band_sel = ext, sl, in_sl
    if band is None:
        raise DanceError("init='auto': no slice at shoulder height")
    c = band[:, :2] - band[:, :2].mean(axis=0)
    w, v = np.linalg.eigh(c.T @ c)
    lat = np.r_[v[:, -1], 0.0]
    f0 = np.cross(lat, up)  # a forward candidate (sign unknown)
    # torso axis: chest/waist slices below the arms
    torso = _slice(pts, z0 + 0.55 * H, z0 + 0.70 * H)
    centre = np.r_[torso[:, :2].mean(axis=0), 0.0]
    # front/back: the feet stick out forward of the lower shins; the face is on the front
    feet = _slice(pts, z0 - 1.0, z0 + 0.04 * s)
    shins = _slice(pts, z0 + 0.15 * s, z0 + 0.30 * s)
    cue = float((feet.mean(axis=0) - shins.mean(axis=0)) @ f0) if len(feet) and len(shins) else 0.0
    if abs(cue) < 0.01 and regions is not None and len(regions.size):
        head = _slice(pts, z1 - HEAD_LEN * s, z1 + 1.0)
        near = np.linalg.norm(regions.centroid - head.mean(axis=0), axis=1) < 0.15 * s
        if near.any():
            k = int(np.argmax(np.where(near, regions.size, -1)))
            cue = float((regions.centroid[k] - head.mean(axis=0)) @ f0)
    fwd = f0 if cue >= 0 else -f0
    right = np.cross(fwd, up)
    # trunk from the top (head, body, waist lengths) and from the floor (legs), averaged
    neck = head_top - HEAD_LEN * s * up - 0.01 * s * fwd
    spine = neck - BODY_LEN * s * up
    pelvis_top = spine - WAIST_LEN * s * up + 0.01 * s * fwd
    pelvis_z = 0.5 * (pelvis_top[2] + z0 + PELVIS_H * s)
    torso_xy = 0.5 * (neck + np.r_[centre[:2], neck[2]])  # between the head line and the chest
    pelvis = np.r_[0.5 * (pelvis_top[:2] + centre[:2]), pelvis_z]
    shift = pelvis_z - pelvis_top[2]
    spine = spine + 0.5 * shift * up
    neck = np.r_[torso_xy[:2], neck[2] + 0.25 * shift]
    J = {"head_top": head_top, "neck": neck, "spine": spine, "pelvis": pelvis}
    # arms: finger tips are the extremes along the span; the wrist a hand length inside
    for side, sgn in (("r", 1.0), ("l", -1.0)):
        sh = neck + sgn * SHOULDER_DX * s * right + SHOULDER_DZ * s * up
        arm_sel = ((band - sh) @ (sgn * right)) > 0.15 * s
        arm, arm_idx = band[arm_sel], idx[band_sel][arm_sel]
        if len(arm) < 10:
            raise DanceError(f"init='auto': no {side} arm found at shoulder height (is frame 0 a T-pose?)")
        lateral = (arm - sh) @ (sgn * right)
        tip_sel = lateral >= np.percentile(lateral, 99.0)
        tip = arm[tip_sel].mean(axis=0)
        d = tip - sh
        d /= np.linalg.norm(d)
        if _clipped(arm_idx[tip_sel], grid):
            # the hand leaves the capture volume: the arm's direction towards the middle of
            # what is left of the hand (the cut face is off the arm's axis), its length from
            # the proportions
            hand = arm[lateral >= lateral.max() - 0.08 * s]
            d = np.median(hand, axis=0) - sh
            d /= np.linalg.norm(d)
            wrist = sh + (UPPER_ARM + FOREARM) * s * d
        else:
            wrist = tip - HAND * s * d
        span = np.linalg.norm(wrist - sh)
        elbow = sh + UPPER_ARM / (UPPER_ARM + FOREARM) * span * d
        J[f"{side}_shoulder"], J[f"{side}_elbow"], J[f"{side}_wrist"] = sh, elbow, wrist
    # legs: lower-shin centroids just above the feet give the ankles
    low = _slice(pts, z0 + 0.10 * s, z0 + 0.17 * s)
    for side, sgn in (("r", 1.0), ("l", -1.0)):
        hip = pelvis + sgn * HIP_DX * s * right + HIP_DZ * s * up
        leg = low[((low - pelvis) @ (sgn * right)) > 0.0]
        if len(leg) < 5:
            raise DanceError(f"init='auto': no {side} leg found above the floor")
        ank = np.r_[leg[:, :2].mean(axis=0), z0 + ANKLE_H * s]
        # two-bone IK: thigh and shin lengths, the knee bends forward
        dvec = ank - hip
        dist = float(np.linalg.norm(dvec))
        l1, l2 = THIGH * s, SHIN * s
        u = dvec / dist
        dist = min(dist, STANDING_REACH * (l1 + l2))  # knees are not locked straight
        a = (l1 * l1 - l2 * l2 + dist * dist) / (2 * dist)
        hgt = np.sqrt(max(l1 * l1 - a * a, 0.0))
        kf = fwd - (fwd @ u) * u
        knee = hip + a * u + hgt * kf / np.linalg.norm(kf)
        J[f"{side}_hip"], J[f"{side}_knee"], J[f"{side}_ankle"] = hip, knee, ank
    return np.array([J[j] for j in JOINTS])
