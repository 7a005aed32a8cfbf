"""Lost hands searched within the arm's reach, for takes in loose clothes.

Under wide sleeves the hands are the arms' only bare evidence. Once a forearm has sunk into its
sleeve bag, its hand is seen more than the tracker's gate away from where the pose puts it, the
hand check (fit without the hands) agrees with the wrong pose, and the hand is never taken
again. :func:`far_hands` looks, for each hand not found near its prediction, for a skin region
of the frame-0 hand's size and colour anywhere within the arm's reach of its shoulder (at the
arm's end by :func:`~dancestream.stages.hand_check.hand_allowed`, away from the face); the
loose-limb re-seed (:func:`~dancestream.stages.reseed.reseed_limbs`) then turns the arm toward
it and keeps the result only when the arm still explains enough of the hull.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from dancestream.model import kinematics as kin
from dancestream.model.body import ANCHOR_PART, BodyModel
from dancestream.stages import hand_check as hc
from dancestream.stages import skin as sk


def far_hands(model: BodyModel, W: np.ndarray, o: np.ndarray, anchors: np.ndarray, surface: np.ndarray, rgb: np.ndarray, grid,
              idx: np.ndarray, skin_model: "sk.SkinModel", sigma_size: float = 0.4, sigma_colour: float = 20.0,
              max_cost: float = 2.5, face_gap: float = 0.12, prior: float | None = None, cross: bool = False,
              elbow_reach: float = np.inf, cross_seen: bool = True) -> np.ndarray:
    """Hands ``(A, 3)`` (NaN rows elsewhere) found for the hand rows of ``anchors`` that are NaN:
    the skin region (``skin_model``, searched within the arm's reach of each such shoulder of the
    frames ``(W, o)``) allowed at the arm's end, more than ``face_gap`` m from the face anchor
    and from the other hand, with the smallest cost ``(log(size / size0) / sigma_size)^2 +
    (|colour - colour0| / sigma_colour)^2`` under ``max_cost`` (frame-0 size and colour). The
    skin test assumes the skin share ``prior`` (default the model's own, lower than near a
    predicted anchor: the search covers the arm's whole reach, sleeves included).

    ``cross``: a region is taken for a lost hand only when it is not better explained by the
    other arm: it must lie nearer the lost hand's predicted position (frames ``(W, o)``) than the
    other hand's predicted position and than the other hand's anchor (when seen), and two lost
    hands take their regions jointly (the assignment of least total cost,
    :func:`other_hand_free`). Without it each lost hand takes its cheapest region in turn, and a
    looser search (a higher ``prior``, where the arms cross) took the other hand for a lost one.
    ``cross_seen`` False: the cross guard tests only the other hands that are lost too (a seen
    hand's region is kept off by ``face_gap`` already; a lost arm's prediction may lie further
    from its own hand than the other hand does: k60 f160, the left hand 8 cm from its true
    wrist, 39 cm from the predicted one, rejected for lying nearer the seen right hand).
    ``elbow_reach``: a region is taken only within the forearm and frame-0 hand's length plus
    ``elbow_reach`` m of the lost arm's predicted elbow (k54 f173, f182: skin-like cloth 19 and 46 cm
    beyond it, 38 and 65 cm from the true wrist, re-seeded the arms onto it; k46's hands taken
    back lay within 3 cm)."""
    out = np.full_like(np.asarray(anchors, dtype=np.float64), np.nan)
    lost = [k for k in hc.HAND_ROWS if not np.all(np.isfinite(anchors[k])) and model.skin_size[ANCHOR_PART[k]] > 0]
    if not lost:
        return out
    shoulders, reach = [], []
    for k in lost:
        i = int(ANCHOR_PART[k])
        a = int(kin.PARENT_INDEX[i])
        shoulders.append(o[a])
        reach.append(model.bone_length[a] + model.bone_length[i] + 0.15)
    reg = sk.skin_regions(surface, rgb, grid, occupied=idx, model=skin_model, near=np.array(shoulders), near_radius=float(max(reach)),
                          near_prior=skin_model.prior if prior is None else prior)
    if len(reg.size) == 0:
        return out
    allowed = hc.hand_allowed(model, W, o, reg.centroid)
    others = np.array([anchors[k] for k in range(len(anchors)) if np.all(np.isfinite(anchors[k]))]).reshape(-1, 3)
    clear = np.ones(len(reg.size), dtype=bool)
    for p in others:
        clear &= np.linalg.norm(reg.centroid - p, axis=1) > face_gap
    costs = np.stack([(np.log(reg.size / model.skin_size[int(ANCHOR_PART[k])]) / sigma_size) ** 2
                      + (np.linalg.norm(reg.colour - model.skin_colour[int(ANCHOR_PART[k])], axis=1) / sigma_colour) ** 2 for k in lost])
    ok = np.stack([allowed[k] & clear for k in lost]) & (costs < max_cost)
    if np.isfinite(elbow_reach):
        for j, k in enumerate(lost):
            i = int(ANCHOR_PART[k])
            s = model.skin_offset[i]
            d0 = float(np.linalg.norm(s - [model.bone_length[i], 0.0, 0.0])) if np.all(np.isfinite(s)) else 0.0
            ok[j] &= np.linalg.norm(reg.centroid - o[i], axis=1) <= model.bone_length[i] + d0 + elbow_reach
    if cross:
        ok &= other_hand_free(model, W, o, anchors, reg.centroid, lost, seen=cross_seen)
        rows, cols = linear_sum_assignment(np.where(ok, costs, max_cost + 1e6))
        for j, r in zip(rows, cols):
            if ok[j, r]:
                out[lost[j]] = reg.centroid[r]
        return out
    taken: set[int] = set()
    for j, k in enumerate(lost):
        okj = ok[j] & np.array([r not in taken for r in range(len(reg.size))])
        if okj.any():
            r = int(np.flatnonzero(okj)[np.argmin(costs[j][okj])])
            out[k] = reg.centroid[r]
            taken.add(r)
    return out


def strict_then_loose(model: BodyModel, W: np.ndarray, o: np.ndarray, anchors: np.ndarray, surface: np.ndarray, rgb: np.ndarray,
                      grid, idx: np.ndarray, skin_model: "sk.SkinModel", strict: dict | None = None, **loose) -> np.ndarray:
    """Hands ``(A, 3)`` found for the lost hand rows of ``anchors`` by :func:`far_hands` with the
    keywords ``strict`` (default none: its defaults, the model's skin share, max cost 2.5,
    unguarded) first, then with the keywords ``loose`` (a higher skin share, guarded) for the
    hands that one leaves lost, the first search's hands counting as seen (other hands) for the
    second.

    At the model's skin share a region is a hand's bare skin alone; at a higher share it grows
    into the skin-like cloth around it (k58 f155: the left hand's region 344 -> 718 voxels, cost
    0.65 -> 6.7), and the cross guard, wanted where that looser search reaches the other arm,
    rejects a true hand whenever its own arm's prediction is further off than the other hand
    (k58 f30: hands held together, the right hand 11 cm from its wrist rejected for lying nearer
    the seen left hand; f155: both hands lost, both predictions 15-20 cm off, each true hand
    nearer the other's). So the looser search only adds hands the strict one does not find."""
    strict = far_hands(model, W, o, anchors, surface, rgb, grid, idx, skin_model, **(strict or {}))
    seen = np.where(np.isfinite(strict), strict, anchors)
    if not any(not np.all(np.isfinite(seen[k])) for k in hc.HAND_ROWS):
        return strict
    more = far_hands(model, W, o, seen, surface, rgb, grid, idx, skin_model, **loose)
    return np.where(np.isfinite(strict), strict, more)


def other_hand_free(model: BodyModel, W: np.ndarray, o: np.ndarray, anchors: np.ndarray, centroids: np.ndarray,
                    lost: list[int], seen: bool = True) -> np.ndarray:
    """Which regions (centroids ``(R, 3)``) each lost hand row of ``lost`` may take ``(len(lost), R)``:
    those nearer its own predicted hand (the frames ``(W, o)`` with the frame-0 hand offset) than
    the other hand's predicted hand and than the other hand's anchor (rows of ``anchors``, when
    seen; with ``seen`` False a seen other hand is not tested at all). Where the arms cross, a
    region better explained by the other arm is not the lost hand."""
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    pred = {k: o[int(ANCHOR_PART[k])] + W[int(ANCHOR_PART[k])] @ np.nan_to_num(model.skin_offset[int(ANCHOR_PART[k])]) for k in hc.HAND_ROWS}
    out = np.ones((len(lost), len(c)), dtype=bool)
    for j, k in enumerate(lost):
        own = np.linalg.norm(c - pred[k], axis=1)
        for q in hc.HAND_ROWS:
            if q == k or (not seen and np.all(np.isfinite(anchors[q]))):
                continue
            out[j] &= own < np.linalg.norm(c - pred[q], axis=1)
            if np.all(np.isfinite(anchors[q])):
                out[j] &= own < np.linalg.norm(c - anchors[q], axis=1)
    return out
