"""The visual hull: a voxel is occupied when its centre projects inside every silhouette.

:func:`carve` is coarse to fine: top blocks, then their sub-blocks, down to voxels. For each
camera a block is *empty* (no silhouette pixel in the box of its voxels' pixels: carved),
*full* (every pixel of the box is silhouette and every voxel is on the image: that camera needs
no finer test) or *mixed*; only blocks mixed in some camera are refined, and only against the
cameras where they are mixed. Box counts come from summed-area tables (``cv2.integral``). The
boxes are computed from the real projected voxel centres (:mod:`dancestream.stages.hull_lut`),
so the result equals projecting every voxel centre and AND-ing the silhouettes. The box levels
test the (block, camera) pairs still mixed in two vectorised passes (the first third of the
cameras, then the others for the blocks still alive), reading one 64-bit record per pair and one
summed-area table of all cameras' lookup images stacked; the voxel level goes camera by camera,
skipping voxels already carved. The output grid is allocated lazily (:func:`zeros_lazy`).

"Inside the silhouette" for a projected centre is the ``lookup`` rule
(:func:`dancestream.stages.hull_lut.lookup_index`): by default any of the 4 pixels around the
projected centre (``"cell"``); ``"pixel"`` reads only the pixel containing it.
"""
from __future__ import annotations

import mmap
from typing import Any

import cv2
import numpy as np

from dancestream.engine.stage import Context, FrameStage, Var
from dancestream.errors import GraphError
from dancestream.stages.hull_lut import LOOKUPS, HullLUT, build_lut, cell_masks, unpack_boxes


def zeros_lazy(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A zero array on fresh anonymous memory: pages are zeroed by the kernel when first touched,
    so a large, mostly untouched output grid costs only the pages written (``np.zeros`` may
    clear the whole block when the allocator reuses freed memory)."""
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if n < 1 << 20:
        return np.zeros(shape, dtype)
    return np.frombuffer(mmap.mmap(-1, n), dtype=dtype).reshape(shape)


def _fill_blocks(out: np.ndarray, lut: HullLUT, blocks: np.ndarray, first: np.ndarray, size: int) -> None:
    """Set the voxels of Morton sub-blocks of edge ``size`` to True: sub-block ``i`` is the
    ``size^3`` voxels from Morton index ``first[i]`` of top block ``blocks[i]`` (one flat scatter)."""
    if len(blocks) == 0:
        return
    run = np.arange(size**3)
    out.reshape(-1)[(lut.origin_flat[blocks][:, None] + lut.local_flat[first[:, None] + run]).reshape(-1)] = True


def _box_level(lv, ids: np.ndarray, mixed: np.ndarray, sat: np.ndarray, W1: int, keep: bool,
               passes: list[np.ndarray]) -> np.ndarray:
    """Test the (camera, block) pairs still mixed at a box level; returns ``dead``.

    ``mixed`` ``(C, n)`` is updated in place. The cameras are tested in ``passes`` (arrays of
    camera indices): each pass tests all its cameras' pairs in one vectorised sweep, skipping
    the blocks an earlier pass carved.
    """
    n = len(ids)
    N = lv.rec.shape[1]
    dead = np.zeros(n, dtype=bool)
    for i, cams_sel in enumerate(passes):
        sub = mixed[cams_sel]
        if i:
            sub &= ~dead
        pair = np.flatnonzero(sub)
        counts = np.count_nonzero(sub, axis=1)
        local = np.repeat(np.arange(len(cams_sel), dtype=np.int64) * n, counts)
        rows = pair - local
        cams = np.repeat(cams_sel, counts)
        p00, h, w, alls = unpack_boxes(lv.rec.reshape(-1)[cams * N + ids[rows]])
        p10 = p00 + h * W1
        cnt = (sat[p10 + w] + sat[p00]) - (sat[p00 + w] + sat[p10])
        if keep:  # off-image voxels count as inside: empty needs every voxel on the image
            empty, full = (cnt == 0) & alls, cnt == h * w
        else:  # off-image voxels are carved: full needs every voxel on the image
            empty, full = cnt == 0, (cnt == h * w) & alls
        mixed.reshape(-1)[cams[full] * n + rows[full]] = False  # (flat: 2-d fancy indexing is slow)
        dead[rows[empty]] = True
    mixed[:, dead] = False
    return dead


def _voxel_level(lut: HullLUT, ids: np.ndarray, mixed: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Test voxels camera by camera (skipping those already carved); returns ``dead``."""
    dead = np.zeros(len(ids), dtype=bool)
    shift = 3 * (lut.block.bit_length() - 1)  # log2(block^3)
    hw = flat.shape[1] - 1
    for c in lut.order:
        sub = np.flatnonzero(mixed[c] & ~dead)
        if len(sub) == 0:
            continue
        b = ids[sub]
        off = lut.offsets[c][b]
        pix = lut.base[c][b >> shift] + off.astype(np.int32)
        pix[off == np.iinfo(off.dtype).max] = hw
        dead[sub[flat[c][pix] == 0]] = True
    return dead


def carve(masks: np.ndarray, lut: HullLUT) -> np.ndarray:
    """Visual hull of one frame.

    Parameters
    ----------
    masks : (C, H, W) bool
        Silhouettes, in the cameras' order of :func:`build_lut`. How a voxel centre reads
        them is the table's ``lookup`` rule (:func:`dancestream.stages.hull_lut.lookup_index`).
    lut : HullLUT

    Returns
    -------
    (X, Y, Z) bool
        Occupancy on the grid.
    """
    C = len(lut.offsets)
    H, W = lut.image_hw
    want = (C, H - 1, W - 1) if lut.lookup == "cell" else (C, H, W)
    if masks.shape != want:
        raise ValueError(f"masks have shape {masks.shape}, expected {want}")
    if masks.dtype != bool:
        masks = np.asarray(masks) != 0
    if lut.lookup == "cell":
        masks = cell_masks(masks)
    m8 = np.ascontiguousarray(masks).view(np.uint8)
    # one summed-area table over the cameras' lookup images stacked vertically: a box within one
    # camera's rows counts only that camera's pixels (the rows above cancel out)
    sat = cv2.integral(m8.reshape(C * H, W), sdepth=cv2.CV_32S).reshape(-1)
    # box levels: the first third of the cameras (the most different views) for every block, then
    # the others for the blocks still alive
    first = max(1, -(-C // 3))
    passes = [p for p in (lut.order[:first], lut.order[first:]) if len(p)]
    flat = np.empty((C, H * W + 1), dtype=np.uint8)
    flat[:, : H * W] = m8.reshape(C, -1)
    flat[:, H * W] = 1 if lut.keep_outside else 0
    keep = lut.keep_outside
    out = zeros_lazy(lut.padded, bool)
    B = lut.block
    if lut.group is not None:
        ids = np.arange(len(lut.members), dtype=np.int64)
        mixed = np.ones((C, len(ids)), dtype=bool)
        dead = _box_level(lut.group, ids, mixed, sat, W + 1, keep, passes)
        done = ~np.logical_or.reduce(mixed, axis=0)
        full = lut.members[ids[done & ~dead]].reshape(-1)
        full = full[full >= 0]
        _fill_blocks(out, lut, full, np.zeros(len(full), np.int64), B)
        rows = lut.members[ids[~done]]
        mixed = np.repeat(mixed[:, ~done], rows.shape[1], axis=1)
        rows = rows.reshape(-1)
        ok = rows >= 0
        ids, mixed = rows[ok].astype(np.int64), mixed[:, ok]
    else:
        ids = np.arange(len(lut.origin), dtype=np.int64)
        mixed = np.ones((C, len(ids)), dtype=bool)

    for li, size in enumerate(lut.sizes):
        if len(ids) == 0:
            break
        nsub = (B // size) ** 3  # a power of two: sub-block k, j of an id is id >> log2(nsub), id & (nsub - 1)
        if size == 1:
            shift = nsub.bit_length() - 1
            dead = _voxel_level(lut, ids, mixed, flat)
            alive = ids[~dead]
            out.reshape(-1)[lut.origin_flat[alive >> shift] + lut.local_flat[alive & (nsub - 1)]] = True
            break
        dead = _box_level(lut.levels[li], ids, mixed, sat, W + 1, keep, passes)
        done = ~np.logical_or.reduce(mixed, axis=0)
        fin = ids[done & ~dead]
        if len(fin):
            _fill_blocks(out, lut, fin >> (nsub.bit_length() - 1), (fin & (nsub - 1)) * size**3, size)
        ids, mixed = ids[~done], mixed[:, ~done]
        r = (size // lut.sizes[li + 1]) ** 3
        ids = (ids[:, None] * r + np.arange(r)).reshape(-1)
        mixed = np.repeat(mixed, r, axis=1)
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
    lookup : {"cell", "pixel"}
        How a projected voxel centre reads a silhouette. ``"cell"`` (default): inside when any
        of the 4 pixels around the projected centre is foreground (the silhouette as the region
        within one pixel pitch of its foreground pixel centres: a body point is never lost to
        the half-pixel rounding, true-body recall >= 0.99 on the synthetic takes).
        ``"pixel"``: the pixel containing the centre (tighter hull; thin limbs lose their
        outline voxels whenever one camera rounds them out).
    """

    name = "hull.carve"
    inputs = ("silhouettes/mask",)
    version = "1"

    def __init__(self, **params: Any) -> None:
        known = {"keep_outside", "block", "lookup"}
        bad = set(params) - known
        if bad:
            raise GraphError(f"hull.carve: unknown parameter(s) {sorted(bad)}; known: {sorted(known)}")
        keep = params.get("keep_outside", False)
        if not isinstance(keep, bool):
            raise GraphError(f"hull.carve: keep_outside must be true or false, got {keep!r}")
        block = params.get("block", 8)
        if not isinstance(block, int) or isinstance(block, bool) or block < 1 or block > 64 or block & (block - 1):
            raise GraphError(f"hull.carve: block must be a power of two from 1 to 64, got {block!r}")
        lookup = params.get("lookup", "cell")
        if lookup not in LOOKUPS:
            raise GraphError(f"hull.carve: lookup must be one of {', '.join(LOOKUPS)}, got {lookup!r}")
        super().__init__(keep_outside=keep, block=block, lookup=lookup)

    def outputs(self, ctx: Context) -> dict[str, Var]:
        return {"hull/occupancy": Var(("x", "y", "z"), "bool", attrs={
            "units": "1", "long_name": "visual hull occupancy",
            "description": "voxel centre projects inside the silhouette of every camera",
            "lookup": self.params["lookup"],
            "voxel_size_m": float(ctx.grid.voxel)})}

    def setup(self, ctx: Context) -> HullLUT:
        return build_lut(ctx.cameras, ctx.grid, block=self.params["block"], keep_outside=self.params["keep_outside"],
                         lookup=self.params["lookup"])

    def compute(self, static: HullLUT, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"hull/occupancy": carve(np.asarray(inputs["silhouettes/mask"], dtype=bool), static)}
