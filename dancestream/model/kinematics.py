"""Forward kinematics of the 11-part tree (METHOD eq. 1).

Each part has a local frame ``A_W`` (rotation ``W``, origin ``o`` at its origin joint) whose x axis
runs along the bone. A part's pose relative to its parent is a rotation vector ``r`` and a joint
position ``J`` in the parent's frame::

    [R(r) J; 0 1] = A_W(parent)^-1 A_W(part),      A_W(parent of root) = I.

Non-root joint positions are fixed by the model (bone lengths, shoulder and hip offsets); only
the root (Head) has a free position. The y/z axes of every frame are fixed at frame 0 from the
body-forward direction and carried by the joint rotations, so twist is well defined.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dancestream.model.skeleton import BONES, JOINTS, PARENT, PARTS

#: Index of each part's parent (-1 for the root), in ``PARTS`` order.
PARENT_INDEX: np.ndarray = np.array(
    [-1 if PARENT[p] is None else PARTS.index(PARENT[p]) for p in PARTS], dtype=np.int64
)
#: ``CHAIN[i]`` lists the part indices from the root down to part ``i`` (inclusive).
CHAIN: list[list[int]] = []
for _i in range(len(PARTS)):
    _c, _j = [], _i
    while _j >= 0:
        _c.append(_j)
        _j = int(PARENT_INDEX[_j])
    CHAIN.append(_c[::-1])
#: ``ANCESTOR[i, a]`` is True when part ``a`` is on the chain of part ``i`` (itself included).
ANCESTOR: np.ndarray = np.zeros((len(PARTS), len(PARTS)), dtype=bool)
for _i, _c in enumerate(CHAIN):
    ANCESTOR[_i, _c] = True

BONE_ORIGIN: np.ndarray = np.array([JOINTS.index(BONES[p][0]) for p in PARTS], dtype=np.int64)
BONE_END: np.ndarray = np.array([JOINTS.index(BONES[p][1]) for p in PARTS], dtype=np.int64)


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` to matrices ``(..., 3, 3)``."""
    r = np.asarray(r, dtype=np.float64)
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(r.shape[:-1] + (3, 3))


def matrix_to_rotvec(m: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)``."""
    m = np.asarray(m, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec().reshape(m.shape[:-2] + (3,))


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]_x`` of vectors ``(..., 3)`` -> ``(..., 3, 3)``."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise ValueError("degenerate direction (two joints coincide)")
    return v / n


def body_forward(joints: np.ndarray) -> np.ndarray:
    """Unit forward direction of a body from its joints ``(16, 3)`` (horizontal, z up).

    ``forward = lateral x up`` with ``lateral`` from the right to the left shoulder.
    """
    j = np.asarray(joints, dtype=np.float64)
    lateral = j[JOINTS.index("l_shoulder")] - j[JOINTS.index("r_shoulder")]
    lateral = lateral + j[JOINTS.index("l_hip")] - j[JOINTS.index("r_hip")]
    up = np.array([0.0, 0.0, 1.0])
    f = np.cross(lateral, up)
    return _unit(f)


def frames_from_joints(joints: np.ndarray, forward: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World frames ``(W (11,3,3), o (11,3))`` of the parts from world joints ``(16, 3)``.

    x runs along each bone; z is the body-forward direction made orthogonal to x (the body's
    up direction when the bone points forward); ``y = z x x``.
    """
    j = np.asarray(joints, dtype=np.float64)
    f = body_forward(j) if forward is None else _unit(np.asarray(forward, dtype=np.float64))
    up = np.array([0.0, 0.0, 1.0])
    W = np.zeros((len(PARTS), 3, 3))
    o = j[BONE_ORIGIN].copy()
    for i in range(len(PARTS)):
        x = _unit(j[BONE_END[i]] - j[BONE_ORIGIN[i]])
        ref = f if abs(f @ x) < 0.9 else up
        z = _unit(ref - (ref @ x) * x)
        y = np.cross(z, x)
        W[i] = np.stack([x, y, z], axis=1)
    return W, o


def pose_from_frames(W: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (1): relative rotation vectors ``(11, 3)`` and joint positions in the parent frame ``(11, 3)``."""
    r = np.zeros((len(PARTS), 3))
    J = np.zeros((len(PARTS), 3))
    for i in range(len(PARTS)):
        p = PARENT_INDEX[i]
        if p < 0:
            Rrel, Jrel = W[i], o[i]
        else:
            Rrel = W[p].T @ W[i]
            Jrel = W[p].T @ (o[i] - o[p])
        r[i] = matrix_to_rotvec(Rrel)
        J[i] = Jrel
    return r, J


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """Length of every part's bone ``(11,)``."""
    j = np.asarray(joints, dtype=np.float64)
    return np.linalg.norm(j[BONE_END] - j[BONE_ORIGIN], axis=1)


def forward_kinematics(
    angles: np.ndarray, root: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World frames from a pose.

    Parameters
    ----------
    angles : (11, 3)
        Rotation vectors of each part relative to its parent (the root's relative to the world).
    root : (3,)
        World position of the root's joint (head_top).
    offsets : (11, 3)
        Joint position of each part in its parent's frame (row of the root ignored).

    Returns
    -------
    W : (11, 3, 3) world rotations (columns = local axes);  o : (11, 3) world origins.
    """
    R = rotvec_to_matrix(angles)
    W = np.zeros((len(PARTS), 3, 3))
    o = np.zeros((len(PARTS), 3))
    for i in range(len(PARTS)):
        p = PARENT_INDEX[i]
        if p < 0:
            W[i] = R[i]
            o[i] = root
        else:
            W[i] = W[p] @ R[i]
            o[i] = o[p] + W[p] @ offsets[i]
    return W, o


def joints_from_frames(W: np.ndarray, o: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """World joints ``(16, 3)``: bone origins are frame origins, bone ends ``o + L x``."""
    j = np.full((len(JOINTS), 3), np.nan)
    ends = o + W[:, :, 0] * np.asarray(lengths)[:, None]
    j[BONE_END] = ends
    j[BONE_ORIGIN] = o
    return j


def pose_joints(angles: np.ndarray, root: np.ndarray, offsets: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """World joints ``(16, 3)`` of a pose (forward kinematics then bone ends)."""
    W, o = forward_kinematics(angles, root, offsets)
    return joints_from_frames(W, o, lengths)
