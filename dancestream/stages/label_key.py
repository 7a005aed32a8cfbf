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
"""
from __future__ import annotations

import numpy as np

#: Parts whose labelling containment comes from their cores: the arms.
ARMS: tuple[int, ...] = (2, 3, 4, 5)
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


def core_sections(core: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Sections ``(11, 11)`` for the final labelling of loose clothes: the parts' ``core``
    sections with their cross-section radii (columns 4, 5) times ``scale``."""
    out = np.array(core, dtype=np.float64, copy=True)
    out[:, 4:6] *= scale
    return out
