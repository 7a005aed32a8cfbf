"""The bare ends of a dancer in loose clothes: the feet below a skirt's or robe's hem.

Under a long garment the hull's limbs are cloth, but the feet stay bare on or near the floor.
:func:`dancestream.stages.init.feet_observed` looks for the two feet as two connected blobs
below the frame-0 slab height; a low hem, or the hull's phantom volume between two close feet,
often joins them into one blob there (half the frames of kimono takes). Closer to the floor
they separate: :func:`feet_at_levels` tries lower slabs until two blobs appear.
"""
from __future__ import annotations

import numpy as np

from dancestream.model.skeleton import PARTS
from dancestream.stages.init import two_blobs

#: Slab heights tried, as shares of the frame-0 slab's height above the floor (highest first).
LEVELS: tuple[float, ...] = (1.0, 0.7, 0.45)


def feet_at_levels(pts: np.ndarray, idx: np.ndarray, model, W: np.ndarray, o: np.ndarray, gate: float = 0.15,
                   levels: tuple[float, ...] = LEVELS) -> np.ndarray | None:
    """The feet ``(11, 3)`` (rows of the two shins; NaN elsewhere) seen as two blobs below the
    highest slab of ``levels`` (shares of the frame-0 slab's height ``model.slab_top`` above this
    frame's floor, the lowest hull point) where two separate; matched to the foot anchors of
    frames ``(W, o)`` (least total distance), a foot kept only within ``gate`` m of its own.

    A blob found below a lower slab is the lower part of the foot: its centroid is raised by
    half the height left out, to stand for the frame-0 slab's centroid (the foot anchor).
    None when no slab shows two blobs."""
    shins = np.flatnonzero(np.isfinite(model.slab_top))
    if len(shins) != 2 or len(pts) == 0:
        return None
    top = float(np.nanmax(model.slab_top))
    floor = float(pts[:, 2].min())
    if top <= floor:
        return None
    cent = None
    for share in levels:
        z = floor + share * (top - floor)
        cent = two_blobs(pts, idx, z)
        if cent is not None:
            cent[:, 2] += 0.5 * (top - z)
            break
    if cent is None:
        return None
    pred = np.array([o[i] + W[i] @ model.foot_anchor[i] for i in shins])
    d = np.linalg.norm(pred[:, None] - cent[None], axis=2)
    match = (0, 1) if d[0, 0] + d[1, 1] <= d[0, 1] + d[1, 0] else (1, 0)
    out = np.full((len(PARTS), 3), np.nan)
    for k, i in enumerate(shins):
        if d[k, match[k]] < gate:
            out[i] = cent[match[k]]
    return out
