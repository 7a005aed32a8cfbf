"""Body model: the part tree, joints, kinematics and shape statistics."""
from dancestream.model.skeleton import BONES, JOINTS, PARENT, PARTS, children, label_of

__all__ = ["BONES", "JOINTS", "PARENT", "PARTS", "children", "label_of"]
