"""silhouette.chroma on synthetic takes (seeds not used for tuning), against the true masks."""
from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from dancestream.engine.stage import Context
from dancestream.errors import GraphError
from dancestream.grid import Grid
from dancestream.stages.silhouette import Background, ChromaSilhouette, chroma_distance, chroma_mask, to_ycc
from dancestream.take.calibration import read_calibration

_TAKES: dict[tuple[int, bool, int], Path] = {}


def synthetic_take(tmp_path_factory, seed: int, kimono: bool, frames: int = 2) -> Path:
    """A synthetic take, made once per test session (shared by the stage tests)."""
    key = (seed, kimono, frames)
    if key not in _TAKES:
        from dancestream.synth import make_take

        out = tmp_path_factory.getbasetemp() / f"synth-{seed}-{int(kimono)}-{frames}"
        _TAKES[key] = make_take(out, frames=frames, cameras=8, seed=seed, kimono=kimono, heldout=0)
    return _TAKES[key]


def load_take(take: Path):
    """Cameras, backgrounds (C,H,W,3), images (F,C,H,W,3) RGB and true masks (F,C,H,W) of a take."""
    from dancestream.synth import read_ground_truth

    cams = read_calibration(take)
    rgb = lambda p: cv2.imread(str(p))[..., ::-1]  # noqa: E731
    bg = np.stack([rgb(take / "background" / f"{c.name}.jpg") for c in cams])
    gt = read_ground_truth(take)
    n = gt.sizes["frame"]
    imgs = np.stack([np.stack([rgb(take / "images" / c.name / f"{f:06d}.jpg") for c in cams]) for f in range(n)])
    masks = np.asarray(gt["mask"].values) > 0.5
    return cams, bg, imgs, masks, gt


# seeds not used for tuning the parameters (those were 11-17), and the least recall per image each
# must reach: the target 0.995 (plain and kimono)
_ACCURACY_TAKES = {"plain-71": (71, False, 0.995), "kimono-72": (72, True, 0.995)}


@pytest.fixture(scope="module", params=list(_ACCURACY_TAKES))
def take(request, tmp_path_factory):
    seed, kimono, recall_min = _ACCURACY_TAKES[request.param]
    return load_take(synthetic_take(tmp_path_factory, seed, kimono)) + (recall_min,)


def outline_band(true: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of the true outline (either side)."""
    t8 = true.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    return cv2.dilate(t8, k) != cv2.erode(t8, k)


def scores(pred: np.ndarray, true: np.ndarray) -> tuple[float, float, int]:
    tp = (pred & true).sum()
    return tp / true.sum(), tp / (pred | true).sum(), int(((pred != true) & ~outline_band(true)).sum())


def test_accuracy_against_true_masks(take):
    cams, bg, imgs, masks, _, recall_min = take
    bgs = [Background.from_rgb(b) for b in bg]
    res = np.array([scores(chroma_mask(imgs[f, c], bgs[c]), masks[f, c]) for f in range(len(imgs)) for c in range(len(cams))])
    recall, iou, off = res[:, 0], res[:, 1], res[:, 2]
    # recall in every image (a pixel missed in one view carves the body away)
    assert recall.min() >= recall_min, recall
    assert iou.mean() >= 0.93 and iou.min() >= 0.90, iou
    # wrong pixels away from the one-pixel outline band are rare (a few pixels per image)
    area = masks.reshape(len(res), -1).sum(axis=1)
    assert (off <= 0.01 * area).all(), off


def test_refinement_is_what_reaches_both(take):
    # the half-resolution chroma test alone misses the blurred outline; the refined outline keeps
    # the IoU and recovers the recall
    cams, bg, imgs, masks, _, _ = take
    bgs = [Background.from_rgb(b) for b in bg]
    f = 0
    plain = np.array([scores(chroma_mask(imgs[f, c], bgs[c], refine=False), masks[f, c]) for c in range(len(cams))])
    refined = np.array([scores(chroma_mask(imgs[f, c], bgs[c]), masks[f, c]) for c in range(len(cams))])
    missed, missed_plain = 1 - refined[:, 0].mean(), 1 - plain[:, 0].mean()
    assert missed <= 0.005 and missed < 0.6 * missed_plain, (missed, missed_plain)
    assert refined[:, 1].mean() >= plain[:, 1].mean() - 0.005


@pytest.fixture(scope="module")
def plain_take(tmp_path_factory):
    return load_take(synthetic_take(tmp_path_factory, 11, False))


def _jpeg420(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` through a JPEG at quality 90 with 4:2:0 chroma (as the synthetic takes)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), params)
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]


def _striped_limb(seed: int, dark, light, wall, H: int = 120, W: int = 160):
    """A limb with stripes across it (a sleeve) at a slant on a plain wall, each pixel the mean of
    2x2 sub-samples (as the renderer): image, background and true mask (the pixel centre inside)."""
    rng = np.random.default_rng(seed)
    ang, half_width = rng.uniform(0.2, 0.6), 6 + rng.uniform(0, 1)
    c, s = np.cos(ang), np.sin(ang)

    def limb(yy, xx):
        u, v = (xx - W / 2) * c + (yy - H / 2) * s, -(xx - W / 2) * s + (yy - H / 2) * c
        return (np.abs(u) < 55) & (np.abs(v) < half_width), np.floor(u / 3.0) % 2 == 0

    yy, xx = np.mgrid[0:2 * H, 0:2 * W] / 2.0 + 0.25
    inside, stripe = limb(yy, xx)
    cloth = np.where(stripe[..., None], np.float32(dark), np.float32(light))
    sub = np.where(inside[..., None], cloth, np.float32(wall))
    img = sub.reshape(H, 2, W, 2, 3).mean(axis=(1, 3)) + rng.normal(0, 2.5, (H, W, 3))
    bg = np.float32(wall) + rng.normal(0, 2.5, (H, W, 3))
    true = limb(*(np.mgrid[0:H, 0:W] + 0.5))[0]
    as8 = lambda a: _jpeg420(np.clip(a, 0, 255).astype(np.uint8))  # noqa: E731
    return as8(img), as8(bg), true


@pytest.mark.parametrize("light, wall", [((160, 120, 100), (20, 60, 25)), ((200, 170, 150), (30, 90, 40))])
def test_black_stripes_on_a_dark_wall(light, wall):
    # the outline's black stripes mix with a dark wall into the wall's colour at half light, and the
    # window's mean (black and light cloth) is neither side: with one foreground colour per window
    # the recall was 0.90-0.94 here (IoU 0.86-0.89); the luma partner chosen per pixel keeps it
    for seed in range(4):
        img, bg, true = _striped_limb(seed, (15, 15, 20), light, wall)
        recall, iou, off = scores(chroma_mask(img, Background.from_rgb(bg)), true)
        assert recall >= 0.995 and iou >= 0.92 and off <= 0.01 * true.sum(), (seed, recall, iou, off)


def _shoe_in_a_shadow(seed: int, H: int = 120, W: int = 160):
    """A dark neutral shoe (an ellipse) on a green floor, in the soft shadow it casts (the floor's
    colour scaled, darkest under the shoe), each pixel the mean of 2x2 sub-samples, 4:2:0 JPEG:
    image, background and true mask (the pixel centre inside)."""
    rng = np.random.default_rng(seed)
    floor = np.float32(rng.uniform([30, 90, 35], [60, 140, 70]))
    shoe = np.float32(rng.uniform(20, 60)) * np.ones(3, np.float32)
    cx, cy, ang = W / 2 + rng.uniform(-3, 3), H / 2 + rng.uniform(-3, 3), rng.uniform(0, np.pi)
    c, s = np.cos(ang), np.sin(ang)

    def inside(yy, xx):
        u, v = (xx - cx) * c + (yy - cy) * s, -(xx - cx) * s + (yy - cy) * c
        return (u / 14.0) ** 2 + (v / 5.5) ** 2 < 1

    yy, xx = np.mgrid[0:2 * H, 0:2 * W] / 2.0 + 0.25
    shade = 1 - 0.5 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 9.0 ** 2))
    sub = np.where(inside(yy, xx)[..., None], shoe, floor * shade[..., None])
    img = sub.reshape(H, 2, W, 2, 3).mean(axis=(1, 3)) + rng.normal(0, 2.0, (H, W, 3))
    bg = floor + rng.normal(0, 2.0, (H, W, 3))
    as8 = lambda a: _jpeg420(np.clip(a, 0, 255).astype(np.uint8))  # noqa: E731
    return as8(img), as8(bg), inside(*(np.mgrid[0:H, 0:W] + 0.5))


def test_contact_shadow_of_a_dark_shoe_is_backdrop():
    # the shadow next to the shoe is darker than the backdrop samples nearby, and the dark shoe as
    # a luma partner explains it as a mix: without the floor-shadow rule the outline swells into it
    with_rule, without = [], []
    for seed in range(6):
        img, bg, true = _shoe_in_a_shadow(seed)
        b = Background.from_rgb(bg)
        with_rule.append(scores(chroma_mask(img, b), true))
        without.append(scores(chroma_mask(img, b, shadow_step=0.0), true))
    with_rule, without = np.array(with_rule), np.array(without)
    gain = with_rule[:, 1] - without[:, 1]
    assert (gain >= 0).all() and gain.mean() >= 0.02, (with_rule, without)
    # the shoe's own outline kept (in this deep shadow its luma is the shadow's: the hardest case)
    assert with_rule[:, 0].min() >= 0.985 and with_rule[:, 0].mean() >= 0.995, with_rule
    assert (with_rule[:, 2] <= without[:, 2]).all()


def test_partner_luma_agrees_with_the_chroma():
    from dancestream.stages.silhouette import _partner_luma

    ybe = np.full(4, 100.0, np.float32)
    yp = np.float32([60, 60, 130, 100])  # a pixel darker, darker, brighter than the backdrop, equal
    a_c = np.float32([0.5, 1.0, 0.5, 0.0])
    mean, lo, hi = np.float32([150, 150, 150, 150]), np.float32([20, 60, 90, 99]), np.float32([140, 140, 160, 101])
    got = _partner_luma(mean, lo, hi, yp, ybe, a_c)
    # 60 = 0.5 * 20 + 0.5 * 100 (lo); 60 = 1.0 * 60 (lo); 130 = 0.5 * 160 + 0.5 * 100 (hi); a tie: the mean
    assert np.array_equal(got, np.float32([20, 60, 160, 150])), got


def test_chroma_beats_rgb_on_the_shadowed_floor(plain_take):
    # the same thresholding on RGB distance: at thresholds that keep 99 % of the true foreground,
    # the shadowed floor (darker than the background, away from the dancer) becomes foreground
    cams, bg, imgs, masks, _ = plain_take
    fp_chroma = fp_rgb = n_shadow = 0
    for f in range(len(imgs)):
        for c in range(len(cams)):
            true = masks[f, c]
            far = cv2.dilate(true.astype(np.uint8), np.ones((7, 7), np.uint8)) == 0
            ycc, ycc_bg = to_ycc(imgs[f, c]), to_ycc(bg[c])
            shadow = far & (ycc[..., 0] < 0.85 * ycc_bg[..., 0].astype(np.float32))
            d_c = chroma_distance(ycc, ycc_bg)
            d_rgb = np.linalg.norm(imgs[f, c].astype(np.float32) - bg[c].astype(np.float32), axis=-1)
            fp_chroma += int((shadow & (d_c > np.percentile(d_c[true], 1))).sum())
            fp_rgb += int((shadow & (d_rgb > np.percentile(d_rgb[true], 1))).sum())
            n_shadow += int(shadow.sum())
    assert n_shadow > 500
    assert fp_rgb > 3 * fp_chroma and fp_rgb > 0.2 * n_shadow, (fp_chroma, fp_rgb, n_shadow)
    # and the stage itself keeps the shadow out
    bgs = [Background.from_rgb(b) for b in bg]
    stage_fp = 0
    for c in range(len(cams)):
        far = cv2.dilate(masks[0, c].astype(np.uint8), np.ones((7, 7), np.uint8)) == 0
        stage_fp += int((far & chroma_mask(imgs[0, c], bgs[c])).sum())
    assert stage_fp < 0.02 * n_shadow


def test_empty_scene_and_exposure_change():
    rng = np.random.default_rng(0)
    bg = np.clip(rng.normal((40, 150, 60), 4, (240, 320, 3)), 0, 255).astype(np.uint8)
    b = Background.from_rgb(bg)
    assert not chroma_mask(bg, b).any()
    darker = np.clip(bg.astype(np.float32) * 0.8 + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8)
    assert chroma_mask(darker, b).sum() < 50
    img = darker.copy()
    img[100:140, 150:170] = (200, 60, 90)
    m = chroma_mask(img, b)
    assert m[102:138, 152:168].all() and m.sum() < 40 * 20 + 150


def test_foreground_at_the_image_edges():
    # regions of interest clipped by the image (and sizes not divisible by 4): nothing read or
    # written beyond the image, the parts at the edges found
    rng = np.random.default_rng(3)
    for H, W in ((240, 320), (62, 82)):
        bg = np.clip(rng.normal((40, 150, 60), 3, (H, W, 3)), 0, 255).astype(np.uint8)
        img = bg.copy()
        img[H - 10:, W - 12:] = (220, 180, 150)
        img[:8, :9] = (200, 60, 90)
        m = chroma_mask(img, Background.from_rgb(bg))
        assert m[H - 10:, W - 12:].all() and m[:8, :9].all() and m.sum() == 120 + 72, (H, W, m.sum())


def test_odd_sizes_reach_the_last_row_and_column():
    H, W = 61, 81
    bg = np.zeros((H, W, 3), np.uint8)
    bg[:] = (30, 120, 40)
    img = bg.copy()
    img[30:, 40:] = (200, 60, 60)  # a region touching the bottom and right edges
    m = chroma_mask(img, Background.from_rgb(bg))
    assert m[31:, 41:].all() and not m[:29].any() and not m[:, :39].any()


def test_stage_protocol_and_params():
    rng = np.random.default_rng(1)
    bg = np.clip(rng.normal((40, 150, 60), 3, (2, 60, 80, 3)), 0, 255).astype(np.uint8)
    img = bg.copy()
    img[:, 20:40, 30:50] = (220, 180, 150)
    from test_hull import ring_cameras

    ctx = Context(ring_cameras(2), Grid(voxel=0.1), bg, 1, 25.0)
    stage = ChromaSilhouette()
    var = stage.outputs(ctx)["silhouettes/mask"]
    assert var.dims == ("camera", "row", "col") and var.dtype == "bool"
    static = pickle.loads(pickle.dumps(stage.setup(ctx)))
    out = stage.compute(static, {"frames/image": img})["silhouettes/mask"]
    assert out.shape == (2, 60, 80) and out.dtype == bool
    assert out[:, 21:39, 31:49].all() and not out[:, :15].any()
    for bad in ({"threshold": -3}, {"window": 4}, {"refine": "no"}, {"colour": 1}, {"shadow_min": 1.5},
                {"luma_noise": 0, "luma_bias": 0}, {"gap_luma": 1.0}):
        with pytest.raises(GraphError, match="silhouette.chroma"):
            ChromaSilhouette(**bad)


def test_all_cameras_at_once_equal_one_by_one(plain_take):
    # the stage batches the coarse test and the scattered-pixel steps over the cameras
    from dancestream.stages.silhouette import SilhouetteStatic, silhouettes

    cams, bg, imgs, _, _ = plain_take
    bgs = [Background.from_rgb(b) for b in bg]
    both = silhouettes(imgs[0], SilhouetteStatic(bgs, {}))
    assert both.any() and np.array_equal(both, np.stack([chroma_mask(imgs[0, c], bgs[c]) for c in range(len(cams))]))


def _components_and_holes(m8: np.ndarray) -> tuple[int, int]:
    """8-connected foreground components and 4-connected background regions not touching the edge."""
    H, W = m8.shape
    n8 = cv2.connectedComponents(m8, connectivity=8)[0] - 1
    n4, _, st, _ = cv2.connectedComponentsWithStats(1 - m8, connectivity=4)
    holes = sum(1 for k in range(1, n4) if st[k, 0] > 0 and st[k, 1] > 0 and st[k, 0] + st[k, 2] < W and st[k, 1] + st[k, 3] < H)
    return n8, holes


def test_clean_mask_fills_every_hole_and_changes_nothing_else():
    from dancestream.stages.silhouette import clean_mask

    rng = np.random.default_rng(2)
    for _ in range(40):
        m = cv2.GaussianBlur(rng.random((30, 40)).astype(np.float32), (0, 0), rng.uniform(0.7, 2.5)) > 0.5
        n8, _ = _components_and_holes(m.astype(np.uint8))
        filled = clean_mask(m, 0, 1000)  # every hole filled, nothing else changed
        assert (filled >= m).all() and _components_and_holes(filled.astype(np.uint8)) == (n8, 0)


def test_clean_mask_matches_a_labelling_reference():
    # specks < min_area (8-connected) removed, holes < hole_area (4-connected, not touching the
    # edge) filled; with a few components (removed one by one) and with many (one lookup)
    from scipy import ndimage

    from dancestream.stages.silhouette import clean_mask

    rng = np.random.default_rng(5)
    for sigma, level in ((0.6, 0.75), (0.6, 0.3), (2.0, 0.5), (1.2, 0.55)):
        for _ in range(5):
            m = cv2.GaussianBlur(rng.random((60, 70)).astype(np.float32), (0, 0), sigma) > level * 0.5 + 0.25
            lab, n = ndimage.label(m, np.ones((3, 3)))
            want = m & (np.bincount(lab.ravel(), minlength=n + 1) >= 30)[lab]
            lab, n = ndimage.label(~want)
            area = np.bincount(lab.ravel(), minlength=n + 1)
            edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
            hole = area < 30
            hole[0] = False
            hole[edge] = False
            want = want | hole[lab]
            assert np.array_equal(clean_mask(m, 30, 30), want)
