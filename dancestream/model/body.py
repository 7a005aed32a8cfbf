"""The body model as stored in the ``model`` group: bones, shapes, sections, skin anchors."""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from dancestream.model import kinematics as kin
from dancestream.model import shape as shp
from dancestream.model.skeleton import JOINTS, PARTS, SKIN_ANCHORS, label_of

#: Anchor names in store order and the index of the part each one belongs to.
ANCHORS: tuple[str, ...] = tuple(SKIN_ANCHORS)
ANCHOR_PART: np.ndarray = np.array([label_of(SKIN_ANCHORS[a]) - 1 for a in ANCHORS], dtype=np.int64)


@dataclass
class BodyModel:
    """Per-part constants from frame 0 (arrays indexed by part in ``PARTS`` order).

    Attributes
    ----------
    joint_offset : (11, 3) joint position in the parent's frame (the root's row: frame-0 world).
    bone_length : (11,) metres.
    rest_angle : (11, 3) frame-0 joint angles (rotation vectors relative to the parent).
    shape_centroid, shape_axes, shape_variance : (11, 3), (11, 3, 3), (11, 3) eq. (2), local frame.
    volume_ratio : (11,) share of the frame-0 labelled volume.
    section : (11, 11) capsule sections for labelling (see :mod:`dancestream.model.shape`).
    core : (11, 11) sections of the parts' cores (without loose garments) for the pose fit.
    core_weight : (11,) voxels each core explains at frame 0 (to tell a lost part).
    extra_core, extra_axes, extra_offset : (11, 11), (11, 3, 3), (11, 3) a second core fixed
        in the part's frame (the feet of the shins; NaN rows for parts without one).
    foot_anchor : (11, 3) centroid of the shin's voxels near the floor, in the shin frame (NaN
        for other parts); slab_top : (11,) height below which they were taken.
    skin_offset : (11, 3) skin-anchor centroid in its part's frame (NaN for parts without one).
    skin_size : (11,) voxels in the anchor's skin region at frame 0 (0 without one).
    skin_colour : (11, 3) mean RGB of the anchor's skin region at frame 0.
    """

    joint_offset: np.ndarray
    bone_length: np.ndarray
    rest_angle: np.ndarray
    shape_centroid: np.ndarray
    shape_axes: np.ndarray
    shape_variance: np.ndarray
    volume_ratio: np.ndarray
    section: np.ndarray
    core: np.ndarray
    core_weight: np.ndarray
    extra_core: np.ndarray
    extra_axes: np.ndarray
    extra_offset: np.ndarray
    foot_anchor: np.ndarray
    slab_top: np.ndarray
    skin_offset: np.ndarray
    skin_size: np.ndarray
    skin_colour: np.ndarray

    def to_store(self) -> dict[str, np.ndarray]:
        """``{"model/<field>": array}``."""
        return {f"model/{f.name}": np.asarray(getattr(self, f.name), dtype=np.float64) for f in fields(self)}

    @classmethod
    def from_store(cls, d: dict[str, np.ndarray]) -> "BodyModel":
        return cls(**{f.name: np.asarray(d[f"model/{f.name}"], dtype=np.float64) for f in fields(cls)})

    @staticmethod
    def store_dims() -> dict[str, tuple[tuple[str, ...], dict[str, int]]]:
        """Dimensions (and extra sizes) of each stored field."""
        return {
            "joint_offset": (("part", "xyz"), {}),
            "bone_length": (("part",), {}),
            "rest_angle": (("part", "xyz"), {}),
            "shape_centroid": (("part", "xyz"), {}),
            "shape_axes": (("part", "xyz", "xyz2"), {"xyz2": 3}),
            "shape_variance": (("part", "xyz"), {}),
            "volume_ratio": (("part",), {}),
            "section": (("part", "section"), {"section": shp.N_SECTION}),
            "core": (("part", "section"), {"section": shp.N_SECTION}),
            "core_weight": (("part",), {}),
            "extra_core": (("part", "section"), {"section": shp.N_SECTION}),
            "extra_axes": (("part", "xyz", "xyz2"), {"xyz2": 3}),
            "extra_offset": (("part", "xyz"), {}),
            "foot_anchor": (("part", "xyz"), {}),
            "slab_top": (("part",), {}),
            "skin_offset": (("part", "xyz"), {}),
            "skin_size": (("part",), {}),
            "skin_colour": (("part", "channel"), {}),
        }

    # ------------------------------------------------------------------ kinematics helpers
    def frames(self, angles: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World frames ``(W, o)`` of a pose."""
        return kin.forward_kinematics(angles, root, self.joint_offset)

    def joints(self, angles: np.ndarray, root: np.ndarray) -> np.ndarray:
        """World joints ``(16, 3)`` of a pose."""
        W, o = self.frames(angles, root)
        return kin.joints_from_frames(W, o, self.bone_length)

    def ellipsoids(self, W: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World centroids and axes of all parts for frames ``(W, o)``."""
        return shp.world_ellipsoids(W, o, self.shape_centroid, self.shape_axes)


def model_from_labels(
    joints: np.ndarray, points: np.ndarray, labels: np.ndarray, forward: np.ndarray | None = None
) -> tuple[BodyModel, np.ndarray, np.ndarray]:
    """Build the model from frame-0 joints ``(16, 3)`` and labelled voxels (eq. 1 and 2).

    Returns the model (skin fields empty), the frame-0 angles ``(11, 3)`` and root ``(3,)``.
    """
    W, o = kin.frames_from_joints(joints, forward)
    r, J = kin.pose_from_frames(W, o)
    L = kin.bone_lengths(joints)
    P = len(PARTS)
    g = np.zeros((P, 3))
    T = np.tile(np.eye(3), (P, 1, 1))
    V = np.full((P, 3), 1e-4)
    sec = np.zeros((P, shp.N_SECTION))
    vol = np.zeros(P)
    for i in range(P):
        pts = points[labels == i + 1]
        vol[i] = len(pts)
        if len(pts) >= 4:
            gw, ew, V[i] = shp.pca_shape(pts)
            g[i], T[i] = shp.shape_to_local(gw, ew, W[i], o[i])
            sec[i] = shp.fit_section((pts - o[i]) @ W[i], L[i], *shp.EXTEND[i])
        else:
            g[i] = np.array([L[i] / 2, 0, 0])
            sec[i] = np.array([0, L[i], 0, 0, 0.03, 0.03, 0.03, 0, 0, 0, 0.03])
    model = BodyModel(
        joint_offset=J,
        bone_length=L,
        rest_angle=r,
        shape_centroid=g,
        shape_axes=T,
        shape_variance=V,
        volume_ratio=vol / max(vol.sum(), 1.0),
        section=sec,
        core=sec.copy(),
        core_weight=vol.copy(),
        extra_core=np.full((P, shp.N_SECTION), np.nan),
        extra_axes=np.tile(np.eye(3), (P, 1, 1)),
        extra_offset=np.zeros((P, 3)),
        foot_anchor=np.full((P, 3), np.nan),
        slab_top=np.full(P, np.nan),
        skin_offset=np.full((P, 3), np.nan),
        skin_size=np.zeros(P),
        skin_colour=np.zeros((P, 3)),
    )
    return model, r, o[0].copy()


__all__ = ["ANCHORS", "ANCHOR_PART", "BodyModel", "model_from_labels", "JOINTS"]
