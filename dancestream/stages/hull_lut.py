"""Per-take lookup tables for coarse-to-fine carving of the visual hull.

The padded voxel grid is cut into top blocks of ``B^3`` voxels (``B`` a power of two). Inside a
top block voxels are stored in Morton (Z-) order, so every aligned sub-cube of ``s^3`` voxels
(``s`` a power of two) is a contiguous run. For every camera and every block of every level the
table keeps the *bounding box of the pixels of the block's voxel centres* (computed from the
actual projected centres, so it is exact under lens distortion) as four flat indices into the
camera's summed-area table, plus a count threshold; at the voxel level it keeps the flat pixel
index of each voxel centre. Only top blocks that can ever be occupied are kept (in carve mode:
blocks with at least one voxel centre inside every image).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dancestream.stages.projection import OUTSIDE, voxel_pixels


def morton_offsets(block: int) -> np.ndarray:
    """Local ``(i, j, k)`` of the ``block^3`` voxels of a block in Morton order, ``(block^3, 3)``."""
    bits = int(block).bit_length() - 1
    code = np.arange(block**3, dtype=np.int64)
    ijk = np.zeros((block**3, 3), dtype=np.int64)
    for b in range(bits):
        for a in range(3):
            ijk[:, a] |= ((code >> (3 * b + (2 - a))) & 1) << b
    return ijk


@dataclass
class LevelTable:
    """Boxes of the blocks of one level (block edge ``size`` voxels), per camera.

    ``corners[c, n]`` are the flat summed-area-table indices ``(r0, c0), (r0, c1+1), (r1+1, c0),
    (r1+1, c1+1)`` of block ``n``'s pixel box; ``special[c, n]`` is, in carve mode, the pixel count
    that means "full" (the box area, or -1 when some voxel falls off the image) and, in keep mode,
    the count that means "empty" (0, or -1 when some voxel falls off the image).
    """

    size: int
    corners: np.ndarray  # (C, N, 4) int32
    special: np.ndarray  # (C, N) int32
    area: np.ndarray  # (C, N) int32 (keep mode "full" threshold)


@dataclass
class HullLUT:
    """Everything :func:`dancestream.stages.hull.carve` needs about a take's cameras and grid."""

    shape: tuple[int, int, int]  # grid shape (unpadded)
    padded: tuple[int, int, int]
    block: int
    sizes: tuple[int, ...]  # level block sizes, block ... 1
    keep_outside: bool
    image_hw: tuple[int, int]
    block_ids: np.ndarray  # (K,) top-block index in the padded block grid
    origin: np.ndarray  # (K, 3) int32 voxel origin of each kept top block
    levels: list[LevelTable]  # one per size > 1
    pixels: np.ndarray  # (C, K * B^3) int32 flat pixel index per voxel (OUTSIDE -> H*W)
    local: dict[int, np.ndarray] = field(default_factory=dict)  # size -> (B/s)^3 x 3 local origins

    @property
    def nbytes(self) -> int:
        n = self.pixels.nbytes + self.origin.nbytes + self.block_ids.nbytes
        for lv in self.levels:
            n += lv.corners.nbytes + lv.special.nbytes + lv.area.nbytes
        return n


def _boxes(rows: np.ndarray, cols: np.ndarray, inside: np.ndarray, width: int, keep: bool):
    """Box tables of blocks whose voxel pixels are the last axis of ``rows``/``cols``."""
    big = np.int32(1 << 20)
    r0 = np.where(inside, rows, big).min(axis=-1)
    c0 = np.where(inside, cols, big).min(axis=-1)
    r1 = np.where(inside, rows, -1).max(axis=-1) + 1
    c1 = np.where(inside, cols, -1).max(axis=-1) + 1
    nin = inside.sum(axis=-1)
    some = nin > 0
    r0 = np.where(some, r0, 0)
    c0 = np.where(some, c0, 0)
    r1 = np.where(some, r1, 0)
    c1 = np.where(some, c1, 0)
    w1 = width + 1
    corners = np.stack([r0 * w1 + c0, r0 * w1 + c1, r1 * w1 + c0, r1 * w1 + c1], axis=-1).astype(np.int32)
    area = ((r1 - r0) * (c1 - c0)).astype(np.int32)
    alls = nin == inside.shape[-1]
    if keep:
        special = np.where(alls, 0, -1).astype(np.int32)
    else:
        special = np.where(alls, area, -1).astype(np.int32)
    return corners, special, area


def build_lut(cameras: list, grid, block: int = 8, sizes: tuple[int, ...] | None = None,
              keep_outside: bool = False, chunk_blocks: int = 256) -> HullLUT:
    """Precompute the carving tables of a take.

    Parameters
    ----------
    cameras : list of Camera
    grid : Grid
    block : int
        Edge of the top blocks in voxels (a power of two).
    sizes : tuple of int, optional
        Block edges of the levels, decreasing powers of two from ``block`` to 1 (default: halving).
    keep_outside : bool
        Treat voxel centres that project off an image (or behind the camera) as inside that
        camera's silhouette instead of carving them.
    chunk_blocks : int
        Top blocks projected at a time (bounds the set-up memory).
    """
    if sizes is None:
        sizes = tuple(block >> i for i in range(block.bit_length()))
    sizes = tuple(int(s) for s in sizes)
    if sizes[0] != block or sizes[-1] != 1 or any(a <= b or a % b for a, b in zip(sizes, sizes[1:])):
        raise ValueError(f"levels {sizes} must decrease from {block} to 1, each dividing the previous")
    shape = tuple(int(n) for n in grid.shape)
    nb = tuple(-(-n // block) for n in shape)
    padded = tuple(n * block for n in nb)
    H, W = cameras[0].height, cameras[0].width
    if any((c.height, c.width) != (H, W) for c in cameras):
        raise ValueError("all cameras must have the same image size")
    local = morton_offsets(block)  # (B^3, 3)
    nvox = block**3
    bxyz = np.stack(np.unravel_index(np.arange(int(np.prod(nb))), nb), axis=1).astype(np.int64)

    cand = np.arange(len(bxyz))
    per_cam: list[tuple[np.ndarray, np.ndarray]] = []  # (block ids, pixels (n, B^3))
    for cam in cameras:
        pix = np.empty((len(cand), nvox), dtype=np.int32)
        for a in range(0, len(cand), chunk_blocks):
            ids = cand[a:a + chunk_blocks]
            ijk = bxyz[ids][:, None, :] * block + local[None]
            p = voxel_pixels(cam, grid, ijk)
            pad = (ijk >= np.asarray(shape)).any(axis=-1)
            p[pad] = OUTSIDE
            pix[a:a + chunk_blocks] = p
        if not keep_outside:
            seen = (pix != OUTSIDE).any(axis=1)
            cand, pix = cand[seen], pix[seen]
        per_cam.append((cand, pix))
    final = cand
    pixels = np.empty((len(cameras), len(final) * nvox), dtype=np.int32)
    for c, (ids, pix) in enumerate(per_cam):
        rows = pix[np.searchsorted(ids, final)]
        pixels[c] = np.where(rows == OUTSIDE, H * W, rows).reshape(-1)
    del per_cam

    levels = []
    for s in sizes[:-1]:
        nsub = (block // s) ** 3
        C, K = len(cameras), len(final)
        corners = np.empty((C, K * nsub, 4), dtype=np.int32)
        special = np.empty((C, K * nsub), dtype=np.int32)
        area = np.empty((C, K * nsub), dtype=np.int32)
        for c in range(C):
            p = pixels[c].reshape(K, nsub, s**3)
            inside = p < H * W
            cr, sp, ar = _boxes(p // W, p % W, inside, W, keep_outside)
            corners[c] = cr.reshape(-1, 4)
            special[c] = sp.reshape(-1)
            area[c] = ar.reshape(-1)
        levels.append(LevelTable(s, corners, special, area))
    locs = {s: local[:: s**3] for s in sizes}
    return HullLUT(shape, padded, block, sizes, keep_outside, (H, W), final.astype(np.int32),
                   (bxyz[final] * block).astype(np.int32), levels, pixels, locs)
