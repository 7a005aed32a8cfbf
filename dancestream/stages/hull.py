"""The visual hull: a voxel is occupied when its centre projects inside every silhouette.

:func:`carve` is coarse to fine: top blocks, then their sub-blocks, down to voxels. For each
camera a block is *empty* (no silhouette pixel in the box of its voxels' pixels: carved),
*full* (every pixel of the box is silhouette and every voxel is on the image: that camera needs
no finer test) or *mixed*; only blocks mixed in some camera are refined, and only against the
cameras where they are mixed. Box counts come from summed-area tables (``cv2.integral``). The
boxes are computed from the real projected voxel centres (:mod:`dancestream.stages.hull_lut`),
so the result equals projecting every voxel centre and AND-ing the silhouettes.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from dancestream.engine.stage import Context, FrameStage, Var
from dancestream.errors import GraphError
from dancestream.stages.hull_lut import HullLUT, build_lut


def _fill_blocks(out: np.ndarray, origins: np.ndarray, size: int) -> None:
    """Set the ``size^3`` cubes at voxel ``origins`` ``(n, 3)`` (multiples of ``size``) to True."""
    if len(origins) == 0:
        return
    X, Y, Z = out.shape
    view = out.reshape(X // size, size, Y // size, size, Z // size, size)
    o = origins // size
    view[o[:, 0], :, o[:, 1], :, o[:, 2], :] = True


def carve(masks: np.ndarray, lut: HullLUT) -> np.ndarray:
    """Visual hull of one frame.

    Parameters
    ----------
    masks : (C, H, W) bool
        Silhouettes, in the cameras' order of :func:`build_lut`.
    lut : HullLUT

    Returns
    -------
    (X, Y, Z) bool
        Occupancy on the grid.
    """
    C = len(lut.pixels)
    H, W = lut.image_hw
    if masks.shape != (C, H, W):
        raise ValueError(f"masks have shape {masks.shape}, expected {(C, H, W)}")
    m8 = np.ascontiguousarray(masks).view(np.uint8) if masks.dtype == bool else (masks != 0).astype(np.uint8)
    sat = [cv2.integral(m8[c], sdepth=cv2.CV_32S).reshape(-1) for c in range(C)]
    flat = np.empty((C, H * W + 1), dtype=np.uint8)
    flat[:, : H * W] = m8.reshape(C, -1)
    flat[:, H * W] = 1 if lut.keep_outside else 0

    out = np.zeros(lut.padded, dtype=bool)
    B = lut.block
    ids = np.arange(len(lut.block_ids), dtype=np.int64)  # block index at the current level
    mixed = np.ones((len(ids), C), dtype=bool)
    for li, size in enumerate(lut.sizes):
        nsub = (B // size) ** 3
        if size == 1:
            tab = lut.pixels
        else:
            lv = lut.levels[li]
        for c in range(C):
            if len(ids) == 0:
                break
            sub = np.flatnonzero(mixed[:, c])
            if len(sub) == 0:
                continue
            bid = ids[sub]
            if size == 1:
                inside = flat[c][tab[c][bid]].view(bool)
                empty, full = ~inside, inside
            else:
                s = sat[c]
                cr = lv.corners[c][bid]
                cnt = s[cr[:, 3]] - s[cr[:, 1]] - s[cr[:, 2]] + s[cr[:, 0]]
                if lut.keep_outside:
                    empty = cnt == lv.special[c][bid]
                    full = cnt == lv.area[c][bid]
                else:
                    empty = cnt == 0
                    full = cnt == lv.special[c][bid]
            mixed[sub[full], c] = False
            if empty.any():
                keep = np.ones(len(ids), dtype=bool)
                keep[sub[empty]] = False
                ids, mixed = ids[keep], mixed[keep]
        done = ~mixed.any(axis=1)
        fin = ids[done]
        if len(fin):
            k, j = np.divmod(fin, nsub)
            _fill_blocks(out, lut.origin[k] + lut.local[size][j], size)
        if size == 1:
            break
        ids, mixed = ids[~done], mixed[~done]
        r = (size // lut.sizes[li + 1]) ** 3
        ids = (ids[:, None] * r + np.arange(r)).reshape(-1)
        mixed = np.repeat(mixed, r, axis=0)
    X, Y, Z = lut.shape
    if out.shape != (X, Y, Z):
        out = np.ascontiguousarray(out[:X, :Y, :Z])
    return out


class CarveHull(FrameStage):
    """``hull.carve``: the visual hull from the silhouettes (all cameras must agree).

    Parameters
    ----------
    keep_outside : bool
        Keep voxels whose centre projects off an image (default False: carve them).
    block : int
        Top block edge in voxels, a power of two (default 8).
    """

    name = "hull.carve"
    inputs = ("silhouettes/mask",)
    version = "1"

    def __init__(self, **params: Any) -> None:
        known = {"keep_outside", "block"}
        bad = set(params) - known
        if bad:
            raise GraphError(f"hull.carve: unknown parameter(s) {sorted(bad)}; known: {sorted(known)}")
        keep = params.get("keep_outside", False)
        if not isinstance(keep, bool):
            raise GraphError(f"hull.carve: keep_outside must be true or false, got {keep!r}")
        block = params.get("block", 8)
        if not isinstance(block, int) or isinstance(block, bool) or block < 1 or block > 64 or block & (block - 1):
            raise GraphError(f"hull.carve: block must be a power of two from 1 to 64, got {block!r}")
        super().__init__(keep_outside=keep, block=block)

    def outputs(self, ctx: Context) -> dict[str, Var]:
        return {"hull/occupancy": Var(("x", "y", "z"), "bool", attrs={
            "units": "1", "long_name": "visual hull occupancy",
            "description": "voxel centre projects inside the silhouette of every camera",
            "voxel_size_m": float(ctx.grid.voxel)})}

    def setup(self, ctx: Context) -> HullLUT:
        return build_lut(ctx.cameras, ctx.grid, block=self.params["block"], keep_outside=self.params["keep_outside"])

    def compute(self, static: HullLUT, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"hull/occupancy": carve(np.asarray(inputs["silhouettes/mask"], dtype=bool), static)}
