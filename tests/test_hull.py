"""hull.carve: coarse-to-fine carving equals the plain projection of every voxel centre."""
from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from dancestream.engine.stage import Context
from dancestream.errors import GraphError
from dancestream.grid import Grid
from dancestream.stages import projection
from dancestream.stages.hull import CarveHull, carve, lookup_images
from dancestream.stages.hull_lut import Frame, build_lut, cell_masks, morton_offsets
from dancestream.take.calibration import look_at


def ring_cameras(n: int = 8, radius: float = 3.2, fx: float = 300.0, dist=(-0.15, 0.04, 0.002, -0.0015, 0.01)):
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = (radius * np.cos(a), radius * np.sin(a), 1.2 + 0.4 * (i % 2))
        cams.append(look_at(f"c{i}", eye, (0.05 * i, 0, 0.9), fx, dist=np.array(dist)))
    return cams


def plain_hull(masks: np.ndarray, cameras, grid: Grid, keep_outside: bool = False, lookup: str = "cell") -> np.ndarray:
    """The reference: project every voxel centre with Camera.project and AND the silhouettes.

    ``lookup="pixel"``: the pixel containing the projected centre; ``"cell"``: any of the 4
    pixels around it (a centre off the image by more than one pixel is outside).
    """
    idx = np.stack(np.unravel_index(np.arange(int(np.prod(grid.shape))), grid.shape), axis=1)
    pts = grid.centres(idx)
    occ = np.ones(len(pts), dtype=bool)
    for cam, m in zip(cameras, masks):
        uv = cam.project(pts)
        H, W = m.shape
        with np.errstate(invalid="ignore"):
            if lookup == "pixel":
                col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
                inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
            else:
                col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
                inside = (col >= -1) & (col < W) & (row >= -1) & (row < H)
        val = np.full(len(pts), keep_outside)
        r, c = row[inside].astype(int), col[inside].astype(int)
        if lookup == "pixel":
            val[inside] = m[r, c]
        else:
            hit = np.zeros(len(r), dtype=bool)
            for dr in (0, 1):
                for dc in (0, 1):
                    rr, cc = r + dr, c + dc
                    ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
                    hit[ok] |= m[rr[ok], cc[ok]]
            val[inside] = hit
        occ &= val
    return occ.reshape(grid.shape)


def sphere_masks(cameras, balls, rng=None, noise: float = 0.0) -> np.ndarray:
    """Silhouettes of balls (centre, radius) drawn as discs, optionally with random speckle."""
    out = []
    for cam in cameras:
        m = np.zeros((cam.height, cam.width), np.uint8)
        for c, r in balls:
            uv = cam.project(np.array([c]))[0]
            d = np.linalg.norm(cam.to_camera(np.array([c]))[0])
            cv2.circle(m, (int(round(uv[0])), int(round(uv[1]))), max(1, int(cam.K[0, 0] * r / d)), 1, -1)
        if noise and rng is not None:
            flip = rng.random(m.shape) < noise
            m[flip] ^= 1
        out.append(m.astype(bool))
    return np.stack(out)


BALLS = [((0, 0, 1.6), 0.12), ((0.02, 0, 1.1), 0.25), ((0.1, 0.05, 0.5), 0.12), ((-0.1, 0, 0.45), 0.12),
         ((0.45, 0.1, 1.3), 0.08), ((-0.95, 0.9, 1.9), 0.2)]


def test_projection_matches_opencv():
    cams = ring_cameras()
    rng = np.random.default_rng(1)
    pts = rng.uniform((-1, -1, 0), (1, 1, 2), (5000, 3))
    for cam in cams:
        np.testing.assert_allclose(projection.project(cam, pts), cam.project(pts), atol=1e-9)


def test_morton_blocks_are_contiguous():
    loc = morton_offsets(8)
    assert len(np.unique(loc, axis=0)) == 512
    for s in (4, 2):
        sub = loc.reshape(-1, s**3, 3)
        span = sub.max(axis=1) - sub.min(axis=1)
        assert (span == s - 1).all() and (sub.min(axis=1) % s == 0).all()


@pytest.mark.parametrize("lookup", ["cell", "pixel"])
@pytest.mark.parametrize("keep_outside", [False, True])
def test_lookup_images_are_the_bordered_stack(keep_outside, lookup):
    # camera c's lookup image sits at rows c * (H + 2) + 1.., columns 1.. of the stack, framed by
    # a one-pixel border holding the off-image value; Frame.pixel indexes it, border included
    rng = np.random.default_rng(2)
    masks = rng.random((3, 7, 9)) < 0.3
    look = cell_masks(masks) if lookup == "cell" else masks
    H, W = look.shape[1:]
    frame = Frame(3, H, W)
    img = lookup_images(masks, frame, lookup, keep_outside)
    assert img.shape == frame.shape and img.dtype == np.uint8
    blocks = img.reshape(3, H + 2, W + 2)
    assert np.array_equal(blocks[:, 1:-1, 1:-1], look)
    ring = np.ones((H + 2, W + 2), bool)
    ring[1:-1, 1:-1] = False
    assert (blocks[:, ring] == int(keep_outside)).all()
    r, c = np.meshgrid(np.arange(-1, H + 1), np.arange(-1, W + 1), indexing="ij")
    assert np.array_equal(img.reshape(-1)[frame.pixel(2, r, c)], blocks[2])


@pytest.mark.parametrize("lookup", ["cell", "pixel"])
@pytest.mark.parametrize("keep_outside", [False, True])
def test_carve_equals_plain_reference(keep_outside, lookup):
    # an odd grid (not a multiple of the block, padding exercised) that sticks out of the images
    grid = Grid((-1.3, -1.1, 0.0), (1.3, 1.2, 2.3), 0.06)
    cams = ring_cameras(dist=(-0.2, 0.05, 0.003, -0.002, 0.0))
    lut = build_lut(cams, grid, block=8, keep_outside=keep_outside, lookup=lookup)
    rng = np.random.default_rng(0)
    for noise in (0.0, 0.02):
        masks = sphere_masks(cams, BALLS, rng, noise)
        fast = carve(masks, lut)
        ref = plain_hull(masks, cams, grid, keep_outside, lookup)
        assert ref.sum() > 100
        assert fast.shape == grid.shape
        assert np.array_equal(fast, ref), f"{(fast != ref).sum()} voxels differ (noise {noise})"


def test_carve_random_masks_blocks_and_groups():
    # random blobs: every level sees mixed, full and empty blocks; several block/group sizes
    grid = Grid((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), 0.05)
    cams = ring_cameras(6)
    rng = np.random.default_rng(3)
    masks = np.stack([cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0), 6) > 0.5 for _ in cams])
    masks[:, 60:200, 100:230] = True
    for lookup in ("cell", "pixel"):
        ref = plain_hull(masks, cams, grid, lookup=lookup)
        for block, group in ((8, 4), (4, 1), (16, 2), (2, 3)):
            fast = carve(masks, build_lut(cams, grid, block=block, group=group, lookup=lookup))
            assert np.array_equal(fast, ref), f"{lookup} block {block} group {group}: {(fast != ref).sum()} voxels differ"


def test_close_camera_needs_wide_offsets():
    # a long lens: a block's pixels span more than 16-bit offsets allow (32-bit fallback), its
    # boxes most of the image (partly off it)
    grid = Grid((-0.16, -0.16, 0.92), (0.16, 0.16, 1.24), 0.01)
    cams = ring_cameras(3) + [look_at("tele", (2.0, 0.3, 1.16), (0, 0, 1.16), 4000.0, dist=np.array([0.05, 0, 0, 0, 0]))]
    lut = build_lut(cams, grid, block=16)
    assert lut.offsets[-1].dtype == np.int32 and lut.offsets[0].dtype == np.uint16
    w = lut.levels[0].rec[:, :, 2].max(axis=1)
    assert w[-1] >= 150 and w[:3].max() < 40, w
    rng = np.random.default_rng(5)
    masks = np.stack([cv2.GaussianBlur(rng.random((240, 320)).astype(np.float32), (0, 0), 9) > 0.45 for _ in cams])
    assert np.array_equal(carve(masks, lut), plain_hull(masks, cams, grid))


def test_empty_and_full_silhouettes():
    grid = Grid(voxel=0.08)
    cams = ring_cameras(4)
    lut = build_lut(cams, grid)
    assert not carve(np.zeros((4, 240, 320), bool), lut).any()
    full = carve(np.ones((4, 240, 320), bool), lut)
    assert np.array_equal(full, plain_hull(np.ones((4, 240, 320), bool), cams, grid))
    assert full.sum() > 0.2 * full.size


def test_stage_protocol_and_params():
    grid = Grid(voxel=0.05)
    cams = ring_cameras(4)
    ctx = Context(cams, grid, np.zeros((4, 240, 320, 3), np.uint8), 1, 25.0)
    stage = CarveHull()
    var = stage.outputs(ctx)["hull/occupancy"]
    assert var.dims == ("x", "y", "z") and var.dtype == "bool" and "units" in var.attrs
    static = pickle.loads(pickle.dumps(stage.setup(ctx)))
    masks = sphere_masks(cams, BALLS)
    out = stage.compute(static, {"silhouettes/mask": masks})["hull/occupancy"]
    assert np.array_equal(out, plain_hull(masks, cams, grid))
    for bad in ({"block": 6}, {"keep_outside": "yes"}, {"colour": 1}, {"lookup": "bilinear"}):
        with pytest.raises(GraphError, match="hull.carve"):
            CarveHull(**bad)


def test_lut_memory_is_bounded():
    # 8 cameras at 2 cm (100^3); the tables grow with the voxel count: x8 at 1 cm stays < 1 GB
    cams = ring_cameras(8)
    lut = build_lut(cams, Grid(voxel=0.02), block=8)
    per_voxel = lut.nbytes / 100**3
    assert per_voxel * 200**3 < 0.6e9, per_voxel


_SYNTH: dict = {}


def synthetic_hull(tmp_path_factory, seed: int, kimono: bool) -> dict:
    """A synthetic take's silhouettes (the stage's) and hulls on a 1 cm sub-grid around the body,
    with the true body voxels on the same voxel centres; cached for the session."""
    key = (seed, kimono)
    if key in _SYNTH:
        return _SYNTH[key]
    from test_silhouette import load_take, synthetic_take

    from dancestream.stages.silhouette import Background, chroma_mask

    cams, bg, imgs, masks_true, gt = load_take(synthetic_take(tmp_path_factory, seed, kimono))
    full = Grid()
    body = (np.asarray(gt["labels"].values) > 0) | (np.asarray(gt["garment"].values) > 0)
    idx = np.argwhere(body.any(axis=0))
    lo_i = np.maximum(idx.min(axis=0) - 4, 0)
    hi_i = np.minimum(idx.max(axis=0) + 5, full.shape)
    grid = Grid(tuple(full.lo[a] + lo_i[a] * full.voxel for a in range(3)),
                tuple(full.lo[a] + hi_i[a] * full.voxel for a in range(3)), full.voxel)
    sub = tuple(slice(a, b) for a, b in zip(lo_i, hi_i))
    bgs = [Background.from_rgb(b) for b in bg]
    masks = np.stack([np.stack([chroma_mask(im[c], bgs[c]) for c in range(len(cams))]) for im in imgs])
    lut = build_lut(cams, grid)
    occ = np.stack([carve(m, lut) for m in masks])
    _SYNTH[key] = dict(cams=cams, grid=grid, bg=bg, images=imgs, masks=masks, occupancy=occ,
                       body=body[(slice(None),) + sub], lut=lut)
    return _SYNTH[key]


@pytest.mark.parametrize("seed,kimono", [(11, False), (12, True)], ids=["plain-11", "kimono-12"])
def test_hull_recall_on_synthetic_takes(tmp_path_factory, seed, kimono):
    s = synthetic_hull(tmp_path_factory, seed, kimono)
    occ, body = s["occupancy"], s["body"]
    assert occ.shape == body.shape
    recall = (occ & body).sum(axis=(1, 2, 3)) / body.sum(axis=(1, 2, 3))
    assert (recall >= 0.99).all(), recall
    # and it is exactly the plain projection of every voxel centre (checked on a slab, for speed);
    # the "pixel" rule loses outline voxels of thin limbs (a camera rounds them out)
    grid = s["grid"]
    k0 = grid.shape[2] // 2
    slab = Grid((grid.lo[0], grid.lo[1], grid.lo[2] + k0 * grid.voxel),
                (grid.hi[0], grid.hi[1], grid.lo[2] + (k0 + 8) * grid.voxel), grid.voxel)
    cut = (slice(None), slice(None), slice(k0, k0 + 8))
    assert np.array_equal(occ[0][cut], plain_hull(s["masks"][0], s["cams"], slab))
    tight = carve(s["masks"][0], build_lut(s["cams"], slab, lookup="pixel"))
    assert np.array_equal(tight, plain_hull(s["masks"][0], s["cams"], slab, lookup="pixel"))
    b = body[0][cut]
    assert (tight & b).sum() < (occ[0][cut] & b).sum() and tight.sum() < occ[0][cut].sum()
    # the hull is loose (8 cameras) but not absurdly so
    assert (occ.sum(axis=(1, 2, 3)) < 3.0 * body.sum(axis=(1, 2, 3))).all()
