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
        sec[i] = [0.0, lengths[i], 0.0, 0.0, ry * s, rz * s, 0.5 * (ry + rz) * s, 0.0, 0.0, 0.0, 0.5 * (ry + rz) * s]
    return sec


def label_frame0(
    idx: np.ndarray, pts: np.ndarray, joints: np.ndarray, n_iter: int = 0, core: float = 2.0, clamp: tuple[float, float] = (0.9, 1.15)
) -> tuple[np.ndarray, np.ndarray]:
    """Label the frame-0 hull voxels from the joints.

    Each voxel goes to the part with the smallest section key (containing section, then bone
    projection, then distance) for nominal sections scaled to the body height; then each part
    is made one connected piece. The hull is looser than the body (and garments looser
    still), so sections re-fitted to the labelled hull voxels are too wide: measured on
    synthetic takes, ``n_iter`` = 0 (nominal sections) labels the body best (98.0% against
    97.6% with a clamped re-fit and 96.2% with a free one on kimono takes).

    Parameters
    ----------
    idx : (N, 3) int grid indices of the occupied voxels;  pts : (N, 3) their centres.
    joints : (16, 3) frame-0 joints in ``JOINTS`` order.
    n_iter : int
        Re-fits of the sections to the labelled voxels within ``core`` nominal radii of each
        bone, radii kept within ``clamp`` times nominal.

    Returns
    -------
    labels : (N,) uint8 (1..11);  sections : (11, 7) the fitted sections.
    """
    W, o = kin.frames_from_joints(joints)
    L = kin.bone_lengths(joints)
    height = float(joints[:, 2].max() - joints[:, 2].min()) / 0.95
    nominal = nominal_sections(L, height)
    sec = nominal.copy()
    s = height / 1.7
    box = lb.Box(idx)
    lab = None
    for it in range(n_iter + 1):
        lab = lb.key_labels(pts, W, o, sec)
        lab = lb.keep_largest(box, lab)
        if it == n_iter:
            break
        new = sec.copy()
        for i, p in enumerate(PARTS):
            q = (pts[lab == i + 1] - o[i]) @ W[i]
            q = q[np.hypot(q[:, 1], q[:, 2]) <= core * max(NOMINAL_RADIUS[p]) * s + 0.015]
            if len(q) >= 20:
                new[i] = shp.fit_section(q, L[i], *shp.EXTEND[i])
                for c in (4, 5, 6, 10):  # the radii
                    new[i, c] = np.clip(new[i, c], clamp[0] * nominal[i, c], clamp[1] * nominal[i, c])
        sec = new
    return lab, sec


def core_sections(
    pts: np.ndarray, labels: np.ndarray, joints: np.ndarray, k: float = 1.15, slack: float = 0.015, interior: float = 0.3
) -> np.ndarray:
    """Sections ``(11, N)`` of the parts' cores: each part's voxels within ``k`` nominal radii
    (+ ``slack`` for the loose hull) of its bone, so hanging sleeves and robes do not define
    where the fit puts the bones."""
    W, o = kin.frames_from_joints(joints)
    L = kin.bone_lengths(joints)
    s = float(joints[:, 2].max() - joints[:, 2].min()) / 0.95 / 1.7
    out = nominal_sections(L, s * 1.7)
    for i, p in enumerate(PARTS):
        q = (pts[labels == i + 1] - o[i]) @ W[i]
        r = k * max(NOMINAL_RADIUS[p]) * s + slack
        core = q[np.hypot(q[:, 1], q[:, 2]) <= r]
        if len(core) >= 20:
            out[i] = shp.fit_section(core, L[i], *shp.EXTEND[i])
        # beyond a joint the neighbouring part takes over: short end radii there
        start, end = shp.EXTEND[i]
        if not start:
            out[i, 6] *= interior
        if not end:
            out[i, 10] *= interior
    return out


def foot_cores(pts: np.ndarray, labels: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Extra cores for the feet, fixed in the shins' frames: the shin voxels below the ankle,
    on an axis from the ankle along the foot. Returns ``extra_core`` (NaN rows elsewhere),
    ``extra_axes`` and ``extra_offset`` in the part frames."""
    W, o = kin.frames_from_joints(joints)
    L = kin.bone_lengths(joints)
    P = len(PARTS)
    core = np.full((P, shp.N_SECTION), np.nan)
    axes = np.tile(np.eye(3), (P, 1, 1))
    off = np.zeros((P, 3))
    for p in ("R-Shin", "L-Shin"):
        i = PARTS.index(p)
        q = (pts[labels == i + 1] - o[i]) @ W[i]
        foot = q[q[:, 0] > L[i] - 0.02]
        if len(foot) < 30:
            continue
        ank = np.array([L[i], 0.0, 0.0])
        d = foot.mean(axis=0) - ank
        d[0] = 0.0  # along the sole: perpendicular to the shin
        if np.linalg.norm(d) < 1e-3:
            continue
        x = d / np.linalg.norm(d)
        z = np.array([1.0, 0.0, 0.0])  # the foot's z runs down the shin
        y = np.cross(z, x)
        A = np.stack([x, y, z], axis=1)
        qf = (foot - ank) @ A
        sec = shp.fit_section(qf, float(np.percentile(qf[:, 0], 99.0)), True, True)
        sec[0] = min(sec[0], float(np.percentile(qf[:, 0], 1.0)))
        core[i], axes[i], off[i] = sec, A, ank
    return core, axes, off


def foot_anchors0(pts: np.ndarray, labels: np.ndarray, joints: np.ndarray, slab: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Frame-0 foot anchors: centroid of each shin's voxels within ``slab`` m of the floor, in
    the shin frame; and the slab's top height per part (NaN for non-shins)."""
    W, o = kin.frames_from_joints(joints)
    P = len(PARTS)
    anc = np.full((P, 3), np.nan)
    top = np.full(P, np.nan)
    z0 = float(pts[:, 2].min())
    for p in ("R-Shin", "L-Shin"):
        i = PARTS.index(p)
        sel = (labels == i + 1) & (pts[:, 2] < z0 + slab)
        if sel.sum() >= 20:
            anc[i] = W[i].T @ (pts[sel].mean(axis=0) - o[i])
            top[i] = z0 + slab
    return anc, top


def two_blobs(pts: np.ndarray, idx: np.ndarray, top: float, min_share: float = 0.25) -> np.ndarray | None:
    """Centroids ``(2, 3)`` of the two largest 6-connected blobs of the hull voxels (centres
    ``pts``, indices ``idx``) below height ``top`` (m), largest first; None as
    :func:`~dancestream.stages.labelling.two_largest_below` (under 40 voxels, or the second
    blob under ``min_share`` of the first)."""
    blobs = lb.two_largest_below(pts, idx, top, min_share=min_share)
    if blobs is None:
        return None
    sel, c, big = blobs
    return np.array([pts[sel][c == b].mean(axis=0) for b in big])


def feet_observed(pts: np.ndarray, idx: np.ndarray, model, W: np.ndarray, o: np.ndarray, gate: float = 0.15,
                  lateral: float = 0.0) -> np.ndarray | None:
    """Centroids ``(11, 3)`` of the two connected blobs of hull voxels below the frame-0 slab
    height (the feet and lower shins, visible below a robe), matched to the predicted foot
    anchors; None when the feet are not two separate blobs near their predictions.

    With ``lateral`` > 0 the blobs are matched by their order along the posed hip line instead
    (the right foot on the right hip's side) when they lie more than ``lateral`` m apart along
    it: legs the fit let cross under a robe would otherwise take each other's feet and keep
    them."""
    shins = np.flatnonzero(np.isfinite(model.slab_top))
    if len(shins) != 2:
        return None
    cent = two_blobs(pts, idx, float(np.nanmax(model.slab_top)))
    if cent is None:
        return None
    pred = np.array([o[i] + W[i] @ model.foot_anchor[i] for i in shins])
    d = np.linalg.norm(pred[:, None] - cent[None], axis=2)
    if d[0, 0] + d[1, 1] <= d[0, 1] + d[1, 0]:
        match = (0, 1)
    else:
        match = (1, 0)
    if lateral > 0:
        hips = [int(kin.PARENT_INDEX[i]) for i in shins]  # the thighs' joints are the hips
        lat = o[hips[0]] - o[hips[1]]
        lat[2] = 0.0
        n = float(np.linalg.norm(lat))
        if n > 1e-6:
            side = (cent - 0.5 * (o[hips[0]] + o[hips[1]])) @ (lat / n)  # toward shins[0]'s hip
            if abs(side[0] - side[1]) > lateral:
                match = (0, 1) if side[0] > side[1] else (1, 0)
    out = np.full((len(PARTS), 3), np.nan)
    for k, i in enumerate(shins):
        if d[k, match[k]] < gate:
            out[i] = cent[match[k]]
    return out


def joints_array(joints: dict[str, np.ndarray]) -> np.ndarray:
    """``joint name -> (3,)`` to ``(16, 3)`` in ``JOINTS`` order."""
    missing = [j for j in JOINTS if j not in joints]
    if missing:
        raise KeyError(f"init joints lack {', '.join(missing)}")
    return np.array([np.asarray(joints[j], dtype=np.float64) for j in JOINTS])
