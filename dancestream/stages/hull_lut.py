"""Per-take lookup tables for coarse-to-fine carving of the visual hull.

The padded voxel grid is cut into top blocks of ``B^3`` voxels (``B`` a power of two). Inside a
top block voxels are stored in Morton (Z-) order, so every aligned sub-cube of ``s^3`` voxels is a
contiguous run and the children of sub-block ``n`` are ``n * r + arange(r)``. Above the top
blocks, *groups* of ``g^3`` top blocks form one more level. For every camera and every block of
every level the table keeps the bounding box of the pixels of the block's voxel centres —
computed from the actual projected centres, so it is exact under lens distortion — as the four
int32 of :func:`box_records` (two corners in the summed-area table, the width, the area and
whether every voxel is on the image); at the voxel level it keeps each voxel centre's pixel in
the cameras' stacked lookup images (:class:`Frame`) as a 16-bit offset from its top block's lowest
one (about 2 bytes per voxel and camera; 32-bit for a camera where a block spans more pixels).
Only top blocks that can ever be occupied are kept (in carve mode: blocks with at least one voxel
centre inside every image).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dancestream.stages.projection import _rotation, project_camera_coords

_BIG = np.int32(1 << 20)


def morton_offsets(block: int) -> np.ndarray:
    """Local ``(i, j, k)`` of the ``block^3`` voxels of a block in Morton order, ``(block^3, 3)``."""
    bits = int(block).bit_length() - 1
    code = np.arange(block**3, dtype=np.int64)
    ijk = np.zeros((block**3, 3), dtype=np.int64)
    for b in range(bits):
        for a in range(3):
            ijk[:, a] |= ((code >> (3 * b + (2 - a))) & 1) << b
    return ijk


@dataclass(frozen=True)
class Frame:
    """Geometry of the stacked lookup images of a frame.

    Camera ``c``'s lookup image ``(H, W)`` is rows ``c * (H + 2) + 1 ..`` and columns ``1 .. W``
    of one ``(C * (H + 2), W + 2)`` uint8 image with a one-pixel border around each camera
    (the border holds the off-image value: 0 in carve mode, 1 with ``keep_outside``). A voxel
    centre off an image reads the border; the summed-area table of the stacked image
    (``(C * (H + 2) + 1, W + 3)``) counts the pixels of any box within one camera.
    """

    cameras: int
    height: int  # lookup image rows H
    width: int  # lookup image columns W

    @property
    def shape(self) -> tuple[int, int]:
        return self.cameras * (self.height + 2), self.width + 2

    def _flat(self, cam: int, row: np.ndarray, col: np.ndarray, cols: int) -> np.ndarray:
        """Flat index (int32) of ``(row, col)`` of camera ``cam``'s bordered tile in a stack ``cols`` wide."""
        out = row.astype(np.int32)
        out += cam * (self.height + 2) + 1
        out *= cols
        out += col
        out += 1
        return out

    def pixel(self, cam: int, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Flat index (int32) of lookup pixels ``(row, col)`` of camera ``cam`` in the stacked image."""
        return self._flat(cam, row, col, self.width + 2)

    def sat_index(self, cam: int, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Flat index (int32) in the summed-area table of the top-left corner of lookup pixel ``(row, col)``."""
        return self._flat(cam, row, col, self.width + 3)


@dataclass
class Level:
    """Blocks of one level, per camera: the pixel box of each block's voxel centres.

    ``rec`` ``(C, N, 4)`` int32 (:func:`box_records`): a box test reads one 16-byte record.
    """

    size: int
    rec: np.ndarray  # (C, N, 4) int32

    @property
    def nbytes(self) -> int:
        return self.rec.nbytes


def box_records(frame: Frame, cam: int, r0: np.ndarray, c0: np.ndarray, h: np.ndarray, w: np.ndarray,
                alls: np.ndarray) -> np.ndarray:
    """Records ``(N, 4)`` int32 ``p00, p11, w, A`` of boxes of lookup rows ``r0 .. r0 + h``, columns
    ``c0 .. c0 + w`` of camera ``cam``.

    ``p00``, ``p11`` index the summed-area table (:class:`Frame`) at the box's top-left and
    bottom-right corners (``p01 = p00 + w``, ``p10 = p11 - w``), so the box holds
    ``sat[p11] + sat[p00] - sat[p00 + w] - sat[p11 - w]`` foreground pixels; ``A`` is the area
    ``h * w`` when every voxel of the block is on the image (``alls``), else ``~(h * w)`` (< 0).
    """
    out = np.empty((len(r0), 4), dtype=np.int32)
    out[:, 0] = p00 = frame.sat_index(cam, r0, c0)
    h = h.astype(np.int32)
    out[:, 1] = p00 + h * (frame.width + 3) + w
    out[:, 2] = w
    area = h * w
    out[:, 3] = np.where(alls, area, ~area)
    return out


@dataclass
class HullLUT:
    """Everything :func:`dancestream.stages.hull.carve` needs about a take's cameras and grid."""

    shape: tuple[int, int, int]  # grid shape
    padded: tuple[int, int, int]  # grid shape padded to whole top blocks
    block: int
    sizes: tuple[int, ...]  # Morton level block edges: block, ..., 1
    keep_outside: bool
    image_hw: tuple[int, int]  # size of the lookup images (masks, or masks + 1 for "cell")
    lookup: str
    frame: Frame
    order: np.ndarray  # camera processing order (most different views first)
    origin: np.ndarray  # (K, 3) int32 voxel origin of each kept top block
    members: np.ndarray | None  # (G, g^3) int32 kept top blocks of each group, -1 for none
    group: Level | None
    levels: list[Level]  # one per Morton size > 1
    base: np.ndarray  # (C, K) int64 stacked lookup-image index of the lowest voxel pixel of each top block
    offsets: list[np.ndarray]  # per camera (K * B^3,) voxel pixel minus its block's base (uint16, or int32)
    local: dict[int, np.ndarray]  # size -> local origins of the sub-blocks, Morton order
    origin_flat: np.ndarray  # (K,) int64 flat index of each top block's origin in the padded grid
    local_flat: np.ndarray  # (B^3,) int64 flat offset of each Morton-ordered voxel in the padded grid

    @property
    def nbytes(self) -> int:
        n = sum(p.nbytes for p in self.offsets) + self.base.nbytes + self.origin.nbytes
        n += 0 if self.members is None else self.members.nbytes
        return n + sum(lv.nbytes for lv in self.levels + ([self.group] if self.group is not None else []))


def _reduce_axis(a: np.ndarray, fn, axis: int) -> np.ndarray:
    """Reduce a short ``axis`` with the binary ufunc ``fn``, one slice at a time (strided slices
    along a short axis are far faster than ``fn.reduce`` or halving there)."""
    a = np.moveaxis(a, axis, 0)
    out = fn(a[0], a[1]) if len(a) > 1 else a[0].copy()
    for k in range(2, len(a)):
        fn(out, a[k], out=out)
    return out


def _stats_from_pixels(rows: np.ndarray, cols: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Box statistics ``(..., 6)`` int16 = r0, c0, r1, c1 (one past), n_inside, n_total over the
    last (short) axis of voxel rows/cols."""
    out = np.empty(rows.shape[:-1] + (6,), dtype=np.int16)
    if inside.all():  # the common case: every voxel on the image
        out[..., 0] = _reduce_axis(rows, np.minimum, -1)
        out[..., 1] = _reduce_axis(cols, np.minimum, -1)
        out[..., 2] = _reduce_axis(rows, np.maximum, -1) + 1
        out[..., 3] = _reduce_axis(cols, np.maximum, -1) + 1
        out[..., 4] = out[..., 5] = rows.shape[-1]
        return out
    big, neg = np.int16(16384), np.int16(-1)
    out[..., 0] = _reduce_axis(np.where(inside, rows, big), np.minimum, -1)
    out[..., 1] = _reduce_axis(np.where(inside, cols, big), np.minimum, -1)
    out[..., 2] = _reduce_axis(np.where(inside, rows, neg), np.maximum, -1) + 1
    out[..., 3] = _reduce_axis(np.where(inside, cols, neg), np.maximum, -1) + 1
    out[..., 4] = _reduce_axis(inside.astype(np.int16), np.add, -1)
    out[..., 5] = rows.shape[-1]
    return out


def _merge_stats(st: np.ndarray) -> np.ndarray:
    """Merge statistics ``(..., m, 6)`` of ``m`` children into ``(..., 6)``."""
    out = np.empty(st.shape[:-2] + (6,), dtype=np.int32)
    out[..., 0:2] = _reduce_axis(st[..., 0:2], np.minimum, -2)
    out[..., 2:4] = _reduce_axis(st[..., 2:4], np.maximum, -2)
    out[..., 4:6] = _reduce_axis(st[..., 4:6], np.add, -2)
    return out


def _tables(st: np.ndarray, frame: Frame, cam: int) -> np.ndarray:
    """Records (:func:`box_records`) from box statistics ``(N, 6)`` (int16 or int32) of camera ``cam``."""
    some = st[:, 4] > 0
    if some.all():
        r0, c0, r1, c1 = (st[:, i].astype(np.int32) for i in range(4))
    else:
        r0, c0, r1, c1 = (np.where(some, st[:, i], 0).astype(np.int32) for i in range(4))
    return box_records(frame, cam, r0, c0, r1 - r0, c1 - c0, st[:, 4] == st[:, 5])


def _empty_level(size: int, C: int, n: int) -> Level:
    return Level(size, np.empty((C, n, 4), np.int32))


def _level(size: int, stats: list[np.ndarray], frame: Frame) -> Level:
    return Level(size, np.stack([_tables(st, frame, c) for c, st in enumerate(stats)]))


def camera_order(cameras: list) -> np.ndarray:
    """Cameras ordered so each next one looks as differently as possible (farthest-point)."""
    d = np.array([c.R[2] for c in cameras])
    order = [0]
    best = d @ d[0]
    while len(order) < len(cameras):
        cand = np.argmin(np.where(np.isin(np.arange(len(d)), order), np.inf, np.abs(best)))
        order.append(int(cand))
        best = np.maximum(np.abs(best), np.abs(d @ d[cand]))
    return np.array(order)


LOOKUPS = ("cell", "pixel")


def lookup_index(u: np.ndarray, v: np.ndarray, height: int, width: int, lookup: str):
    """Row, column and validity of projected points in a camera's *lookup image*.

    ``"pixel"``: the pixel containing the point (``round``); the lookup image is the mask.
    ``"cell"``: the 2x2 cell of pixel centres around the point (``floor``); the lookup image is
    ``(H + 1, W + 1)``, entry ``(r, c)`` true when any of pixels ``(r-1..r, c-1..c)`` is
    foreground (:func:`cell_masks`), i.e. the point is within one pixel pitch of a foreground
    pixel centre along both axes. Behind-camera points (NaN) are invalid.
    """
    with np.errstate(invalid="ignore"):
        if lookup == "pixel":
            col, row = np.floor(u + 0.5), np.floor(v + 0.5)
            inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
        else:
            col, row = np.floor(u) + 1, np.floor(v) + 1
            inside = (col >= 0) & (col <= width) & (row >= 0) & (row <= height)
    return row, col, inside


def cell_masks(masks: np.ndarray) -> np.ndarray:
    """``(C, H + 1, W + 1)`` lookup images of the ``"cell"`` rule (see :func:`lookup_index`).

    Pixel ``(r, c)`` is in the cells ``(r..r+1, c..c+1)``: four shifted ORs, all cameras at once.
    """
    C, H, W = masks.shape
    m = np.asarray(masks, dtype=bool)
    out = np.zeros((C, H + 1, W + 1), dtype=bool)
    out[:, :H, :W] = m
    out[:, 1:, :W] |= m
    out[:, :H, 1:] |= m
    out[:, 1:, 1:] |= m
    return out


def _block_pixels(cam, grid, origins: np.ndarray, local: np.ndarray, shape, pad: bool, lookup: str = "cell"):
    """Rows, columns (int16) in the lookup image and on-image flags ``(n, B^3)`` of the voxels of
    top blocks with voxel ``origins`` ``(n, 3)`` (see :func:`lookup_index`); a voxel off the image
    gets the nearest pixel of the image's one-pixel border (:class:`Frame`).

    The projection runs in float32; the few centres whose float32 pixel coordinate lies within
    a safety margin of a rounding boundary (or that are close to the camera plane or far off
    axis) are projected again in float64, so the result is that of the float64 projection.
    """
    R = _rotation(cam)
    v = grid.voxel
    lo = np.asarray(grid.lo, dtype=np.float64)
    base = (lo + (origins + 0.5) * v) @ R.T + cam.T  # (n, 3) camera coords of block's first centre
    off = (local * v) @ R.T  # (B^3, 3)
    b32, o32 = base.astype(np.float32), off.astype(np.float32)
    xc = b32[:, 0:1] + o32[None, :, 0]
    yc = b32[:, 1:2] + o32[None, :, 1]
    zc = b32[:, 2:3] + o32[None, :, 2]
    u, vv = project_camera_coords(cam, xc, yc, zc)
    row, col, inside = lookup_index(u, vv, cam.height, cam.width, lookup)
    # float32 error is ~1e-6 of the normalised coordinate; the margin is ~30x that at fx = 300
    tol = np.float32(3e-5 * max(float(cam.K[0, 0]), float(cam.K[1, 1])))
    shift = np.float32(0.5 if lookup == "pixel" else 0.0)
    with np.errstate(invalid="ignore"):
        fu, fv = u + shift, vv + shift
        redo = ~((np.abs(fu - np.rint(fu)) > tol) & (np.abs(fv - np.rint(fv)) > tol))  # NaN: redo
        redo |= ~(zc > 0.1) | (np.abs(xc) > 2 * zc) | (np.abs(yc) > 2 * zc)
    k = np.flatnonzero(redo)
    if len(k):
        blk, vox = np.divmod(k, off.shape[0])
        u64, v64 = project_camera_coords(cam, base[blk, 0] + off[vox, 0], base[blk, 1] + off[vox, 1],
                                         base[blk, 2] + off[vox, 2])
        r64, c64, i64 = lookup_index(u64, v64, cam.height, cam.width, lookup)
        row.reshape(-1)[k], col.reshape(-1)[k], inside.reshape(-1)[k] = r64, c64, i64
    if pad:
        inside &= ~((origins[:, None, :] + local[None]) >= np.asarray(shape)).any(axis=-1)
    # off the image: the nearest pixel of the one-pixel border around the lookup image ((-1, -1)
    # behind the camera)
    hl, wl = (cam.height + 1, cam.width + 1) if lookup == "cell" else (cam.height, cam.width)
    row = np.clip(np.nan_to_num(row, nan=-1.0), -1, hl).astype(np.int16)
    col = np.clip(np.nan_to_num(col, nan=-1.0), -1, wl).astype(np.int16)
    return row, col, inside


def build_lut(cameras: list, grid, block: int = 8, group: int = 4, keep_outside: bool = False,
              lookup: str = "cell", chunk_blocks: int = 512) -> HullLUT:
    """Precompute the carving tables of a take.

    Parameters
    ----------
    cameras : list of Camera
    grid : Grid
    block : int
        Edge of the top blocks in voxels (a power of two); levels halve down to single voxels.
    group : int
        Top blocks per group edge for the coarsest level (1: no group level).
    keep_outside : bool
        Treat voxel centres that project off an image (or behind the camera) as inside that
        camera's silhouette instead of carving them.
    lookup : {"cell", "pixel"}
        How a projected centre reads the silhouette (:func:`lookup_index`).
    chunk_blocks : int
        Top blocks projected at a time (bounds the set-up memory).
    """
    sizes = tuple(block >> i for i in range(block.bit_length()))
    shape = tuple(int(n) for n in grid.shape)
    nb = tuple(-(-n // block) for n in shape)
    padded = tuple(n * block for n in nb)
    pad = padded != shape
    if lookup not in LOOKUPS:
        raise ValueError(f"lookup must be one of {LOOKUPS}, got {lookup!r}")
    H0, W0 = cameras[0].height, cameras[0].width
    if any((c.height, c.width) != (H0, W0) for c in cameras):
        raise ValueError("all cameras must have the same image size")
    H, W = (H0 + 1, W0 + 1) if lookup == "cell" else (H0, W0)  # the lookup image
    frame = Frame(len(cameras), H, W)
    if (len(cameras) * (H + 2) + 1) * (W + 3) >= 2**31:
        raise ValueError(f"{len(cameras)} cameras of {W0}x{H0} pixels: the summed-area tables exceed 32-bit indices")
    local = morton_offsets(block)
    nvox = block**3
    bxyz = np.stack(np.unravel_index(np.arange(int(np.prod(nb))), nb), axis=1).astype(np.int64)
    order = camera_order(cameras)

    # per camera (in processing order): voxel pixels of the candidate blocks, pruning blocks
    # that some camera does not see (carve mode), and the finest box statistics
    cand = np.arange(len(bxyz))
    per_cam: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    fine = min(8, nvox)
    for c in order:
        off = np.empty((len(cand), nvox), np.int32)
        base_c = np.empty(len(cand), np.int32)
        st = np.empty((len(cand), nvox // fine, 6), np.int16)
        for a in range(0, len(cand), chunk_blocks):
            sl = slice(a, a + chunk_blocks)
            row, col, inside = _block_pixels(cameras[c], grid, bxyz[cand[sl]] * block, local, shape, pad, lookup)
            n = len(row)
            st[sl] = _stats_from_pixels(row.reshape(n, -1, fine), col.reshape(n, -1, fine), inside.reshape(n, -1, fine))
            pix = frame.pixel(int(c), row, col)
            base_c[sl] = pix.min(axis=1)
            off[sl] = pix - base_c[sl, None]
        if off.max(initial=0) < 65536:  # 16-bit offsets unless some block spans more pixels
            off = off.astype(np.uint16)
        if not keep_outside:
            seen = st[:, :, 4].any(axis=1)
            if not seen.all():
                cand, off, base_c, st = cand[seen], off[seen], base_c[seen], st[seen]
        per_cam[int(c)] = (cand, off, base_c, st)
    final = cand
    K, C = len(final), len(cameras)
    offsets = []
    base = np.empty((C, K), np.int64)
    nlev = len(sizes) - 1
    levels = [_empty_level(sizes[li], C, K * (block // sizes[li]) ** 3) for li in range(nlev)]
    top_stats: list[np.ndarray] = []
    for c in range(C):
        ids, off, base_c, st = per_cam.pop(c)
        if len(ids) != K:
            sel = np.searchsorted(ids, final)
            off, base_c, st = off[sel], base_c[sel], st[sel]
        offsets.append(off.reshape(-1))
        base[c] = base_c
        del off
        # box statistics bottom-up: the finest level from voxels, then each from its children
        st = st.reshape(-1, 6)  # int16: the finest boxes; merged levels are int32
        for li in range(nlev - 1, -1, -1):
            if li < nlev - 1:
                st = _merge_stats(st.reshape(-1, 8, 6))
            levels[li].rec[c] = _tables(st, frame, c)
        del ids
        if nlev:
            top_stats.append(st)

    members = grp = None
    if group > 1 and K > 0:
        gshape = tuple(-(-n // group) for n in nb)
        gid = np.ravel_multi_index(tuple((bxyz[final] // group).T), gshape)
        slot = np.ravel_multi_index(tuple((bxyz[final] % group).T), (group,) * 3)
        used, ginv = np.unique(gid, return_inverse=True)
        members = np.full((len(used), group**3), -1, dtype=np.int32)
        members[ginv, slot] = np.arange(K, dtype=np.int32)
        if not nlev:
            raise ValueError("a group level needs blocks of at least 2 voxels")
        gst = []
        for c in range(C):
            st = np.concatenate([top_stats[c], np.array([[_BIG, _BIG, -1, -1, 0, 0]], dtype=np.int32)])
            gst.append(_merge_stats(st[members]))
        grp = _level(block * group, gst, frame)
    locs = {s: local[:: s**3] for s in sizes}
    origin = (bxyz[final] * block).astype(np.int32)
    Y, Z = padded[1], padded[2]
    o = origin.astype(np.int64)
    return HullLUT(shape, padded, block, sizes, keep_outside, (H, W), lookup, frame, order, origin, members, grp,
                   levels, base, offsets, locs, (o[:, 0] * Y + o[:, 1]) * Z + o[:, 2],
                   (local[:, 0] * Y + local[:, 1]) * Z + local[:, 2])
