"""Knees in front of the hip-ankle line: a leg folded backwards under a robe, folded forwards.

A knee only flexes one way: with the hip and the ankle where they are, the knee lies in front
of the line between them (on the side the body faces). The fit keeps the knee's flexion
positive about the thigh's own hinge axis (``FitParams.knee_min``), but the thigh's twist about
its bone is invisible under a robe: a thigh turned half round carries the hinge with it, and the
knee ends up *behind* the hip-ankle line while the feet seen below the hem keep the ankle right
(kimono 46: the left knee 30 cm off for most of the take, its ankle within 10 cm).

:func:`fold_knees_forward` turns such a knee about the hip-ankle line to straight in front of
it (same hip, same ankle, same bone lengths) and rebuilds the thigh's twist so that the knee's
hinge is normal to the leg's plane again. (Turning it straight to the front beat mirroring it
across the line's side plane, which keeps its sideways error: on main's kimono 46 poses, the
knees' mean error 18.0 cm -> 8.6 cm turned, 10.4 cm mirrored.)
"""
from __future__ import annotations

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model.skeleton import PARTS

#: (thigh, shin) part indices of the two legs.
LEGS: tuple[tuple[int, int], ...] = (
    (PARTS.index("R-Thigh"), PARTS.index("R-Shin")),
    (PARTS.index("L-Thigh"), PARTS.index("L-Shin")),
)
_WAIST = PARTS.index("Waist")
_UP = np.array([0.0, 0.0, 1.0])


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return None if n < 1e-9 else v / n


def knee_bends(W: np.ndarray, o: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """How far (m) each knee lies in front of its hip-ankle line, per leg of :data:`LEGS`
    (negative: behind). "Front" is the body's forward direction from the hip line
    (:func:`dancestream.model.kinematics.body_forward`'s convention, lateral x up) made
    orthogonal to the hip-ankle line.

    Parameters
    ----------
    W, o : (11, 3, 3), (11, 3)
        World frames of the parts.
    lengths : (11,)
        Bone lengths.

    Returns
    -------
    (2,) signed distances; NaN for a leg with no defined front (hip-ankle line vertical to the
    hip line's forward, or hip line degenerate).
    """
    out = np.full(len(LEGS), np.nan)
    fwd = _hip_forward(o)
    if fwd is None:
        return out
    for k in range(len(LEGS)):
        leg = _leg(W, o, lengths, fwd, k)
        if leg is not None:
            hip, knee, _, _, f = leg
            out[k] = float((knee - hip) @ f)
    return out


def _hip_forward(o: np.ndarray) -> np.ndarray | None:
    """The body's forward direction from the hip line (lateral x up; None if degenerate)."""
    return _unit(np.cross(o[LEGS[1][0]] - o[LEGS[0][0]], _UP))


def _leg(W: np.ndarray, o: np.ndarray, lengths: np.ndarray, fwd: np.ndarray, k: int) -> tuple[np.ndarray, ...] | None:
    """Hip, knee, ankle, the hip-ankle direction and ``fwd`` made orthogonal to it, of leg ``k``
    of :data:`LEGS`; None when either direction is degenerate."""
    t, s = LEGS[k]
    hip, knee = o[t], o[s]
    ankle = o[s] + lengths[s] * W[s][:, 0]
    axis = _unit(ankle - hip)
    if axis is None:
        return None
    f = _unit(fwd - (fwd @ axis) * axis)
    return None if f is None else (hip, knee, ankle, axis, f)


def _leg_frames(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, fwd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thigh and shin world rotations for joints hip -> knee -> ankle with the knee a pure hinge
    about the thigh's local y (flexion positive: the shin turns towards the thigh's -z)."""
    xt = _unit(knee - hip)
    xs = _unit(ankle - knee)
    perp = xs - (xs @ xt) * xt
    zt = _unit(-perp) if np.linalg.norm(perp) > 1e-3 else None
    if zt is None:  # leg straight: the thigh faces the body's forward
        zt = _unit(fwd - (fwd @ xt) * xt)
    yt = np.cross(zt, xt)
    Wt = np.stack([xt, yt, zt], axis=1)
    theta = float(np.arctan2(-(xs @ zt), xs @ xt))
    c, s = np.cos(theta), np.sin(theta)
    Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return Wt, Wt @ Ry


def fold_knees_forward(model, ang: np.ndarray, root: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn every knee lying more than ``margin`` behind its hip-ankle line about that line to
    straight in front of it, keeping hip, ankle and bone lengths; the thigh's twist is rebuilt so that the knee's
    hinge axis is normal to the leg's plane, the shin is the thigh turned about that axis.

    Parameters
    ----------
    model : BodyModel
        The body model (``frames``, ``bone_length``).
    ang : (11, 3)
        Relative rotation vectors of the pose.
    root : (3,)
        Root position.
    margin : float
        A knee this far (m) behind the line is folded; a knee within it is left alone.

    Returns
    -------
    ang : (11, 3)
        The pose's angles with the folded legs' thigh and shin rows replaced (a copy).
    folded : (11,) bool
        The parts changed (thigh and shin of each folded leg).
    """
    ang = np.array(ang, dtype=np.float64, copy=True)
    folded = np.zeros(len(PARTS), dtype=bool)
    W, o = model.frames(ang, root)
    L = np.asarray(model.bone_length, dtype=np.float64)
    bends = knee_bends(W, o, L)
    if not np.any(bends < -margin):
        return ang, folded
    fwd = _hip_forward(o)
    for k, (t, s) in enumerate(LEGS):
        if not bends[k] < -margin:
            continue
        hip, knee, ankle, axis, f = _leg(W, o, L, fwd, k)
        foot = hip + ((knee - hip) @ axis) * axis  # the knee's foot on the hip-ankle line
        knee2 = foot + np.linalg.norm(knee - foot) * f  # turned about the line to straight in front
        Wt, Ws = _leg_frames(hip, knee2, ankle, fwd)
        ang[t] = kin.matrix_to_rotvec(W[_WAIST].T @ Wt)
        ang[s] = kin.matrix_to_rotvec(Wt.T @ Ws)
        folded[[t, s]] = True
    return ang, folded
