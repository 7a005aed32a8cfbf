"""Coloured voxels as PLY point clouds (binary little-endian) and CSV.

Each vertex is a voxel centre in world metres (z up, as stored) with ``x, y, z`` (float32),
``red, green, blue`` (uchar) and ``label`` (uchar: 0 unlabelled, 1..11 the parts in
:data:`dancestream.model.skeleton.PARTS` order).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

import dancestream.query  # noqa: F401  (registers the .dance accessor)
from dancestream.model.skeleton import PARTS

PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1")])


def ply_bytes(points: np.ndarray, colours: np.ndarray, labels: np.ndarray | None = None, comments: Sequence[str] = ()) -> bytes:
    """A binary little-endian PLY of points ``(N, 3)``, colours ``(N, 3)`` uint8 and labels ``(N,)``."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(points)
    rec = np.empty(n, PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    colours = np.asarray(colours, np.uint8).reshape(-1, 3)
    rec["red"], rec["green"], rec["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    rec["label"] = 0 if labels is None else np.asarray(labels, np.uint8)
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in comments]
    head += [f"comment label 0 = empty; {' '.join(f'{i}={p}' for i, p in enumerate(PARTS, 1))}"]
    head += [f"element vertex {n}"]
    head += [f"property {t} {name}" for name, t in
             (("x", "float"), ("y", "float"), ("z", "float"), ("red", "uchar"), ("green", "uchar"), ("blue", "uchar"), ("label", "uchar"))]
    head += ["end_header"]
    return ("\n".join(head) + "\n").encode("ascii") + rec.tobytes()


def write_ply(out: Path, points: np.ndarray, colours: np.ndarray, labels: np.ndarray | None = None,
              comments: Sequence[str] = ()) -> Path:
    """Write a PLY point cloud (see :func:`ply_bytes`); returns the path."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(ply_bytes(points, colours, labels, comments))
    return out


def write_csv(out: Path, points: np.ndarray, colours: np.ndarray, labels: np.ndarray | None = None,
              surface: np.ndarray | None = None) -> Path:
    """Write voxels as CSV with a header: ``x,y,z,r,g,b,label,surface``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = len(points)
    lab = np.zeros(n, np.int64) if labels is None else np.asarray(labels, np.int64)
    srf = np.ones(n, np.int64) if surface is None else np.asarray(surface, np.int64)
    table = np.column_stack([np.asarray(points, float), np.asarray(colours, np.int64), lab, srf])
    np.savetxt(out, table, delimiter=",", header="x,y,z,r,g,b,label,surface", comments="",
               fmt=["%.5f"] * 3 + ["%d"] * 5)
    return out


def export_frames(tree, out_dir: Path, frames: Sequence[int], per_part: bool = False, interior: bool = False) -> list[Path]:
    """Write one PLY per frame (or per frame and part) of a store's voxels.

    Surface voxels only by default (the coloured ones); ``interior=True`` adds the inside
    voxels, coloured from their nearest surface voxel. Files are ``frame_000010.ply`` or
    ``frame_000010_L-ForeArm.ply``.
    """
    from dancestream.query import _fill_interior

    acc = tree.dance
    out_dir = Path(out_dir)
    written = []
    for f in frames:
        vox = acc.voxels(int(f), surface_only=not interior)
        cols = vox.colours
        if interior and vox.has_colour:
            cols = _fill_interior(vox.points, vox.surface, cols)
        note = [f"dancestream frame {int(f)}; voxel centres in world metres, z up; voxel {vox.voxel:g} m",
                "colours observed" if vox.has_colour else "no colour at this frame"]
        if per_part:
            if not vox.has_labels:
                from dancestream.errors import StoreError

                raise StoreError(f"frame {int(f)} is not done for 'labels': cannot export per part")
            for k, p in enumerate(PARTS, start=1):
                keep = vox.labels == k
                written.append(write_ply(out_dir / f"frame_{int(f):06d}_{p}.ply", vox.points[keep], cols[keep],
                                         vox.labels[keep], note + [f"part {p}"]))
        else:
            written.append(write_ply(out_dir / f"frame_{int(f):06d}.ply", vox.points, cols, vox.labels, note))
    return written
