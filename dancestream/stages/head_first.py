"""Whole-body recovery from the head (loose clothes): the face tells where a lost body is.

Under a robe the hull's torso is a round mass of cloth, and a lost pose can sit in it with its
head on the shoulders and still explain as many hull points as the truth (the head then
explains two to three times its frame-0 weight). The head is never clothed: the top of the
hull near its vertical axis is the head top, and the face is the face-sized skin region just
below it. :func:`face_at_top` finds it without the pose; when the fitted pose puts its face
far from it (:func:`face_contradicts`; unless the face followed from frame to frame is another
region, :func:`faces_split`), :func:`face_seeds` makes whole-body starts with the
head top at the hull's top and the head turned so that the model's face lies toward the seen
face, the torso upright, and the limbs as before or hanging (arms down, legs straight); the
re-seed fits them with the face as an anchor
(:func:`dancestream.stages.reseed.reseed_body` with ``force``).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model.body import BodyModel
from dancestream.stages import skin as sk
from dancestream.stages import torso_yaw as ty
from dancestream.stages.fitting import apply_update, fit_articulated
from dancestream.stages.reseed import body_score

P = 11
_FACE = 0  # the face's anchor row and part (the Head)


def hull_top(pts: np.ndarray, weight: np.ndarray, radius: float = 0.25, cap: float = 0.1) -> np.ndarray | None:
    """The head top seen in the hull: centroid (x, y) of the points within ``cap`` m of the
    highest point within ``radius`` m (horizontally) of the hull's weighted centre, at that
    highest point's height; None for an empty neighbourhood."""
    c = np.average(pts[:, :2], axis=0, weights=weight)
    near = np.linalg.norm(pts[:, :2] - c, axis=1) < radius
    if near.sum() < 4:
        return None
    top = float(pts[near, 2].max())
    sel = near & (pts[:, 2] > top - cap)
    return np.r_[np.average(pts[sel, :2], axis=0, weights=weight[sel]), top]


def face_at_top(surface: np.ndarray, rgb: np.ndarray, grid, idx: np.ndarray, top: np.ndarray, face_size: float,
                skin_model: "sk.SkinModel | None", radius: float = 0.2, depth: float = 0.12) -> np.ndarray | None:
    """Centroid ``(3,)`` of the face: the skin region within ``radius`` m of the point ``depth``
    m below the hull's top ``top`` whose size is within a factor 3 of the frame-0 face's
    ``face_size`` (the nearest such); None when there is none."""
    if face_size <= 0:
        return None
    ref = (np.asarray(top, dtype=np.float64) - [0.0, 0.0, depth])[None]
    reg = sk.skin_regions(surface, rgb, grid, occupied=idx, model=skin_model, near=ref, near_radius=radius)
    if len(reg.size) == 0:
        return None
    ok = np.abs(np.log(reg.size / face_size)) < np.log(3.0)
    if not ok.any():
        return None
    d = np.where(ok, np.linalg.norm(reg.centroid - ref, axis=1), np.inf)
    return reg.centroid[int(np.argmin(d))].copy()


def face_position(model: BodyModel, W: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Where frames ``(W, o)`` put the face (NaN without a frame-0 face)."""
    return o[_FACE] + W[_FACE] @ model.skin_offset[_FACE]


def face_contradicts(model: BodyModel, W: np.ndarray, o: np.ndarray, face: np.ndarray | None, tol: float = 0.15) -> bool:
    """Whether the face seen at ``face`` lies more than ``tol`` m from the pose's face."""
    if face is None:
        return False
    p = face_position(model, W, o)
    return bool(np.all(np.isfinite(p)) and np.linalg.norm(p - face) > tol)


def faces_split(tracked: np.ndarray | None, face: np.ndarray | None, tol: float = 0.1) -> bool:
    """Whether the face ``tracked`` from frame to frame (the skin region nearest the predicted
    face) and the face seen at the hull's top ``face`` are two regions more than ``tol`` m
    apart; False when either is missing."""
    if face is None or tracked is None or not np.all(np.isfinite(tracked)):
        return False
    return bool(np.linalg.norm(np.asarray(tracked, dtype=np.float64) - face) > tol)


def face_turned(model: BodyModel, W: np.ndarray, o: np.ndarray, face: np.ndarray | None, top: np.ndarray | None,
                max_angle: float = np.pi / 2, min_offset: float = 0.03) -> bool:
    """Whether the seen face lies on another side of the head than the pose's: the horizontal
    directions from the hull's top ``top`` to ``face`` and from the pose's head top to its face
    differ by more than ``max_angle`` (a head turned by a half turn keeps its face within a
    face's offset of where it was); False when either offset is under ``min_offset`` m."""
    if face is None or top is None:
        return False
    p = face_position(model, W, o)
    u, v = (face - top)[:2], (p - o[_FACE])[:2]
    nu, nv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if not (np.isfinite(nv) and nu >= min_offset and nv >= min_offset):
        return False
    return bool(u @ v < np.cos(max_angle) * nu * nv)


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _limbs_hanging(model: BodyModel, angles: np.ndarray, root: np.ndarray) -> np.ndarray:
    """``angles`` with the upper arms turned to hang down, the forearms, thighs and shins at
    their frame-0 angles (straight)."""
    W, o = model.frames(angles, root)
    delta = np.zeros((P, 3))
    down = np.array([0.0, 0.0, -1.0])
    for a in (2, 4):  # the upper arms
        x = W[a][:, 0]
        ax = np.cross(x, down)
        s, c = np.linalg.norm(ax), float(np.clip(x @ down, -1.0, 1.0))
        if s > 1e-9:
            delta[a] = ax / s * np.arctan2(s, c)
    out, _ = apply_update(angles, root, W, np.zeros(3), delta)
    out[[3, 5, 7, 8, 9, 10]] = model.rest_angle[[3, 5, 7, 8, 9, 10]]
    return out


def face_seeds(model: BodyModel, angles: np.ndarray, top: np.ndarray, face: np.ndarray,
               turns: tuple[float, ...] = (0.0, -np.pi / 6, np.pi / 6)) -> list[tuple[np.ndarray, np.ndarray]]:
    """Whole-body starts ``[(angles, root), ...]``: the head top at ``top``, head and torso
    upright as at frame 0 and turned about the vertical so that the model's face lies toward
    ``face`` (then by each of ``turns`` more), the limbs as in ``angles`` and hanging."""
    R0 = kin.rotvec_to_matrix(model.rest_angle[0])
    base = np.asarray(angles, dtype=np.float64).copy()
    base[0] = model.rest_angle[0]
    base[1], base[6] = model.rest_angle[1], model.rest_angle[6]
    root = np.asarray(top, dtype=np.float64) + [0.0, 0.0, min(float(model.core[0, 0]), 0.0)]
    W, o = model.frames(base, root)
    p = face_position(model, W, o)
    if not np.all(np.isfinite(p)):
        return []
    turn0 = _yaw(face - top) - _yaw(p - root)
    out = []
    for limbs in (base, _limbs_hanging(model, base, root)):
        for t in turns:
            a = limbs.copy()
            a[0] = kin.matrix_to_rotvec(kin.rotvec_to_matrix(np.array([0.0, 0.0, turn0 + t])) @ R0)
            out.append((a, root.copy()))
    return out


def torso_turned(model: BodyModel, angles: np.ndarray, root: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The pose with its Body (and everything below it) turned about the vertical at the neck
    so that its shoulder line lies along the heading measured in the hull's slice at the
    shoulders (:func:`dancestream.stages.torso_yaw.torso_yaws`; of the axis' two directions the
    one nearest the pose's line: the face has told front from back); None when the slice
    measures nothing or the turn is under 10 degrees."""
    W, o = model.frames(angles, root)
    yaw = ty.nearest_headings(ty.torso_yaws(pts, model, W, o), o)
    if not np.isfinite(yaw[1]):
        return None
    d = float(ty.wrap(yaw[1] - ty.line_yaw(o, 1)))
    if abs(d) < np.radians(10.0):
        return None
    delta = np.zeros((P, 3))
    delta[1, 2] = d
    a2, r2 = apply_update(angles, root, W, np.zeros(3), delta)
    return a2, r2


def reseed_from_face(model: BodyModel, pts: np.ndarray, weight: np.ndarray, angles: np.ndarray, root: np.ndarray, info: dict,
                     face: np.ndarray, top: np.ndarray, params, feet: np.ndarray | None = None, hull=None,
                     lines: np.ndarray | None = None, skin=None, keep: float = 0.8, tol: float = 0.1,
                     fine: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict, bool]:
    """Re-seed the whole body from :func:`face_seeds`, each fitted (4 iterations, the face as
    its only anchor, the inside term moving whole chains as in
    :func:`~dancestream.stages.reseed.reseed_body`); candidates whose face ends more than
    ``tol`` m from ``face`` are dropped. The best by the re-seed's score (weight explained less
    the parts outside the hull, plus ``skin(W, o)`` times a tenth of the frame-0 weight) is
    kept when it scores at least ``keep`` times the current pose's: the current pose, whose
    face is elsewhere, is wrong about the head at least, and the limbs are re-seeded after.
    With ``fine`` (the frame's hull voxel centres) each seed is also tried with its torso
    turned onto the shoulder heading measured in the hull (:func:`torso_turned`: the head may
    look elsewhere than the chest).
    Returns angles, root, info and whether the body was re-seeded."""
    bonus = 0.1 * float(model.core_weight.sum())

    def score(a_, r_, inf_):
        s = body_score(model, a_, r_, inf_, weight, params, hull)
        return s if skin is None else s + bonus * skin(*model.frames(a_, r_))

    anchors = np.full((3, 3), np.nan)
    anchors[_FACE] = face
    fp = replace(params, n_iter=4, inside_chain=True, inside_weight=params.reseed_inside_weight)
    s0 = score(angles, root, info)
    best = None
    seeds = face_seeds(model, angles, top, face)
    if fine is not None:
        seeds += [t for t in (torso_turned(model, a_, r_, fine) for a_, r_ in seeds) if t is not None]
    for a2, r2 in seeds:
        a2, r2, inf2 = fit_articulated(model, pts, weight, a2, r2, anchors, fp, feet=feet, hull=hull, lines=lines)
        if face_contradicts(model, *model.frames(a2, r2), face, tol):
            continue
        s2 = score(a2, r2, inf2)
        if best is None or s2 > best[0]:
            best = (s2, a2, r2, inf2)
    if best is None or best[0] < keep * s0:
        return angles, root, info, False
    return best[1], best[2], best[3], True
