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

from dancestream.model import kinematics as kin
from dancestream.model.body import ANCHOR_PART, BodyModel
from dancestream.stages import hand_check as hc
from dancestream.stages import skin as sk


def far_hands(model: BodyModel, W: np.ndarray, o: np.ndarray, anchors: np.ndarray, surface: np.ndarray, rgb: np.ndarray, grid,
              idx: np.ndarray, skin_model: "sk.SkinModel", sigma_size: float = 0.4, sigma_colour: float = 20.0,
              max_cost: float = 2.5, face_gap: float = 0.12, prior: float | None = None) -> np.ndarray:
    """Hands ``(A, 3)`` (NaN rows elsewhere) found for the hand rows of ``anchors`` that are NaN:
    the skin region (``skin_model``, searched within the arm's reach of each such shoulder of the
    frames ``(W, o)``) allowed at the arm's end, more than ``face_gap`` m from the face anchor
    and from the other hand, with the smallest cost ``(log(size / size0) / sigma_size)^2 +
    (|colour - colour0| / sigma_colour)^2`` under ``max_cost`` (frame-0 size and colour). The
    skin test assumes the skin share ``prior`` (default the model's own, lower than near a
    predicted anchor: the search covers the arm's whole reach, sleeves included)."""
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
    taken: set[int] = set()
    for k in lost:
        i = int(ANCHOR_PART[k])
        cost = (np.log(reg.size / model.skin_size[i]) / sigma_size) ** 2 + (np.linalg.norm(reg.colour - model.skin_colour[i], axis=1) / sigma_colour) ** 2
        ok = allowed[k] & clear & (cost < max_cost) & np.array([r not in taken for r in range(len(reg.size))])
        if ok.any():
            r = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
            out[k] = reg.centroid[r]
            taken.add(r)
    return out
