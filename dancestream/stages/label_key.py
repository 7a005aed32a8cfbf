"""Sections for the final labels: which part's volume a hull voxel lies in.

The final labels (:func:`dancestream.stages.labelling.key_labels_blocked`) give a voxel to the
parts whose section contains it first, then to the nearest bone. The frame-0 labelling
sections of the arms hold the hand and the T-pose's sleeve folds (their depth radius is about
twice the core's, 10-12 cm against 6-7), so an arm lying on the chest takes the chest's voxels
within 10 cm of its bone. Labelled from the true pose of two 300-frame plain tuning takes
(seeds 31 and 32, every 15th frame), the arms' containment from their cores (x 0.9) and the
other parts' sections x 1.2 (nearer the bone rule where the trunk meets the thighs and the
head) raise the accuracy from 96.1 / 95.8 % to 97.1 / 96.9 % mean, and the worst frame (arms
held on the chest in a spin) from 93.2 / 93.3 % to 95.9 / 95.8 %.

In loose clothes (:func:`core_sections`) the frame-0 labelling sections hold the hanging sleeves
and the robe: an arm's reaches 20-30 cm below its bone (the T-pose's sleeve bag), so when the
arm moves the chest and the other sleeve fall in it. The parts' cores (the body, fitted at frame
0 within about 1.15 nominal radii of the bones) are what the truth labels: on the poses of a
300-frame kimono take (seed 42, every 10th frame) labelling with the cores gives 90.7 % against
85.7 % with the labelling sections (89.5 % with :func:`label_sections`).

Where the legs meet the trunk and each other (:func:`later_starts`), a thigh's section starts at
its hip joint, but the waist's flesh lies around that joint: in the synthetic truth (a voxel in
both solids goes to the part whose bone it lies along) the buttock and groin below the hip are
the Waist's. With the thighs' containment starting 8.5 % of their bone below the hip, and the
shins' 6 % below the knee (the fitted knees sit 0.6-1.7 cm above the true ones on average, so
the shins took the thighs' lowest voxels), the final labels of the six plain tuning takes
(p41-p51, every 15th frame, from the stored poses of main 1772fef) rise from 95.22 to 95.95 %
mean (each take +0.5-1.0, worst frames +0.3-1.3). Waist/thigh and thigh/shin were the largest
confusions: 25 % and 20 % of all wrong voxels. From the true joints the thighs' start alone
gives +0.3-0.5 (a labelling rule), the shins' nothing (it corrects the fit's knees). On all
300 frames (poses unchanged): p41 95.5 -> 96.1, p43 94.7 -> 95.7, p45 95.9 -> 96.5, p47 95.7 ->
96.3, p49 94.9 -> 95.8, p51 94.8 -> 95.5 % mean; worst frames 90.4-92.9 -> 91.4-93.1 %.
"""
from __future__ import annotations

import numpy as np

#: Parts whose labelling containment comes from their cores: the arms.
ARMS: tuple[int, ...] = (2, 3, 4, 5)
#: The thighs and the shins (part indices) of :func:`later_starts`.
THIGHS: tuple[int, ...] = (7, 9)
SHINS: tuple[int, ...] = (8, 10)
#: Default (thigh, shin) shares of their bone of :func:`later_starts`.
LABEL_STARTS: tuple[float, float] = (0.085, 0.06)
#: Default (arm core scale, other section scale) of :func:`label_sections`.
LABEL_RADII: tuple[float, float] = (0.9, 1.2)


def label_sections(section: np.ndarray, core: np.ndarray, arm_scale: float = LABEL_RADII[0], other_scale: float = LABEL_RADII[1],
                   arms: tuple[int, ...] = ARMS) -> np.ndarray:
    """Sections ``(11, 11)`` for the final labelling: ``section`` with its cross-section radii
    (columns 4, 5) times ``other_scale``, and for the ``arms`` the radii of their ``core``
    times ``arm_scale`` (the extent, centre and end radii are kept)."""
    out = np.array(section, dtype=np.float64, copy=True)
    out[:, 4:6] *= other_scale
    a = list(arms)
    out[a, 4:6] = np.asarray(core, dtype=np.float64)[a, 4:6] * arm_scale
    return out


def later_starts(section: np.ndarray, bone_length: np.ndarray, thigh: float = LABEL_STARTS[0], shin: float = LABEL_STARTS[1],
                 thighs: tuple[int, ...] = THIGHS, shins: tuple[int, ...] = SHINS) -> np.ndarray:
    """Sections ``(11, 11)`` whose ``thighs``' extent starts ``thigh`` times their bone length
    past their joint (the hip), and the ``shins``' ``shin`` times theirs (past the knee): the
    start (column 0) moves along the bone, everything else is kept. Before the start a point
    is in the overshoot, so the parent's section, which contains it, takes it."""
    out = np.array(section, dtype=np.float64, copy=True)
    L = np.asarray(bone_length, dtype=np.float64)
    for parts, share in ((thighs, thigh), (shins, shin)):
        p = list(parts)
        out[p, 0] += share * L[p]
    return out


def core_sections(core: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Sections ``(11, 11)`` for the final labelling of loose clothes: the parts' ``core``
    sections with their cross-section radii (columns 4, 5) times ``scale``."""
    out = np.array(core, dtype=np.float64, copy=True)
    out[:, 4:6] *= scale
    return out
