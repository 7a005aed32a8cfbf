"""The torso's heading measured from the hull, for takes in loose clothes.

Under a robe the hull's torso is round enough that the fit's points do not say which way the
dancer faces, and a spin is followed only by its momentum. A horizontal slice of the hull at
shoulder height (the sleeves hang below it) and one at hip height are still wider from side
to side than from front to back: the principal axis of each slice gives the heading of the
shoulder line and of the hip line, up to a half turn, which the predicted pose resolves.

* :func:`slice_axis` — principal axis of a thin horizontal slice of points around a centre.
* :func:`torso_yaws` — measured headings of the Body's shoulder line and the Waist's hip line.
* :func:`line_yaw` — the heading of such a line in a posed model.
* :func:`nearest_headings` — a measured axis's heading nearest a pose's (the half-turn ambiguity).
* :func:`arms_held_in` — both hands near the neck (plain clothes: then the shoulder slice is the
  chest's, and the fit's arms no longer tell the shoulder line).
"""
from __future__ import annotations

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model.body import BodyModel

P = 11

#: Part whose heading is measured -> (right, left) parts whose joints (origins) span its line.
YAW_LINES: dict[int, tuple[int, int]] = {1: (2, 4), 6: (7, 9)}  # Body: shoulders; Waist: hips


def wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Angles wrapped to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def line_yaw(o: np.ndarray, part: int) -> float:
    """Heading (radians, about the vertical) of the right-to-left joint line of ``part``."""
    r, l = YAW_LINES[part]
    v = o[r] - o[l]
    return float(np.arctan2(v[1], v[0]))


def slice_axis(pts: np.ndarray, centre: np.ndarray, z: float, half: float = 0.02, radius: float = 0.25,
               min_points: int = 200) -> tuple[float, float]:
    """Heading (radians, modulo pi) of the major axis of the points ``(N, 3)`` within ``half``
    of height ``z`` and ``radius`` of ``centre`` (xy; re-centred once on the slice's centroid),
    and the ratio of its spread along the major and minor axes (NaN, 0 when too few points)."""
    s = pts[np.abs(pts[:, 2] - z) < half, :2]
    c = np.asarray(centre, dtype=np.float64)[:2]
    for _ in range(2):
        sel = s[np.sum((s - c) ** 2, axis=1) < radius**2]
        if len(sel) < min_points:
            return float("nan"), 0.0
        c = sel.mean(axis=0)
    q = sel - c
    ev, V = np.linalg.eigh(q.T @ q)
    ratio = float(np.sqrt(ev[1] / max(ev[0], 1e-12)))
    return float(np.arctan2(V[1, 1], V[0, 1])), ratio


def torso_yaws(pts: np.ndarray, model: BodyModel, W: np.ndarray, o: np.ndarray, min_ratio: float = 1.15,
               drop: float = 0.02, radius: float = 0.25, shoulder_drop: float | None = None) -> np.ndarray:
    """Measured headings ``(11,)`` of the shoulder line (Body) and the hip line (Waist), NaN
    elsewhere or when the slice is too round (major/minor spread below ``min_ratio``).

    The slices lie ``drop`` below the posed joints' mean height (the shoulders' ``shoulder_drop``
    when given), centred on their midpoint; of the two opposite headings of an axis, the one
    nearest the posed line's is returned."""
    out = np.full(P, np.nan)
    for part, (r, l) in YAW_LINES.items():
        mid = 0.5 * (o[r] + o[l])
        d = shoulder_drop if part == 1 and shoulder_drop is not None else drop
        axis, ratio = slice_axis(pts, mid, float(mid[2]) - d, radius=radius)
        if not np.isfinite(axis) or ratio < min_ratio:
            continue
        out[part] = axis
    return nearest_headings(out, o)


#: Forearm parts (R, L) whose far ends are the wrists.
_FOREARMS = (3, 5)


def arms_held_in(model: BodyModel, W: np.ndarray, o: np.ndarray, share: float) -> bool:
    """Whether both wrists of the posed model (frames ``W, o``) lie within ``share`` of their
    arm's length (upper arm + forearm) of the neck (the Body's joint).

    Arms held in (folded on the chest for a spin) leave the shoulder slice of the hull to the
    chest and the shoulder caps, so its major axis gives the shoulder line; the fit itself does
    not see the line then (its arms explain the hull in front of the chest with the chest turned
    either way). Arms held out put their own points in the slice and tilt its axis."""
    for i in _FOREARMS:
        wrist = o[i] + W[i] @ np.array([model.bone_length[i], 0.0, 0.0])
        arm = model.bone_length[kin.PARENT_INDEX[i]] + model.bone_length[i]
        if not np.linalg.norm(wrist - o[1]) <= share * arm:
            return False
    return True


def nearest_headings(yaw: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Headings ``yaw`` (11,) of measured axes (modulo pi) turned by a half turn where that
    brings them nearer the lines of the pose with joints ``o``."""
    out = np.array(yaw, dtype=np.float64)
    for part in YAW_LINES:
        if np.isfinite(out[part]):
            cur = line_yaw(o, part)
            d = float(wrap(out[part] - cur))
            if abs(d) > np.pi / 2:
                d -= np.sign(d) * np.pi
            out[part] = cur + d
    return out


def add_yaw_term(H: np.ndarray, g: np.ndarray, o: np.ndarray, yaw: np.ndarray, weight: float) -> None:
    """Gauss-Newton terms (in place) pulling each measured line's heading onto ``yaw`` (11,):
    the line rotates with every joint of its part's chain, its heading by
    ``(-sx sz, -sy sz, sx^2 + sy^2) . omega / (sx^2 + sy^2)`` for a world rotation ``omega``."""
    for part in YAW_LINES:
        if not np.isfinite(yaw[part]):
            continue
        r, l = YAW_LINES[part]
        s = o[r] - o[l]
        h = float(s[0] ** 2 + s[1] ** 2)
        if h < 1e-6:
            continue
        res = float(wrap(np.arctan2(s[1], s[0]) - yaw[part]))
        row = np.array([-s[0] * s[2], -s[1] * s[2], h]) / h
        J = np.zeros(len(g))
        for a in kin.CHAIN[part]:
            J[3 + 3 * a : 6 + 3 * a] = row
        H += weight * np.outer(J, J)
        g += weight * J * res


def turn_pose(model: BodyModel, angles: np.ndarray, root: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """The whole pose turned by ``angle`` (radians) about the vertical through the shoulders'
    midpoint."""
    from dancestream.stages.fitting import apply_update

    W, o = model.frames(angles, root)
    r, l = YAW_LINES[1]
    pivot = 0.5 * (o[r] + o[l])
    delta = np.zeros((P, 3))
    delta[0, 2] = angle
    a2, _ = apply_update(angles, root, W, np.zeros(3), delta)
    Rz = kin.rotvec_to_matrix(delta[0])
    return a2, pivot + Rz @ (np.asarray(root, dtype=np.float64) - pivot)
