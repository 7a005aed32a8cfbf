"""Plain reference implementations of the per-frame stages (what ``dancestream bench`` compares to).

Straightforward, unoptimised versions of the same ideas: no per-take precomputation, no
regions of interest, no coarse-to-fine. They are not used by the pipeline.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from dancestream.stages.projection import pixel_of, project

_M = np.array([[0.299, 0.587, 0.114], [0.5, -0.418688, -0.081312], [-0.168736, -0.331264, 0.5]])


def plain_silhouettes(images: np.ndarray, background: np.ndarray, threshold: float = 12.0) -> np.ndarray:
    """Chroma distance to the background above ``threshold``, opened, holes filled, per camera."""
    out = []
    for img, bg in zip(images, background):
        d = (img.astype(np.float64) - bg.astype(np.float64)) @ _M[1:].T
        m = np.sqrt((d * d).sum(axis=-1)) > threshold
        m = ndimage.binary_opening(m, np.ones((2, 2), bool))
        out.append(ndimage.binary_fill_holes(m))
    return np.stack(out)


def plain_hull(masks: np.ndarray, cameras: list, grid, chunk: int = 1 << 20) -> np.ndarray:
    """Project every voxel centre into every camera (every frame) and AND the silhouettes
    (the ``"cell"`` rule of :func:`dancestream.stages.hull_lut.lookup_index`)."""
    from dancestream.stages.hull_lut import cell_masks, lookup_index

    looks = cell_masks(np.asarray(masks, bool))
    shape = grid.shape
    n = int(np.prod(shape))
    occ = np.zeros(n, dtype=bool)
    for a in range(0, n, chunk):
        idx = np.stack(np.unravel_index(np.arange(a, min(a + chunk, n)), shape), axis=1)
        pts = grid.centres(idx)
        ok = np.ones(len(pts), dtype=bool)
        for cam, m in zip(cameras, looks):
            uv = project(cam, pts)
            row, col, inside = lookup_index(uv[:, 0], uv[:, 1], cam.height, cam.width, "cell")
            ok &= inside
            ok[inside] &= m[row[inside].astype(np.intp), col[inside].astype(np.intp)]
        occ[a:a + len(pts)] = ok
    return occ.reshape(shape)


def plain_colour(images: np.ndarray, masks: np.ndarray, occupancy: np.ndarray, cameras: list, grid,
                 tolerance: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Surface voxels by erosion; per camera Camera.project, a centre-pixel z-buffer, candidates
    from the pixels inside the silhouette; the candidate closest to the mean."""
    occ = np.asarray(occupancy, bool)
    inner = ndimage.binary_erosion(occ, ndimage.generate_binary_structure(3, 1), border_value=0)
    surf = occ & ~inner
    idx = np.argwhere(surf)
    pts = grid.centres(idx)
    N, C = len(pts), len(cameras)
    cand = np.zeros((N, C, 3))
    valid = np.zeros((N, C), bool)
    for c, cam in enumerate(cameras):
        uv = cam.project(pts)
        pix = pixel_of(cam, uv[:, 0], uv[:, 1])
        depth = cam.to_camera(pts)[:, 2]
        ins = pix >= 0
        z = np.full(cam.width * cam.height, np.inf)
        np.minimum.at(z, pix[ins], depth[ins])
        ok = ins.copy()
        ok[ins] = (depth[ins] <= z[pix[ins]] + tolerance) & masks[c].reshape(-1)[pix[ins]]
        cand[ok, c] = images[c].reshape(-1, 3)[pix[ok]]
        valid[ok, c] = True
    n = valid.sum(axis=1)
    mean = (cand * valid[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    d = ((cand - mean[:, None]) ** 2).sum(axis=2)
    d[~valid] = np.inf
    best = cand[np.arange(N), np.argmin(d, axis=1)]
    rgb = np.zeros(occ.shape + (3,), np.uint8)
    rgb[tuple(idx.T)] = np.clip(best, 0, 255).astype(np.uint8)
    return rgb, surf
