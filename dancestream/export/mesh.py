"""Per-frame meshes of the hull (marching cubes) with vertex colours, as OBJ or glTF 2.0.

The surface is the 0.5 level set of the (lightly smoothed) occupancy, from
``skimage.measure.marching_cubes``; each vertex takes the colour of the nearest surface voxel.
Both formats are written Y-up as their tools expect (glTF requires it; Blender's OBJ importer
assumes it): world ``(x, y, z)`` (z up, metres) becomes ``(x, z, -y)``.

* OBJ: ``v x y z r g b`` (colours in [0, 1], the common vertex-colour extension) and
  ``f a b c`` (1-based); one ``o`` object per part with ``--per-part``.
* glTF: a single ``.glb`` (or ``.gltf`` with the buffer embedded as a data URI) with one mesh
  primitive per object: ``POSITION`` (float, with min/max), ``NORMAL``, ``COLOR_0`` (float RGB)
  and ``indices`` (uint32).
"""
from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import dancestream.query  # noqa: F401  (registers the .dance accessor)
from dancestream.errors import DanceError, StoreError

Z_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass
class Mesh:
    """A triangle mesh in world metres (z up): vertices ``(V, 3)``, faces ``(F, 3)``, normals, colours ``(V, 3)`` uint8."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colours: np.ndarray

    def y_up(self) -> "Mesh":
        return Mesh(self.name, self.vertices @ Z_TO_Y_UP.T, self.faces, self.normals @ Z_TO_Y_UP.T, self.colours)


def marching_cubes(mask: np.ndarray, lo: np.ndarray, voxel: float, smooth: float = 0.7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface of a boolean voxel mask: vertices (world m), faces, normals.

    Parameters
    ----------
    mask : (X, Y, Z) bool
    lo : (3,) float
        World position of the grid's lower corner (voxel ``i`` has its centre at ``lo + (i + 0.5) * voxel``).
    voxel : float
    smooth : float
        Gaussian sigma (voxels) applied to the occupancy before contouring; 0 for none.
    """
    from scipy import ndimage

    try:
        from skimage import measure
    except ImportError:
        raise DanceError("mesh export needs scikit-image (pip install scikit-image)") from None

    if not mask.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3))
    idx = np.argwhere(mask)
    a = idx.min(axis=0)
    b = idx.max(axis=0) + 1
    sub = np.pad(mask[a[0]:b[0], a[1]:b[1], a[2]:b[2]].astype(np.float32), 2)  # sub index s = grid index a + s - 2
    if smooth > 0:
        sub = ndimage.gaussian_filter(sub, smooth)
    level = 0.5 if smooth <= 0 else min(0.5, float(sub.max()) * 0.5)
    verts, faces, normals, _ = measure.marching_cubes(sub, level=level, spacing=(voxel,) * 3, allow_degenerate=False)
    verts = np.asarray(lo) + (verts / voxel + a - 2 + 0.5) * voxel
    # normals point outward; faces come wound clockwise seen from outside: flip to counter-clockwise
    return verts, faces[:, ::-1].astype(np.int64), normals


def vertex_colours(vertices: np.ndarray, points: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Colour of the nearest coloured point for each vertex (grey when there are none)."""
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return np.full((len(vertices), 3), 180, np.uint8)
    _, i = cKDTree(points).query(vertices)
    return np.asarray(colours, np.uint8)[i]


def frame_meshes(tree, frame: int, per_part: bool = False, smooth: float = 0.7) -> list[Mesh]:
    """Meshes of one frame: the whole hull, or one per labelled part."""
    acc = tree.dance
    full = acc.voxels(frame)
    grid = acc.grid
    idx = grid.index(full.points)
    surf = full.surface & (full.colours.any(axis=1) if full.has_colour else True)
    cpts, ccol = full.points[surf], full.colours[surf]
    if not full.has_colour:
        ccol = np.full((len(cpts), 3), 180, np.uint8)
    groups: list[tuple[str, np.ndarray]] = []
    if per_part:
        if not full.has_labels:
            raise StoreError(f"frame {frame} is not done for 'labels': cannot split the mesh per part")
        from dancestream.model.skeleton import PARTS

        for k, p in enumerate(PARTS, start=1):
            groups.append((p, full.labels == k))
    else:
        groups.append(("hull", np.ones(len(full.points), bool)))
    out = []
    for name, keep in groups:
        mask = np.zeros(grid.shape, bool)
        mask[tuple(idx[keep].T)] = True
        v, f, n = marching_cubes(mask, np.asarray(grid.lo), grid.voxel, smooth)
        if len(f) == 0:
            continue
        if per_part:
            sel = keep[surf]
            col = vertex_colours(v, cpts[sel], ccol[sel]) if sel.any() else vertex_colours(v, cpts, ccol)
        else:
            col = vertex_colours(v, cpts, ccol)
        out.append(Mesh(f"{name}_frame{frame:06d}", v, f, n, col))
    if not out:
        raise StoreError(f"frame {frame}: the hull is empty, no mesh")
    return out


# --------------------------------------------------------------------------- OBJ


def write_obj(meshes: list[Mesh], out: Path, y_up: bool = True) -> Path:
    """Write meshes to one OBJ with per-vertex colours (``v x y z r g b``)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w") as fh:
        fh.write("# dancestream mesh: metres, " + ("Y up (world x, z, -y)" if y_up else "world axes (z up)") + "\n")
        base = 1
        for m in meshes:
            m = m.y_up() if y_up else m
            fh.write(f"o {m.name}\n")
            cols = m.colours.astype(np.float64) / 255.0
            np.savetxt(fh, np.hstack([m.vertices, cols]), fmt="v %.6f %.6f %.6f %.4f %.4f %.4f")
            np.savetxt(fh, m.normals, fmt="vn %.5f %.5f %.5f")
            ff = m.faces + base
            np.savetxt(fh, np.stack([ff[:, 0], ff[:, 0], ff[:, 1], ff[:, 1], ff[:, 2], ff[:, 2]], axis=1), fmt="f %d//%d %d//%d %d//%d")
            base += len(m.vertices)
    return out


# --------------------------------------------------------------------------- glTF


def _pad4(b: bytes, fill: bytes = b"\x00") -> bytes:
    return b + fill * ((4 - len(b) % 4) % 4)


def gltf_document(meshes: list[Mesh], y_up: bool = True) -> tuple[dict, bytes]:
    """The glTF JSON and its binary buffer for meshes (one mesh node per Mesh)."""
    blob = bytearray()
    views, accessors, gmeshes, nodes = [], [], [], []

    def add(arr: np.ndarray, target: int | None, comp: int, typ: str, minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        off = len(blob)
        blob.extend(_pad4(data))
        view = {"buffer": 0, "byteOffset": off, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": int(len(arr)), "type": typ}
        if minmax:
            acc["min"] = [float(v) for v in arr.min(axis=0)]
            acc["max"] = [float(v) for v in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    for m in meshes:
        m = m.y_up() if y_up else m
        pos = m.vertices.astype(np.float32)
        nrm = m.normals.astype(np.float32)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        col = (m.colours.astype(np.float32) / 255.0)
        ind = m.faces.astype(np.uint32).reshape(-1)
        a_pos = add(pos, 34962, 5126, "VEC3", minmax=True)
        a_nrm = add(nrm, 34962, 5126, "VEC3")
        a_col = add(col, 34962, 5126, "VEC3")
        a_ind = add(ind, 34963, 5125, "SCALAR")
        gmeshes.append({"name": m.name, "primitives": [{"attributes": {"POSITION": a_pos, "NORMAL": a_nrm, "COLOR_0": a_col},
                                                        "indices": a_ind, "mode": 4}]})
        nodes.append({"mesh": len(gmeshes) - 1, "name": m.name})
    doc = {
        "asset": {"version": "2.0", "generator": "dancestream"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": gmeshes,
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    return doc, bytes(blob)


def write_gltf(meshes: list[Mesh], out: Path, y_up: bool = True) -> Path:
    """Write meshes as ``.glb`` (binary) or ``.gltf`` (JSON with an embedded data-URI buffer)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc, blob = gltf_document(meshes, y_up)
    if out.suffix.lower() == ".gltf":
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
        out.write_text(json.dumps(doc))
        return out
    if out.suffix.lower() != ".glb":
        raise DanceError(f"{out}: glTF output must end in .glb or .gltf")
    js = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    bn = _pad4(blob)
    total = 12 + 8 + len(js) + 8 + len(bn)
    with open(out, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, total))
        fh.write(struct.pack("<I4s", len(js), b"JSON") + js)
        fh.write(struct.pack("<I4s", len(bn), b"BIN\x00") + bn)
    return out
