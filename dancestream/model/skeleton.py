"""The 11-part body tree and its 16 joints (DESIGN section 3).

Label values are ``PARTS.index(name) + 1``; 0 means empty.
"""
from __future__ import annotations

PARTS: tuple[str, ...] = (
    "Head",
    "Body",
    "R-UpperArm",
    "R-ForeArm",
    "L-UpperArm",
    "L-ForeArm",
    "Waist",
    "R-Thigh",
    "R-Shin",
    "L-Thigh",
    "L-Shin",
)

#: Parent of each part (the tree is rooted at the Head).
PARENT: dict[str, str | None] = {
    "Head": None,
    "Body": "Head",
    "R-UpperArm": "Body",
    "R-ForeArm": "R-UpperArm",
    "L-UpperArm": "Body",
    "L-ForeArm": "L-UpperArm",
    "Waist": "Body",
    "R-Thigh": "Waist",
    "R-Shin": "R-Thigh",
    "L-Thigh": "Waist",
    "L-Shin": "L-Thigh",
}

JOINTS: tuple[str, ...] = (
    "head_top",
    "neck",
    "spine",
    "pelvis",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "r_hip",
    "r_knee",
    "r_ankle",
    "l_hip",
    "l_knee",
    "l_ankle",
)

#: Bone of each part as (origin joint, end joint); the part's local x axis points
#: from the origin to the end. Hands belong to the ForeArms, feet to the Shins.
BONES: dict[str, tuple[str, str]] = {
    "Head": ("head_top", "neck"),
    "Body": ("neck", "spine"),
    "R-UpperArm": ("r_shoulder", "r_elbow"),
    "R-ForeArm": ("r_elbow", "r_wrist"),
    "L-UpperArm": ("l_shoulder", "l_elbow"),
    "L-ForeArm": ("l_elbow", "l_wrist"),
    "Waist": ("spine", "pelvis"),
    "R-Thigh": ("r_hip", "r_knee"),
    "R-Shin": ("r_knee", "r_ankle"),
    "L-Thigh": ("l_hip", "l_knee"),
    "L-Shin": ("l_knee", "l_ankle"),
}

#: Skin-coloured regions and the part they are forced to in provisional labelling.
SKIN_ANCHORS: dict[str, str] = {"face": "Head", "r_hand": "R-ForeArm", "l_hand": "L-ForeArm"}


def label_of(part: str) -> int:
    """Label value of a part name (1..11); raises ``KeyError`` listing the names."""
    try:
        return PARTS.index(part) + 1
    except ValueError:
        raise KeyError(f"unknown part {part!r}; parts are: {', '.join(PARTS)}") from None


def children(part: str) -> list[str]:
    """Direct children of ``part`` in tree order."""
    return [p for p in PARTS if PARENT[p] == part]


def label_attrs() -> dict[str, object]:
    """CF attributes for a uint8 label array (``flag_values``/``flag_meanings``)."""
    import numpy as np

    return {
        "flag_values": np.arange(1, len(PARTS) + 1, dtype=np.uint8),
        "flag_meanings": " ".join(PARTS),
        "long_name": "body part label (0 = empty)",
    }
