"""The visual hull: a voxel is occupied when its centre projects inside every silhouette.

:func:`carve` is coarse to fine: groups of top blocks, top blocks, their sub-blocks, down to
voxels. For each camera a block is *empty* (no silhouette pixel in the box of its voxels'
pixels: carved), *full* (every pixel of the box is silhouette and every voxel is on the image:
that camera needs no finer test, for the block and all its sub-blocks) or *mixed*; only blocks
mixed in some camera are refined, and only against the cameras where they are mixed. Box counts
come from one summed-area table (``cv2.integral``) of all cameras' lookup images stacked
(:class:`dancestream.stages.hull_lut.Frame`). The boxes are computed from the real projected
voxel centres (:mod:`dancestream.stages.hull_lut`), so the result equals projecting every voxel
centre and AND-ing the silhouettes.

The coarsest level tests every camera of every block in two vectorised passes (the first third
of the cameras, then the others for the blocks still alive); the finer levels and the voxels go
camera by camera over the (block, camera) pairs still mixed, skipping blocks already carved.
Full blocks are written as runs of 2-, 4- or 8-byte words; the output grid is allocated lazily
(:func:`zeros_lazy`).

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
from dancestream.stages.hull_lut import LOOKUPS, Frame, HullLUT, Level, build_lut

_K22 = np.ones((2, 2), np.uint8)
_WORD = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def zeros_lazy(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A zero array on fresh anonymous memory: pages are zeroed by the kernel when first touched,
    so a large, mostly untouched output grid costs only the pages written (``np.zeros`` may
    clear the whole block when the allocator reuses freed memory)."""
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if n < 1 << 20:
        return np.zeros(shape, dtype)
    return np.frombuffer(mmap.mmap(-1, n), dtype=dtype).reshape(shape)


def lookup_images(masks: np.ndarray, frame: Frame, lookup: str, keep_outside: bool) -> np.ndarray:
    """The stacked, bordered lookup images of a frame (:class:`dancestream.stages.hull_lut.Frame`), uint8.

    ``"cell"``: pixel ``(r, c)`` of a camera's lookup image is set when any of mask pixels
    ``(r-1..r, c-1..c)`` is (:func:`dancestream.stages.hull_lut.cell_masks`): one 2x2 dilation
    of all cameras at once (the zero rows between the cameras keep them apart).
    """
    C, H, W = masks.shape
    if lookup == "cell":
        # mask pixel (r, c) at (r + 1, c + 1) of a (H + 3, W + 3) block; the dilation moves it to
        # lookup pixels (r..r+1, c..c+1), i.e. image rows r + 1 .. r + 2 of the bordered (H + 3) block
        P = np.zeros((C, H + 3, W + 3), np.uint8)
        P[:, 1:H + 1, 1:W + 1] = masks.view(np.uint8)
        img = cv2.dilate(P.reshape(C * (H + 3), W + 3), _K22, anchor=(1, 1), borderType=cv2.BORDER_CONSTANT,
                         borderValue=0)
    else:
        img = np.zeros((C * (H + 2), W + 2), np.uint8)
        img.reshape(C, H + 2, W + 2)[:, 1:H + 1, 1:W + 1] = masks.view(np.uint8)
    if keep_outside:
        b = img.reshape(frame.cameras, frame.height + 2, frame.width + 2)
        b[:, 0], b[:, -1], b[:, :, 0], b[:, :, -1] = 1, 1, 1, 1
    return img


def _counts(g: np.ndarray, sat: np.ndarray, keep: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(empty, full)`` of box records ``g`` ``(..., 4)`` (:func:`dancestream.stages.hull_lut.box_records`)."""
    p00, p11, w, area = g[..., 0], g[..., 1], g[..., 2], g[..., 3]
    cnt = np.take(sat, p11)
    cnt += np.take(sat, p00)
    cnt -= np.take(sat, p00 + w)
    cnt -= np.take(sat, p11 - w)
    if keep:  # off-image voxels count as inside: empty needs every voxel on the image
        return (cnt == 0) & (area >= 0), (cnt == area) | (cnt == ~area)
    return cnt == 0, cnt == area  # off-image voxels are carved: full needs every voxel on the image


def _first_level(lv: Level, ids: np.ndarray, sat: np.ndarray, keep: bool, passes: list[np.ndarray]):
    """Every camera of blocks ``ids`` in vectorised passes over camera subsets (a pass tests only
    the blocks no earlier pass carved). Returns ``dead, done, full`` (``full`` ``(C, n)`` in the
    order of the cameras in ``passes``)."""
    C, N = lv.rec.shape[:2]
    rec = lv.rec.reshape(-1, 4)
    n = len(ids)
    dead = np.zeros(n, dtype=bool)
    full = np.ones((C, n), dtype=bool)  # rows of carved blocks are left True (unused)
    live = np.arange(n)
    k = 0
    for cams in passes:
        sub = np.take(ids, live)
        q = (cams.astype(np.int64) * N)[:, None] + sub[None, :]
        empty, f = _counts(np.take(rec, q, axis=0), sat, keep)
        full[k:k + len(cams), live] = f
        dead[live] = np.logical_or.reduce(empty, axis=0)
        live = np.flatnonzero(~dead)
        k += len(cams)
    done = np.logical_and.reduce(full, axis=0)
    done &= ~dead
    return dead, done, full


def _next_level(lv: Level, ids: np.ndarray, full: np.ndarray, order: np.ndarray, sat: np.ndarray, keep: bool):
    """Camera by camera (``order``) over the pairs not yet full (``full`` ``(C, n)``, updated in
    place), skipping the blocks already carved. Returns ``dead, done``."""
    N = lv.rec.shape[1]
    rec = lv.rec.reshape(-1, 4)
    dead = np.zeros(len(ids), dtype=bool)
    for i, c in enumerate(order):
        row = full[i]
        sel = np.flatnonzero(~(row | dead))
        if len(sel) == 0:
            continue
        q = np.take(ids, sel)
        q += int(c) * N
        empty, f = _counts(np.take(rec, q, axis=0), sat, keep)
        dead[np.compress(empty, sel)] = True
        row[np.compress(f, sel)] = True
    done = np.logical_and.reduce(full, axis=0)
    done &= ~dead
    return dead, done


def _voxel_level(lut: HullLUT, ids: np.ndarray, full: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Voxels camera by camera over the cameras not full for them, skipping those already
    carved; returns ``dead``."""
    dead = np.zeros(len(ids), dtype=bool)
    shift = 3 * (lut.block.bit_length() - 1)  # voxel id >> shift: its top block
    for i, c in enumerate(lut.order):
        sel = np.flatnonzero(~(full[i] | dead))
        if len(sel) == 0:
            continue
        b = np.take(ids, sel)
        pix = np.take(lut.base[c], b >> shift)
        pix += np.take(lut.offsets[c], b)
        v = np.take(flat, pix)
        dead[np.compress(v == 0, sel)] = True
    return dead


def _fill(out: np.ndarray, lut: HullLUT, blocks: np.ndarray, sub: np.ndarray, size: int) -> None:
    """Set the voxels of sub-blocks ``sub`` (Morton index at edge ``size``) of top blocks
    ``blocks``, as z-runs of ``size`` bytes written as words of up to 8 bytes."""
    if len(blocks) == 0:
        return
    word = min(size, 8)
    runs = _runs(lut, size)
    n = size * size * (size // word)
    idx = np.repeat(np.take(lut.origin_flat, blocks) // word, n)
    idx += np.take(runs, sub, axis=0).reshape(-1)
    dt = _WORD[word]
    out.reshape(-1).view(dt)[idx] = dt(int.from_bytes(b"\x01" * word, "little"))


def _runs(lut: HullLUT, size: int) -> np.ndarray:
    """``(nsub, size^2 * size / word)`` word offsets (from the top block's origin) of the z-runs
    of each Morton sub-block of edge ``size``; cached on the table."""
    cache = lut.__dict__.setdefault("_runs", {})
    if size not in cache:
        word = min(size, 8)
        tab = np.sort(lut.local_flat.reshape(-1, size**3), axis=1)  # a sub-block's z-runs are contiguous
        cache[size] = np.ascontiguousarray(tab[:, ::word] // word)
    return cache[size]


_TILES: dict[int, np.ndarray] = {}


def _tiles(r: int, n: int) -> np.ndarray:
    """``np.tile(np.arange(r), n)`` from a cached, grown-on-demand array."""
    t = _TILES.get(r)
    if t is None or len(t) < r * n:
        t = _TILES[r] = np.tile(np.arange(r, dtype=np.int64), max(n, 1 << 16))
    return t[: r * n]


_BYTES8 = np.uint64(0x0101010101010101)


def _repeat8(a: np.ndarray) -> np.ndarray:
    """``np.repeat(a, 8, axis=1)`` of a 2-d bool array: each byte times ``0x0101010101010101``."""
    w = a.view(np.uint8).astype(np.uint64)
    w *= _BYTES8
    return w.view(bool).reshape(a.shape[0], -1)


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
    masks = np.ascontiguousarray(masks if masks.dtype == bool else np.asarray(masks) != 0)
    keep = lut.keep_outside
    img = lookup_images(masks, lut.frame, lut.lookup, keep)
    sat = cv2.integral(img, sdepth=cv2.CV_32S).reshape(-1)
    flat = img.reshape(-1)
    first = max(1, -(-C // 3))  # the first third of the cameras (the most different views), then the others
    passes = [p for p in (lut.order[:first], lut.order[first:]) if len(p)]
    out = zeros_lazy(lut.padded, bool)
    B = lut.block
    if lut.group is not None:
        dead, done, full = _first_level(lut.group, np.arange(len(lut.members), dtype=np.int64), sat, keep, passes)
        top = lut.members[done].reshape(-1)
        top = top[top >= 0].astype(np.int64)
        _fill(out, lut, top, np.zeros(len(top), np.int64), B)
        live = np.flatnonzero(~(dead | done))
        rows = lut.members[live]
        ok = (rows >= 0).reshape(-1)
        ids = np.compress(ok, rows.reshape(-1)).astype(np.int64)
        full = np.compress(ok, np.repeat(full[:, live], rows.shape[1], axis=1), axis=1)
    else:
        ids = np.arange(len(lut.origin), dtype=np.int64)
        full = None

    for li, size in enumerate(lut.sizes):
        if len(ids) == 0:
            break
        nsub = (B // size) ** 3  # a power of two: sub-block k, j of an id is id >> log2(nsub), id & (nsub - 1)
        lg = nsub.bit_length() - 1
        if size == 1:
            dead = _voxel_level(lut, ids, np.zeros((C, len(ids)), bool) if full is None else full, flat)
            alive = np.compress(~dead, ids)
            idx = np.take(lut.origin_flat, alive >> lg)
            idx += np.take(lut.local_flat, alive & (nsub - 1))
            out.reshape(-1)[idx] = True
            break
        if full is None:
            dead, done, full = _first_level(lut.levels[li], ids, sat, keep, passes)
        else:
            dead, done = _next_level(lut.levels[li], ids, full, lut.order, sat, keep)
        fin = np.compress(done, ids)
        _fill(out, lut, fin >> lg, fin & (nsub - 1), size)
        live = np.flatnonzero(~(dead | done))
        r = (size // lut.sizes[li + 1]) ** 3
        ids = np.repeat(np.take(ids, live) * r, r)
        ids += _tiles(r, len(live))
        full = _repeat8(np.take(full, live, axis=1)) if r == 8 else np.repeat(np.take(full, live, axis=1), r, axis=1)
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
