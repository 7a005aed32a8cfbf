"""The fitted skeleton as a BVH (Biovision Hierarchy) file.

The HIERARCHY is the body-model tree (DESIGN section 3), one BVH joint per part, rooted at the
``Head`` as in the method. A part's BVH joint sits at the origin joint of its bone (``Head`` at
``head_top``, ``Body`` at ``neck``, ``R-UpperArm`` at ``r_shoulder``, ...); its children's
OFFSETs are the rest-pose vectors from it to their origins, and ``End Site`` s carry the bone
ends no part starts from (``pelvis`` under ``Waist``, wrists and ankles).

* Rest pose: the joint positions of the store's first fitted frame (frame 0's T-pose), the
  same for every export of a store; rotations are relative to it (all zero at that frame).
* Channels: the root has ``Xposition Yposition Zposition Zrotation Xrotation Yrotation`` (its
  OFFSET is 0, so positions are absolute); every other joint ``Zrotation Xrotation Yrotation``,
  in degrees; a joint's rotation matrix is ``Rz @ Rx @ Ry``.
* Rotations come from ``pose/joint_position``: a part with three or more non-collinear fixed
  joints (Body: neck, spine, shoulders; Waist: spine, pelvis, hips) gets the best rigid fit
  (Kabsch); a part with a single bone direction gets the shortest rotation carrying its
  parent-rotated rest direction onto the current one (no invented twist).
* Axes: BVH is Y-up, so world ``(x, y, z)`` (z up) is written as ``(x, z, -y)``; units metres
  (in Blender: import with the default "-Z forward, Y up" and scale 1).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

import dancestream.query  # noqa: F401  (registers the .dance accessor)
from dancestream.errors import StoreError
from dancestream.model.skeleton import BONES, JOINTS, PARENT, PARTS, children

#: World (z up) to BVH (y up): (x, y, z) -> (x, z, -y).
Z_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
ROOT = next(p for p in PARTS if PARENT[p] is None)
_J = {j: i for i, j in enumerate(JOINTS)}


def fixed_points(part: str) -> list[str]:
    """Joints fixed in ``part``'s frame: its bone's ends and its children's origins (origin first)."""
    out = list(BONES[part])
    for c in children(part):
        if BONES[c][0] not in out:
            out.append(BONES[c][0])
    return out


def end_sites(part: str) -> list[str]:
    """Fixed joints of ``part`` that are no child's origin (written as End Sites)."""
    starts = {BONES[c][0] for c in children(part)}
    return [j for j in fixed_points(part)[1:] if j not in starts]


def _shortest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest rotation matrix taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()


def world_rotations(joints: np.ndarray, rest: np.ndarray) -> dict[str, np.ndarray]:
    """Rotation of each part from the rest pose to ``joints`` (both ``(16, 3)``), parents first."""
    out: dict[str, np.ndarray] = {}
    for p in PARTS:
        pts = fixed_points(p)
        o = _J[pts[0]]
        a = np.array([rest[_J[j]] - rest[o] for j in pts[1:]])
        b = np.array([joints[_J[j]] - joints[o] for j in pts[1:]])
        parent = np.eye(3) if PARENT[p] is None else out[PARENT[p]]
        if len(a) >= 2 and np.linalg.matrix_rank(a, tol=1e-6 * max(1.0, np.abs(a).max())) >= 2:
            out[p] = Rotation.align_vectors(b, a)[0].as_matrix()
        else:
            d0 = parent @ a[0]
            out[p] = _shortest(d0, b[0]) @ parent
    return out


def motion(joint_positions: np.ndarray, rest: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rest pose and MOTION rows for joint positions ``(F, 16, 3)`` (already in BVH axes).

    Returns
    -------
    rest : (16, 3)
    rows : (F, 3 + 3 * 11)
        Root position, then ``Z X Y`` Euler angles (degrees) per part in hierarchy order.
    """
    jp = np.asarray(joint_positions, float)
    rest = jp[0] if rest is None else np.asarray(rest, float)
    if rest.shape != jp.shape[1:] or not np.isfinite(rest).all():
        raise StoreError(f"rest pose must be finite ({len(JOINTS)}, 3), got {rest.shape}")
    order = hierarchy_order()
    rows = np.zeros((len(jp), 3 + 3 * len(order)))
    for f, j in enumerate(jp):
        W = world_rotations(j, rest)
        rows[f, :3] = j[_J[BONES[ROOT][0]]]
        for k, p in enumerate(order):
            L = W[p] if PARENT[p] is None else W[PARENT[p]].T @ W[p]
            rows[f, 3 + 3 * k: 6 + 3 * k] = Rotation.from_matrix(L).as_euler("ZXY", degrees=True)
    return rest, rows


def hierarchy_order() -> list[str]:
    """Parts in the depth-first order of the HIERARCHY section (the order of MOTION channels)."""
    out: list[str] = []

    def visit(p: str) -> None:
        out.append(p)
        for c in children(p):
            visit(c)

    visit(ROOT)
    return out


def hierarchy(rest: np.ndarray) -> str:
    """The HIERARCHY section for rest joint positions ``(16, 3)`` (BVH axes)."""
    lines = ["HIERARCHY"]

    def fmt(v) -> str:
        return " ".join(f"{x:.6f}" for x in v)

    def visit(p: str, depth: int) -> None:
        ind = "  " * depth
        o = rest[_J[BONES[p][0]]]
        if PARENT[p] is None:
            lines.append(f"ROOT {p}")
            lines.append("{")
            lines.append("  OFFSET 0.000000 0.000000 0.000000")
            lines.append("  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            po = rest[_J[BONES[PARENT[p]][0]]]
            lines.append(f"{ind}JOINT {p}")
            lines.append(f"{ind}{{")
            lines.append(f"{ind}  OFFSET {fmt(o - po)}")
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        for e in end_sites(p):
            lines.extend([f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {fmt(rest[_J[e]] - o)}", f"{ind}  }}"])
        for c in children(p):
            visit(c, depth + 1)
        lines.append(f"{ind}}}")

    visit(ROOT, 0)
    return "\n".join(lines)


def bvh_text(joint_positions: np.ndarray, fps: float, y_up: bool = True, rest: np.ndarray | None = None) -> str:
    """A complete BVH file for world joint positions ``(F, 16, 3)`` (metres, z up)."""
    jp = np.asarray(joint_positions, float)
    if jp.ndim != 3 or jp.shape[1:] != (len(JOINTS), 3) or len(jp) == 0:
        raise StoreError(f"joint positions must be (frames, {len(JOINTS)}, 3), got {jp.shape}")
    if not np.isfinite(jp).all():
        raise StoreError("joint positions contain NaN (a frame that is not done?)")
    if y_up:
        jp = jp @ Z_TO_Y_UP.T
        rest = None if rest is None else np.asarray(rest, float) @ Z_TO_Y_UP.T
    rest, rows = motion(jp, rest)
    out = [hierarchy(rest), "MOTION", f"Frames: {len(rows)}", f"Frame Time: {1.0 / float(fps):.6f}"]
    out += [" ".join(f"{v:.6f}" for v in r) for r in rows]
    return "\n".join(out) + "\n"


def write_bvh(tree, out: Path, frames: Sequence[int] | None = None, y_up: bool = True) -> Path:
    """Write the fitted skeleton of a store's done pose frames as BVH; returns the path.

    Parameters
    ----------
    tree : xarray.DataTree
        An opened store (``dancestream.open``).
    out : Path
        Output ``.bvh`` file.
    frames : sequence of int, optional
        Frames to export (default: all done pose frames); they must all be done and
        consecutive (a BVH has one motion line per frame at a fixed frame time).
    """
    acc = tree.dance
    if not acc.has("pose", "joint_position"):
        raise StoreError("the store has no pose/joint_position (run the fitting stage first)")
    done = acc.done_frames("pose")
    sel = np.asarray(done if frames is None else frames, dtype=np.int64)
    if len(sel) == 0:
        raise StoreError("no pose frame is done: nothing to export as BVH")
    missing = sorted(set(sel.tolist()) - set(done.tolist()))
    if missing:
        raise StoreError(f"frames {missing[:5]}{'...' if len(missing) > 5 else ''} are not done for 'pose'; "
                         f"choose --frames within the done ones")
    if len(sel) > 1 and np.any(np.diff(sel) != 1):
        raise StoreError("BVH needs consecutive frames; the selected done pose frames have gaps (use --frames a:b)")
    jp = tree["pose"]["joint_position"].isel(frame=[acc.index(int(f)) for f in sel]).values
    rest = acc.joint_positions(int(done[0]))  # the first fitted frame (frame 0's T-pose) for every export
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(bvh_text(np.asarray(jp, float), acc.fps, y_up=y_up, rest=rest))
    return out
