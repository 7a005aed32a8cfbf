"""Hand anchors checked against the hull before they may pull the arm.

A skin region taken for a hand by mistake (a skin-like stripe of the top near the elbow, the
other hand, the face) drags the wrist off the arm's voxels, and the gate of
:func:`dancestream.stages.skin.track_robust` follows the drifting prediction, so the mistake
persists. :func:`hand_allowed` first keeps, for each hand, only the regions at its arm's end
(not the neck's skin, not a stripe at the elbow, within reach of the shoulder). Then the arms
are fitted to the hull without their hands
(:func:`dancestream.stages.fitting.fit_articulated` with the face only); a hand region is kept
only when it lies where that fit puts the hand: within ``tol`` of the sphere of radius ``d0``
(the frame-0 hand centroid's distance from the wrist; the hand bends at the wrist) about the
fitted wrist (:func:`check_hands`). The kept hands then refine the fit
(:func:`dancestream.stages.track.fit_checking_hands`). A hand no region was taken for may be
seen far from the prediction (:func:`lost_hands`): a re-seed candidate of its arm, not an anchor.
"""
from __future__ import annotations

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model.body import ANCHOR_PART, BodyModel

#: Anchor rows that are hands (their part ends a chain: a forearm).
_LEAVES = set(range(len(kin.PARENT_INDEX))) - set(kin.PARENT_INDEX.tolist())
HAND_ROWS: tuple[int, ...] = tuple(k for k, i in enumerate(ANCHOR_PART) if kin.PARENT_INDEX[i] >= 0 and int(i) in _LEAVES)


def hand_distance(model: BodyModel, i: int) -> float:
    """The frame-0 skin region's centroid's distance (m) from the far end of part ``i``'s bone (a
    hand's from its wrist; NaN without a frame-0 region)."""
    return float(np.linalg.norm(model.skin_offset[i] - np.array([model.bone_length[i], 0.0, 0.0])))


def hand_offsets(model: BodyModel, W: np.ndarray, o: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Distance ``(A,)`` (m) of each hand anchor from the sphere of radius ``d0`` about the
    wrist of frames ``(W, o)`` (``d0``: the frame-0 hand centroid's distance from the wrist);
    NaN for the face and for anchors not seen or without a frame-0 hand."""
    out = np.full(len(ANCHOR_PART), np.nan)
    for k in HAND_ROWS:
        i = ANCHOR_PART[k]
        s = model.skin_offset[i]
        if not (np.all(np.isfinite(anchors[k])) and np.all(np.isfinite(s))):
            continue
        wrist = o[i] + W[i] @ np.array([model.bone_length[i], 0.0, 0.0])
        out[k] = abs(float(np.linalg.norm(anchors[k] - wrist)) - hand_distance(model, i))
    return out


def without_hands(anchors: np.ndarray) -> np.ndarray:
    """Copy of ``anchors`` ``(A, 3)`` with the hand rows NaN (the face kept)."""
    out = np.array(anchors, dtype=np.float64, copy=True)
    out[list(HAND_ROWS)] = np.nan
    return out


def check_hands(model: BodyModel, W: np.ndarray, o: np.ndarray, anchors: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep the hand anchors within ``tol`` (m) of where the pose ``(W, o)`` puts the hands
    (:func:`hand_offsets`).

    Returns the anchors with the rejected hands NaN, and the ``(A,)`` bool mask of the rejected."""
    off = hand_offsets(model, W, o, anchors)
    rejected = np.isfinite(off) & (off > tol)
    kept = np.array(anchors, dtype=np.float64, copy=True)
    kept[rejected] = np.nan
    return kept, rejected


#: The tracker's gate of :func:`hand_allowed`: (neck, elbow, reach).
GATE = (0.16, 0.6, 0.08)


def alike_hands(size0: np.ndarray, ratio: float = 3.0) -> np.ndarray:
    """Frame-0 skin sizes ``(A,)`` with a seen hand (> 0) under ``1 / ratio`` of the other's
    raised to the other's: a person's hands are alike, and the frame-0 view may show one of
    them only in part (p59, 6 cameras: left 31, right 181 voxels; the left hand later seen
    whole at 270-410 voxels was then no hand by its size). Hands within ``ratio`` of each other
    keep theirs: the larger may be the one that took in more than the hand (p57: 510 and 1003;
    raising the right to 1003 lost it in three more runs). The face and hands not seen at
    frame 0 keep theirs."""
    out = np.array(size0, dtype=np.float64, copy=True)
    rows = [k for k in HAND_ROWS if out[k] > 0]
    if len(rows) == 2 and out[rows].max() >= ratio * out[rows].min():
        out[rows] = out[rows].max()
    return out


def anchor_positions(model: BodyModel, W: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Model positions ``(3, 3)`` of the skin anchors for frames ``(W, o)`` (NaN when unknown)."""
    return np.array([o[i] + W[i] @ model.skin_offset[i] for i in ANCHOR_PART])


def hands_seen(anchors: np.ndarray) -> bool:
    """Whether any hand row of ``anchors`` ``(A, 3)`` is a seen (finite) position."""
    return bool(np.isfinite(anchors[list(HAND_ROWS)]).all(axis=1).any())


def hand_allowed(model: BodyModel, W: np.ndarray, o: np.ndarray, centroids: np.ndarray, neck: float = GATE[0],
                 elbow: float = GATE[1], reach: float = GATE[2]) -> np.ndarray:
    """Which skin regions (centroids ``(R, 3)``) may be each anchor's ``(A, R)`` for the
    predicted frames ``(W, o)``: a hand's region lies at its arm's end, i.e. not within ``neck``
    (m) of the neck joint (the skin of the neck and chin), not within ``elbow`` forearm lengths
    of the elbow (a skin-like stripe of the sleeve), and within the arm's reach (upper arm +
    forearm + hand + ``reach`` m) of the shoulder. The face may take any region."""
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    out = np.ones((len(ANCHOR_PART), len(c)), dtype=bool)
    if len(c) == 0:
        return out
    d_neck = np.linalg.norm(c - o[1], axis=1)  # the Body's joint is the neck
    for k in HAND_ROWS:
        i = int(ANCHOR_PART[k])
        a = int(kin.PARENT_INDEX[i])
        s = model.skin_offset[i]
        d0 = float(np.linalg.norm(s - [model.bone_length[i], 0.0, 0.0])) if np.all(np.isfinite(s)) else 0.0
        ok = d_neck >= neck
        ok &= np.linalg.norm(c - o[i], axis=1) >= elbow * model.bone_length[i]
        ok &= np.linalg.norm(c - o[a], axis=1) <= model.bone_length[a] + model.bone_length[i] + d0 + reach
        out[k] = ok
    return out


def lost_hands(model: BodyModel, W: np.ndarray, o: np.ndarray, centroids: np.ndarray, sizes: np.ndarray, colours: np.ndarray,
               pick: np.ndarray, size0: np.ndarray, colour0: np.ndarray, size_ratio: float = 2.0, colour_dist: float = 30.0,
               neck: float = GATE[0], reach: float = GATE[2], dist_scale: float = 0.0,
               shrink: float = 0.0) -> np.ndarray:
    """Hands seen away from where the predicted pose ``(W, o)`` puts them: for each hand row
    that took no region (``pick`` < 0), the unused skin region (centroids ``(R, 3)``, sizes
    ``(R,)``, mean colours ``(R, 3)``) of a hand's size (within a factor ``size_ratio`` of the
    frame-0 ``size0``) and colour (within ``colour_dist`` RGB of ``colour0``) that lies at the
    arm's end as far as the torso tells it (not within ``neck`` m of the neck, within the arm's
    reach + ``reach`` of the shoulder; the elbow's test of :func:`hand_allowed` is left out: a
    lost arm's elbow is where the prediction went wrong). Best by size and colour, each region
    once; with ``dist_scale`` > 0 (m) also by the distance ``r`` from where the prediction puts
    the hand, ``(r / dist_scale)^2``: both hands lost together (held on the chest, close to each
    other) see two regions of the same colour, and size and colour alone gave each hand the
    other's (p41 f159-161: each region 14-19 cm from its own hand's prediction, 32-39 cm from
    the other's; the arms re-seeded across the chest and were rejected, lying outside the hull).
    With ``shrink`` > ``size_ratio`` a region may be up to ``shrink`` times
    smaller than ``size0`` (a hand pressed on the body shows fewer surface voxels: p61's folded
    right hand 40-95 voxels, 318 at frame 0), still at most ``size_ratio`` times larger.

    A hand lost while hidden (held on the chest, behind the other arm) is far from the
    prediction by the time it is seen again, so the gate around the prediction never takes it
    back. These hands are not anchors of the fit: they are re-seed candidates of their arm
    (:func:`dancestream.stages.reseed.reseed_limbs`, ``found``), kept only when the re-fitted arm
    reaches them and explains the hull about as well.

    Returns the region index per anchor row, -1 where none (and for the face)."""
    out = np.full(len(ANCHOR_PART), -1, dtype=np.int64)
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    if len(c) == 0:
        return out
    used = set(int(r) for r in np.asarray(pick) if r >= 0)
    ok = hand_allowed(model, W, o, c, neck=neck, elbow=0.0, reach=reach)
    predicted = anchor_positions(model, W, o)
    cost = np.full((len(ANCHOR_PART), len(c)), np.inf)
    for k in HAND_ROWS:
        if pick[k] >= 0 or not (size0[k] > 0):
            continue
        lr = np.log(np.asarray(sizes, dtype=np.float64) / size0[k])
        ls = np.abs(lr) / np.where(lr < 0, np.log(max(shrink, size_ratio)), np.log(size_ratio))  # 1 at the bound
        dc = np.linalg.norm(np.asarray(colours, dtype=np.float64) - colour0[k], axis=1)
        good = ok[k] & (ls <= 1.0) & (dc <= colour_dist)
        good[list(used)] = False
        cost[k, good] = ls[good] ** 2 + (dc[good] / colour_dist) ** 2
        if dist_scale > 0 and np.all(np.isfinite(predicted[k])):
            cost[k, good] += (np.linalg.norm(c[good] - predicted[k], axis=1) / dist_scale) ** 2
    while np.isfinite(cost).any():
        k, r = np.unravel_index(np.argmin(cost), cost.shape)
        out[k] = r
        cost[k, :] = np.inf
        cost[:, r] = np.inf
    return out
