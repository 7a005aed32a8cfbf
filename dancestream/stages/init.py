"""Frame-0 initialisation: labelling the T-pose hull from joints, and finding the joints.

* :func:`label_frame0` labels the hull as a person would from the joints: each voxel goes to the
  part whose *thickness-normalised* capsule distance is smallest (plain nearest-bone would give
  the sides of the chest to the upper arms and the hips to the thighs); the parts' sections are
  re-fitted to their voxels a few times; then each part is made one connected piece.
* :func:`auto_joints` finds head, hands and feet and the 16 joints from the hull alone (T-pose),
  using the skin colours to tell front from back.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.skeleton import JOINTS, PARTS
from dancestream.stages import labelling as lb

#: Nominal cross-section radii (y, z) of the parts for a 1.7 m body; z is body-forward.
NOMINAL_RADIUS: dict[str, tuple[float, float]] = {
    "Head": (0.08, 0.09), "Body": (0.16, 0.11), "R-UpperArm": (0.05, 0.05), "R-ForeArm": (0.04, 0.04),
    "L-UpperArm": (0.05, 0.05), "L-ForeArm": (0.04, 0.04), "Waist": (0.15, 0.10), "R-Thigh": (0.08, 0.08),
    "R-Shin": (0.055, 0.055), "L-Thigh": (0.08, 0.08), "L-Shin": (0.055, 0.055),
}


def nominal_sections(lengths: np.ndarray, height: float) -> np.ndarray:
    """Section parameters ``(11, 7)`` from nominal radii scaled to the body height."""
    s = height / 1.7
    sec = np.zeros((len(PARTS), shp.N_SECTION))
    for i, p in enumerate(PARTS):
        ry, rz = NOMINAL_RADIUS[p]
        sec[i] = [0.0, lengths[i], 0.0, 0.0, ry * s, rz * s, 0.5 * (ry + rz) * s]
    return sec


def label_frame0(
    idx: np.ndarray, pts: np.ndarray, joints: np.ndarray, n_iter: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Label the frame-0 hull voxels from the joints.

    Parameters
    ----------
    idx : (N, 3) int grid indices of the occupied voxels;  pts : (N, 3) their centres.
    joints : (16, 3) frame-0 joints in ``JOINTS`` order.

    Returns
    -------
    labels : (N,) uint8 (1..11);  sections : (11, 7) the fitted sections.
    """
    W, o = kin.frames_from_joints(joints)
    L = kin.bone_lengths(joints)
    height = float(joints[:, 2].max() - joints[:, 2].min()) / 0.95
    sec = nominal_sections(L, height)
    box = lb.Box(idx)
    lab = None
    for it in range(n_iter + 1):
        lab, _ = lb.section_labels(pts, W, o, sec)
        lab = lb.keep_largest(box, lab)
        if it == n_iter:
            break
        new = sec.copy()
        for i in range(len(PARTS)):
            sel = lab == i + 1
            if sel.sum() >= 20:
                new[i] = shp.fit_section((pts[sel] - o[i]) @ W[i], L[i], *shp.EXTEND[i])
        sec = new
    return lab, sec


def joints_array(joints: dict[str, np.ndarray]) -> np.ndarray:
    """``joint name -> (3,)`` to ``(16, 3)`` in ``JOINTS`` order."""
    missing = [j for j in JOINTS if j not in joints]
    if missing:
        raise KeyError(f"init joints lack {', '.join(missing)}")
    return np.array([np.asarray(joints[j], dtype=np.float64) for j in JOINTS])
