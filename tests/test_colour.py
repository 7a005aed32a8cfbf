"""colour.closest_to_mean: surface voxels, depth-tested visibility, guarded candidates."""
from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from dancestream.engine.stage import Context
from dancestream.errors import GraphError
from dancestream.grid import Grid
from dancestream.stages.colour import ClosestToMeanColour, colour_surface, make_static, surface
from dancestream.stages.hull import carve
from dancestream.stages.hull_lut import build_lut
from test_hull import ring_cameras, synthetic_hull

GREEN = np.array([40, 150, 60], np.uint8)

# balls (centre, radius); each is painted with 8 colours on wedges that are not symmetric about
# the camera ring, so cameras on opposite sides of a voxel see different colours
BALLS = [((0.0, 0.0, 1.0), 0.35), ((0.0, 0.0, 1.55), 0.15), ((0.3, 0.35, 0.7), 0.14)]
PALETTE = np.array([(200, 40, 40), (40, 40, 200), (230, 200, 60), (120, 60, 160), (240, 240, 240), (20, 20, 20),
                    (250, 130, 20), (20, 200, 220)], float)


def true_colour(points: np.ndarray) -> np.ndarray:
    """Colour of the ball surface nearest each point."""
    best = np.full(len(points), np.inf)
    col = np.zeros((len(points), 3))
    for n, (c, r) in enumerate(BALLS):
        d = np.abs(np.linalg.norm(points - c, axis=1) - r)
        pick = d < best
        q = points - c
        code = (q[:, 0] > 0.3 * q[:, 1]).astype(int) + 2 * (q[:, 1] > 0.2 * q[:, 2]) + 4 * (q[:, 2] > 0.4 * q[:, 0])
        col[pick] = PALETTE[(code[pick] + 3 * n) % 8]
        best[pick] = d[pick]
    return col


def signed_distance(points: np.ndarray) -> np.ndarray:
    return np.min([np.linalg.norm(points - np.asarray(c), axis=1) - r for c, r in BALLS], axis=0)


def render(cameras, gains=None):
    """Ray-traced images of the balls in front of a flat green backdrop, and their masks."""
    imgs, masks = [], []
    for n, cam in enumerate(cameras):
        v, u = np.mgrid[0:cam.height, 0:cam.width]
        d = cam.rays(np.column_stack([u.ravel(), v.ravel()]).astype(float))
        o = cam.centre
        t = np.full(len(d), np.inf)
        for c, r in BALLS:
            oc = o - np.asarray(c)
            bq = d @ oc
            disc = bq**2 - (oc @ oc - r * r)
            hit = disc > 0
            tt = np.where(hit, -bq - np.sqrt(np.maximum(disc, 0)), np.inf)
            t = np.minimum(t, np.where(tt > 0, tt, np.inf))
        fg = np.isfinite(t)
        img = np.tile(GREEN, (len(d), 1)).astype(np.float64)
        img[fg] = true_colour(o + d[fg] * t[fg, None])
        if gains is not None:
            img *= gains[n]
        imgs.append(np.clip(img, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3))
        masks.append(fg.reshape(cam.height, cam.width))
    return np.stack(imgs), np.stack(masks)


@pytest.fixture(scope="module")
def scene():
    cams = ring_cameras(8)
    grid = Grid((-0.6, -0.6, 0.4), (0.6, 0.6, 1.8), 0.02)
    imgs, masks = render(cams)
    occ = carve(masks, build_lut(cams, grid))
    bg = np.tile(GREEN, (8, 240, 320, 1))
    return cams, grid, imgs, masks, occ, bg


def colour_error(rgb, surf, grid, near: bool = True):
    """Max-channel error of the coloured surface voxels (within a voxel of the true surface)."""
    idx = np.argwhere(surf)
    pts = grid.centres(idx)
    got = rgb[surf].astype(float)
    keep = got.any(axis=1)
    if near:
        keep &= np.abs(signed_distance(pts)) < grid.voxel
    return np.abs(got - true_colour(pts)).max(axis=1)[keep]


def test_surface_is_six_neighbour_shell():
    occ = np.zeros((7, 7, 7), bool)
    occ[1:6, 1:6, 1:6] = True
    occ[0, 3, 3] = True  # touches the grid edge
    s = surface(occ)
    assert not s[3, 3, 3] and s[0, 3, 3] and s[1, 1, 1]
    assert not s[1, 3, 3]  # covered by the voxel at the edge
    assert s.sum() == 5**3 - 3**3 - 1 + 1
    assert not surface(np.zeros((4, 4, 4), bool)).any()


def test_colours_match_the_seen_surface(scene):
    cams, grid, imgs, masks, occ, bg = scene
    static = make_static(cams, grid, bg, fill=False)
    rgb, surf, info = colour_surface(imgs, masks, occ, static)
    assert np.array_equal(surf, surface(occ))
    filled = colour_surface(imgs, masks, occ, make_static(cams, grid, bg))
    assert filled[0][surf].any(axis=1).all() and np.array_equal(filled[0][rgb.any(axis=-1)], rgb[rgb.any(axis=-1)])
    assert not rgb[~surf].any()
    err = colour_error(rgb, surf, grid)
    # uncoloured: surface voxels no camera sees (the balls' undersides; all cameras are above)
    assert info["uncoloured"] < 0.08 * surf.sum()
    assert np.mean(err < 30) > 0.92
    # without the depth test, voxels take colours of surfaces in front of them: clearly worse
    blind = make_static(cams, grid, bg, depth_tolerance=10.0, fallback_tolerance=10.0, fill=False)
    rgb2, _, _ = colour_surface(imgs, masks, occ, blind)
    assert np.mean(colour_error(rgb2, surf, grid) < 30) < np.mean(err < 30) - 0.15


def test_exposure_balance_between_views(scene):
    cams, grid, _, _, occ, _ = scene
    gains = np.linspace(0.75, 1.25, 8)[:, None] * np.ones(3)
    imgs, masks = render(cams, gains)
    bg = np.stack([np.tile(np.clip(GREEN * g, 0, 255).astype(np.uint8), (240, 320, 1)) for g in gains])
    bal = colour_surface(imgs, masks, occ, make_static(cams, grid, bg, balance=True))
    raw = colour_surface(imgs, masks, occ, make_static(cams, grid, bg, balance=False))
    e_bal = colour_error(bal[0], bal[1], grid)
    e_raw = colour_error(raw[0], raw[1], grid)
    assert np.mean(e_bal) < 0.8 * np.mean(e_raw)


def test_balance_ignores_what_the_backgrounds_show(scene):
    # equal exposures, but one camera's background shows another colour (it sees more of a bluer
    # floor): balancing on the backgrounds tints that camera's colours; on the shared voxels not
    cams, grid, imgs, masks, occ, bg = scene
    odd, imgs = bg.copy(), imgs.copy()
    odd[3] = (30, 90, 80)
    imgs[3][~masks[3]] = (30, 90, 80)
    bal = colour_surface(imgs, masks, occ, make_static(cams, grid, odd, balance=True))
    raw = colour_surface(imgs, masks, occ, make_static(cams, grid, odd, balance=False))
    assert np.mean(colour_error(bal[0], bal[1], grid)) < np.mean(colour_error(raw[0], raw[1], grid)) + 1.0


def test_view_gains_recover_exposures_despite_unlike_views():
    # cameras on a ring; voxels shared by neighbours agree up to the exposure ratio, those shared
    # by cameras far apart show different colours (their two sides): the gains still come out
    rng = np.random.default_rng(3)
    C, N = 8, 4000
    true = np.exp(rng.uniform(-0.2, 0.2, C))
    albedo = rng.uniform(50, 200, (N, 3))
    vox, cams, cols = [], [], []
    for n in range(N):
        c0 = n % C
        for c in (c0, (c0 + 1) % C):
            vox.append(n), cams.append(c), cols.append(albedo[n] * true[c])
        if n % 4 == 0:  # the far side of the voxel, another colour
            vox.append(n), cams.append((c0 + 4) % C), cols.append(rng.uniform(50, 200, 3))
    order = np.argsort(cams, kind="stable")
    vox, cams, cols = np.array(vox)[order], np.array(cams)[order], np.array(cols, np.float32)[order]
    from dancestream.stages.colour_balance import view_gains
    g = view_gains(vox, np.rint(cols), cams, C, N)
    balanced = g * true
    assert np.allclose(balanced / np.exp(np.mean(np.log(balanced))), 1.0, atol=0.015)
    assert np.exp(np.mean(np.log(g))) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("seed,kimono", [(11, False), (12, True)], ids=["plain-11", "kimono-12"])
def test_view_gains_match_the_synthetic_cameras_exposures(tmp_path_factory, monkeypatch, seed, kimono):
    # the synthetic cameras' exposures are drawn from the take's seed (synth.take, stream 4: per
    # camera uniform(0.85, 1.15) times a white balance, then the noise level); the gains that
    # balance them are 1 / exposure up to a common factor. (The backgrounds' medians, the old
    # rule, missed them by 9-20 % on average on 300-frame takes: cameras see more or less floor.)
    import dancestream.stages.colour as colour
    from dancestream.synth.take import _rng
    s = synthetic_hull(tmp_path_factory, seed, kimono)
    rv = _rng(seed, 4)
    exposure = []
    for _ in s["cams"]:
        exposure.append(rv.uniform(0.85, 1.15) * (1.0 + rv.uniform(-0.02, 0.02, 3))[1])
        rv.uniform(2.0, 3.0)
    want = 1.0 / np.array(exposure)
    want /= np.exp(np.mean(np.log(want)))
    got = []
    real = colour.view_gains
    monkeypatch.setattr(colour, "view_gains", lambda *a, **k: got.append(real(*a, **k)) or got[-1])
    static = make_static(s["cams"], s["grid"], s["bg"])
    for f in range(len(s["images"])):
        colour_surface(s["images"][f], s["masks"][f], s["occupancy"][f], static)
    err = np.abs(np.log(np.array(got) / want))
    assert len(got) == len(s["images"]) and err.mean() < 0.05 and err.max() < 0.10
    # the take's gains (the stage's calibration: every frame's shared voxels pooled) are closer
    # still, and are what balances every frame (per frame only each camera's exposure against
    # its background, which follows the lighting, is applied on top)
    frames = zip(s["images"], s["masks"], s["occupancy"])
    take = colour.take_gains(frames, static)
    take_err = np.abs(np.log(take / want))
    assert take_err.mean() < 0.02 and take_err.max() < 0.04 and take_err.max() < err.max()


def greenish_share(rgb, surf, margin: int = 20) -> float:
    """Share of surface voxels with G > max(R, B) + margin (the true colours never are)."""
    c = rgb[surf].astype(int)
    return float((c[:, 1] > np.maximum(c[:, 0], c[:, 2]) + margin).mean())


def test_backdrop_candidates_dropped(scene):
    # silhouettes 2 px too big (and the looser hull they carve): border pixels show the backdrop
    cams, grid, imgs, masks, occ, bg = scene
    big = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0 for m in masks])
    loose = carve(big, build_lut(cams, grid))
    guarded = colour_surface(imgs, big, loose, make_static(cams, grid, bg))
    unguarded = colour_surface(imgs, big, loose, make_static(cams, grid, bg, border=0, background_distance=0.0))
    assert greenish_share(*guarded[:2]) < 0.005
    assert greenish_share(*unguarded[:2]) > 0.02


def test_stage_protocol_and_params(scene):
    cams, grid, imgs, masks, occ, bg = scene
    ctx = Context(cams, grid, bg, 1, 25.0)
    stage = ClosestToMeanColour()
    outs = stage.outputs(ctx)
    assert outs["colour/rgb"].dims == ("x", "y", "z", "channel") and outs["colour/rgb"].dtype == "uint8"
    assert outs["colour/surface"].dims == ("x", "y", "z") and outs["colour/surface"].dtype == "bool"
    static = pickle.loads(pickle.dumps(stage.setup(ctx)))
    out = stage.compute(static, {"frames/image": imgs, "silhouettes/mask": masks, "hull/occupancy": occ})
    assert out["colour/rgb"].shape == occ.shape + (3,) and out["colour/surface"].dtype == bool
    for bad in ({"depth_tolerance": -1}, {"border": 1.5}, {"balance": 1}, {"gamma": 2}):
        with pytest.raises(GraphError, match="colour.closest_to_mean"):
            ClosestToMeanColour(**bad)


@pytest.mark.parametrize("seed,kimono", [(11, False), (12, True)], ids=["plain-11", "kimono-12"])
def test_no_backdrop_colour_on_synthetic_takes(tmp_path_factory, seed, kimono):
    # the synthetic dancer's colours are never green (hue kept out of 70-175 degrees): green-ish
    # surface voxels (G > max(R, B) + 20) are backdrop painted on the body
    s = synthetic_hull(tmp_path_factory, seed, kimono)
    static = make_static(s["cams"], s["grid"], s["bg"])
    bare = make_static(s["cams"], s["grid"], s["bg"], border=0, background_distance=0.0, balance=False)
    for f in range(len(s["images"])):
        rgb, surf, info = colour_surface(s["images"][f], s["masks"][f], s["occupancy"][f], static)
        # voxels no camera sees usably (loose hull, floor contact) take their neighbours' colours
        assert surf.sum() > 5000 and info["uncoloured"] < 0.35 * surf.sum()
        assert greenish_share(rgb, surf) < 0.005
        rgb0, surf0, _ = colour_surface(s["images"][f], s["masks"][f], s["occupancy"][f], bare)
        assert greenish_share(rgb0, surf0) > greenish_share(rgb, surf)


@pytest.mark.parametrize("spread", ["image", "cluster", "none"])
def test_depth_slack_is_a_2x2_splatted_zbuffer(spread):
    # the z-buffer covers only the box of the projections: a cluster gives a small box
    from dancestream.stages.colour import depth_slack

    rng = np.random.default_rng(0)
    H, W = 24, 32
    lo, hi = {"image": ((-2, -2), (W + 1, H + 1)), "cluster": ((11.5, 4.2), (15.1, 8.7)),
              "none": ((W + 1, 0), (W + 3, H))}[spread]
    u, v = rng.uniform(lo[0], hi[0], 3000), rng.uniform(lo[1], hi[1], 3000)
    d = rng.uniform(1, 3, 3000).astype(np.float32)
    idx, pix, slack = depth_slack(u, v, d, H, W)
    z = np.full((H, W), np.inf)
    for uu, vv, dd in zip(np.floor(u).astype(int), np.floor(v).astype(int), d):
        for r in (vv, vv + 1):
            for c in (uu, uu + 1):
                if 0 <= r < H and 0 <= c < W:
                    z[r, c] = min(z[r, c], dd)
    col, row = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    assert np.array_equal(idx, np.flatnonzero(inside)) and np.array_equal(pix, (row * W + col)[inside])
    np.testing.assert_allclose(slack, d[inside] - z[row[inside], col[inside]])
    assert (slack >= 0).all()
    if spread != "none":
        assert (slack == 0).sum() > (100 if spread == "image" else 2)
    else:
        assert len(idx) == 0


def test_backdrop_rows_give_the_same_test_as_backdrop_like():
    # the per-frame path gathers precomputed per-pixel rows; it must decide exactly as backdrop_like
    from dancestream.stages.colour import _backdrop_like_rows, backdrop_like, backdrop_rows

    rng = np.random.default_rng(4)
    crcb = rng.uniform(-60, 60, (2, 5000)).astype(np.float32)
    k = rng.uniform(0.2, 1.3, 5000).astype(np.float32)
    grey = rng.uniform(30, 220, (5000, 1)).astype(np.float32)
    # colours near the scaled backdrop chroma (about half of them within the distance) and random ones
    inv = np.linalg.inv(np.array([[0.299, 0.587, 0.114], [0.5, -0.418688, -0.081312], [-0.168736, -0.331264, 0.5]]))
    near = (np.column_stack([grey[:, 0], k * crcb[0], k * crcb[1]]) @ inv.T).astype(np.float32)
    near += rng.normal(0, 8, near.shape).astype(np.float32)
    rgb = np.concatenate([near, rng.uniform(0, 255, (5000, 3)).astype(np.float32)])
    bg = np.concatenate([crcb, crcb], axis=1)
    want = backdrop_like(rgb, bg, 12.0)
    assert 0.2 < want.mean() < 0.8
    assert np.array_equal(_backdrop_like_rows(rgb, backdrop_rows(bg), 12.0), want)
