"""Synthetic takes: layout, ground-truth consistency with the images, body, motion, determinism."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dancestream.grid import Grid
from dancestream.model.skeleton import JOINTS, PARTS
from dancestream.synth import make_take, read_ground_truth
from dancestream.synth.body import build_figure, proportions, support
from dancestream.synth.materials import make_look
from dancestream.synth.motion import dance, keep_inside
from dancestream.take.calibration import read_calibration

J = {n: i for i, n in enumerate(JOINTS)}


@pytest.fixture(scope="module")
def take(tmp_path_factory) -> Path:
    """4 cameras x 3 frames at 1 cm (the grid the IoU threshold is stated for)."""
    return make_take(tmp_path_factory.mktemp("synth") / "take", frames=3, cameras=4, seed=0)


@pytest.fixture(scope="module")
def gt(take):
    return read_ground_truth(take).load()


def _small(root: Path, **kw) -> Path:
    args = dict(frames=2, cameras=2, heldout=0, grid=Grid(voxel=0.04))
    args.update(kw)
    return make_take(root, **args)


def test_layout_and_calibration(take, gt):
    cams = read_calibration(take)
    assert [c.name for c in cams] == ["01", "02", "03", "04"]
    held = read_calibration(take / "heldout")
    assert [c.name for c in held] == ["H1"]
    for c in cams:
        files = sorted((take / "images" / c.name).glob("*.jpg"))
        assert [f.name for f in files] == ["000000.jpg", "000001.jpg", "000002.jpg"]
        img = cv2.imread(str(files[0]))
        assert img.shape == (240, 320, 3)
        assert cv2.imread(str(take / "background" / f"{c.name}.jpg")).shape == (240, 320, 3)
    assert len(list((take / "heldout" / "images" / "H1").glob("*.jpg"))) == 3
    assert list(gt["camera"].values) == ["01", "02", "03", "04"]
    assert gt["camera"].dtype.kind in "OT" and gt["joint"].dtype.kind in "OT"  # written as object str
    assert list(gt["joint"].values) == list(JOINTS)
    j0 = json.loads((take / "init" / "joints_t0.json").read_text())
    assert j0["units"] == "m"
    np.testing.assert_allclose([j0["joints"][n] for n in JOINTS], gt["joints"].values[0], atol=1e-12)


def test_ground_truth_format(take, gt):
    import zarr

    assert gt["mask"].dims == ("frame", "camera", "row", "col") and gt["mask"].dtype == bool
    assert gt["labels"].dims == ("frame", "x", "y", "z") and gt["labels"].dtype == np.uint8
    assert gt["garment"].dtype == bool and gt["joints"].dtype == np.float64
    assert gt["heldout_mask"].shape == (3, 1, 240, 320)
    grid = Grid()
    for i, ax in enumerate("xyz"):
        np.testing.assert_allclose(gt[ax].values, grid.axis(i))
    assert list(gt["labels"].attrs["flag_values"]) == list(range(1, 12))
    assert gt["labels"].attrs["flag_meanings"].split() == list(PARTS)
    for k in ("fps", "seed", "kimono", "size", "width", "height", "generator"):
        assert k in gt.attrs
    z = zarr.open_group(str(take / "gt.zarr"), mode="r")
    assert z["labels"].chunks == (1, 50, 50, 50)
    assert z["mask"].chunks[0] == 1
    assert "zstd" in str(z["labels"].compressors).lower()
    # the gt.zarr path works as well as the take folder
    assert read_ground_truth(take / "gt.zarr")["labels"].shape == gt["labels"].shape


def test_projection_agrees_with_cv2_and_known_points_land_in_the_mask(take, gt):
    cams = read_calibration(take)
    joints = gt["joints"].values
    for c in cams:
        pts = joints[0]
        ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(c.R)[0], c.T, c.K, c.dist)
        np.testing.assert_allclose(c.project(pts), ref.reshape(-1, 2), atol=1e-9)
    for f in range(3):
        # points deep inside the body: the head's middle and the pelvis
        inner = np.array([0.5 * (joints[f, J["head_top"]] + joints[f, J["neck"]]), joints[f, J["pelvis"]], 0.5 * (joints[f, J["neck"]] + joints[f, J["spine"]])])
        for k, c in enumerate(cams):
            uv = np.rint(c.project(inner)).astype(int)
            for u, v in uv:
                assert 0 <= u < 320 and 0 <= v < 240
                assert gt["mask"].values[f, k, v, u], f"frame {f} camera {c.name} pixel {(u, v)}"


def _splat(cam, occ: np.ndarray, grid: Grid) -> np.ndarray:
    """Pixels hit by the projected centres of the surface voxels of ``occ``, holes filled."""
    from scipy import ndimage

    surf = occ & ~ndimage.binary_erosion(occ)
    c = grid.centres(np.argwhere(surf))
    uv = np.rint(cam.project(c)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    m = np.zeros((cam.height, cam.width), bool)
    m[uv[ok, 1], uv[ok, 0]] = True
    # interior pixels are covered by the volume behind the surface
    return ndimage.binary_fill_holes(m)


def test_label_volume_reprojects_onto_the_true_masks(take, gt):
    cams = read_calibration(take)
    grid = Grid()
    ious, covs = [], []
    for f in (0, 2):
        occ = (gt["labels"].values[f] > 0) | gt["garment"].values[f]
        for k, c in enumerate(cams):
            m = _splat(c, occ, grid)
            t = gt["mask"].values[f, k]
            ious.append((m & t).sum() / (m | t).sum())
            covs.append((m & t).sum() / t.sum())
    assert min(ious) > 0.9, ious
    assert min(covs) >= 0.97, covs


def test_every_part_present_with_plausible_volumes_and_t_pose(gt):
    lab = gt["labels"].values[0]
    counts = np.bincount(lab.ravel(), minlength=12)[1:]
    assert np.all(counts > 0), dict(zip(PARTS, counts))
    share = dict(zip(PARTS, counts / counts.sum()))
    body_vol = counts.sum() * 1e-6  # m^3 at 1 cm
    assert 0.045 < body_vol < 0.09, body_vol  # an adult of ~1.7 m (about 60-75 kg)
    bounds = {"Head": (0.04, 0.12), "Body": (0.15, 0.35), "Waist": (0.08, 0.22), "R-UpperArm": (0.01, 0.05), "R-ForeArm": (0.008, 0.04), "R-Thigh": (0.06, 0.16), "R-Shin": (0.03, 0.1)}
    for p, (lo, hi) in bounds.items():
        assert lo < share[p] < hi, (p, share[p])
        q = p.replace("R-", "L-")
        assert abs(share[p] - share[q]) < 0.1 * share[p], (p, share[p], share[q])
    j = gt["joints"].values[0]
    for s in "rl":
        assert abs(j[J[f"{s}_wrist"], 2] - j[J[f"{s}_shoulder"], 2]) < 0.03
        assert abs(j[J[f"{s}_elbow"], 2] - j[J[f"{s}_shoulder"], 2]) < 0.03
    span = np.linalg.norm(j[J["r_wrist"]] - j[J["l_wrist"]])
    assert 1.2 < span < 1.6
    assert 1.6 < j[J["head_top"], 2] < 1.85
    assert not gt["garment"].values.any()


def test_motion_is_a_dance_within_the_volume():
    seed = 3
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    P = proportions(rng, 1.0)
    look = make_look(rng, P.scale)
    poses = keep_inside(dance(180, 30.0, seed, P), lambda p, e: support(p, P, look, False, e), 0.95, 30.0)[:150]
    Jt = np.array([p.joints for p in poses])
    step = np.linalg.norm(np.diff(Jt, axis=0), axis=2)
    assert np.percentile(step, 95) < 0.04 and step.max() < 0.08, (np.percentile(step, 95), step.max())
    assert np.ptp(Jt[:60], axis=0).max() > 0.3  # moving within the first 2 s
    # a full spin plus the turning: the pelvis heading sweeps well over 360 degrees
    yaw = np.unwrap([math.atan2(p.frames["Waist"][1, 2], p.frames["Waist"][0, 2]) for p in poses])
    assert np.degrees(np.ptp(yaw)) > 360
    # arms cross in front of the torso: a wrist on the other side of the body, in front of it
    crossed = 0
    for p in poses:
        Rb = p.frames["Body"]  # columns: down, forward, right
        for s, sgn in (("r", 1), ("l", -1)):
            v = p[f"{s}_wrist"] - p["neck"]
            crossed += (sgn * (v @ Rb[:, 2]) < -0.05) and (v @ Rb[:, 1] > 0.1)
    assert crossed > 5
    # knees bend; feet on the floor; the body inside the cube
    knee = [np.degrees(np.arccos(np.clip(((p["r_hip"] - p["r_knee"]) @ (p["r_ankle"] - p["r_knee"])) / (np.linalg.norm(p["r_hip"] - p["r_knee"]) * np.linalg.norm(p["r_ankle"] - p["r_knee"])), -1, 1))) for p in poses]
    assert min(knee) < 150 and max(knee) > 168  # standing legs are straight to within ~10 degrees
    boxes = [build_figure(p, P, look).aabb() for p in poses]
    assert min(b[0][2] for b in boxes) > -1e-6 and min(b[0][2] for b in boxes) < 0.005
    assert max(max(abs(b[0][:2]).max(), abs(b[1][:2]).max()) for b in boxes) < 1.0
    assert Jt[:, :, :2].min() > -1 and Jt[:, :, :2].max() < 1


def test_determinism_seeds_and_frame_count_independence(tmp_path):
    a = _small(tmp_path / "a")
    b = _small(tmp_path / "b")
    c = _small(tmp_path / "c", seed=1)
    d = _small(tmp_path / "d", frames=1)
    for f in ("000000.jpg", "000001.jpg"):
        ia = cv2.imread(str(a / "images" / "01" / f))
        assert np.array_equal(ia, cv2.imread(str(b / "images" / "01" / f)))
        assert np.abs(ia.astype(int) - cv2.imread(str(c / "images" / "01" / f)).astype(int)).mean() > 5
    assert np.array_equal(cv2.imread(str(a / "images" / "02" / "000000.jpg")), cv2.imread(str(d / "images" / "02" / "000000.jpg")))
    ga, gc = read_ground_truth(a), read_ground_truth(c)
    np.testing.assert_array_equal(ga["labels"].values, read_ground_truth(b)["labels"].values)
    np.testing.assert_array_equal(ga["joints"].values[:1], read_ground_truth(d)["joints"].values)
    assert not np.allclose(ga["joints"].values, gc["joints"].values)


def test_kimono_adds_garment_and_widens_masks(tmp_path):
    plain = read_ground_truth(_small(tmp_path / "p", frames=1, grid=Grid(voxel=0.02)))
    kim = read_ground_truth(_small(tmp_path / "k", frames=1, grid=Grid(voxel=0.02), kimono=True))
    g = kim["garment"].values[0]
    assert g.sum() * 0.02**3 > 0.02  # tens of litres of loose cloth
    assert not (g & (kim["labels"].values[0] > 0)).any()
    # the body underneath is the same
    np.testing.assert_array_equal(plain["labels"].values, kim["labels"].values)
    mp, mk = plain["mask"].values[0], kim["mask"].values[0]
    for k in range(mp.shape[0]):
        assert mk[k].sum() > 1.15 * mp[k].sum()
        assert (mk[k] & mp[k]).sum() >= 0.99 * mp[k].sum()


def test_floor_shadow_darkens_without_changing_chroma_much(take, gt):
    from scipy import ndimage

    found = 0
    for k, name in enumerate(gt["camera"].values):
        img = cv2.imread(str(take / "images" / name / "000000.jpg"))
        bg = cv2.imread(str(take / "background" / f"{name}.jpg"))
        a = cv2.cvtColor(img, cv2.COLOR_BGR2YCrCb).astype(float)
        b = cv2.cvtColor(bg, cv2.COLOR_BGR2YCrCb).astype(float)
        d = a - b
        away = ~ndimage.binary_dilation(gt["mask"].values[0, k], iterations=4)
        sh = away & (d[..., 0] < -12)
        if sh.sum() < 20:
            continue
        found += 1
        dy, dcr, dcb = (np.abs(d[..., i][sh]).mean() for i in range(3))
        assert dcr < 0.6 * dy and dcb < 0.6 * dy, (name, dy, dcr, dcb)
    assert found >= 2


def test_overlaps_go_to_the_limb_the_voxel_lies_along(gt):
    """At the T-pose, joint planes split neighbouring parts where their solids overlap (the core
    near the bone), rather than the bigger blob taking the overlap."""
    from dancestream.model.skeleton import label_of

    lab = gt["labels"].values[0]
    j = gt["joints"].values[0]
    pts = Grid().centres(np.argwhere(lab > 0))
    lv = lab[lab > 0]
    cases = (("R-UpperArm", "r_elbow", "R-ForeArm", ("r_shoulder", "r_elbow"), 0.025), ("L-UpperArm", "l_elbow", "L-ForeArm", ("l_shoulder", "l_elbow"), 0.025),
             ("Body", "spine", "Waist", ("neck", "spine"), 0.08), ("R-Thigh", "r_knee", "R-Shin", ("r_hip", "r_knee"), 0.035))
    for a, joint, b, parent_bone, core in cases:
        axis = j[J[parent_bone[1]]] - j[J[parent_bone[0]]]
        axis /= np.linalg.norm(axis)
        s = (pts - j[J[joint]]) @ axis  # > 0 beyond the joint, away from the parent bone
        radial = np.linalg.norm((pts - j[J[joint]]) - s[:, None] * axis, axis=1)
        near = (np.abs(s) < 0.06) & (radial < core)
        pa, pb = (lv == label_of(a)) & near, (lv == label_of(b)) & near
        assert pa.sum() > 50 and pb.sum() > 50, (a, b)
        assert (s[pa] > 0.006).mean() < 0.02, (a, (s[pa] > 0.006).mean())
        assert (s[pb] < -0.006).mean() < 0.02, (b, (s[pb] < -0.006).mean())


def test_cloth_is_never_green_and_some_kimonos_are_skin_like():
    import colorsys

    pinkish = 0
    for seed in range(200):
        look = make_look(np.random.default_rng(seed))
        for m in (look.top, look.bottom, look.robe, look.obi, look.sleeve):
            for c in (m.a, m.b):
                r, g, b = c
                assert g <= max(r, b) + 0.02, (seed, c)  # never green, not even green-leaning cyan
        h, s, v = colorsys.rgb_to_hsv(*look.robe.a)
        pinkish += (h < 0.07 or h > 0.95) and s < 0.5 and v > 0.75
    assert 30 < pinkish < 140  # a real trap for skin detectors on some seeds, not all


def test_rewriting_a_take_leaves_nothing_stale(tmp_path):
    root = _small(tmp_path / "t", frames=3, cameras=3, heldout=1)
    _small(root, frames=1, cameras=2)
    assert sorted(p.name for p in (root / "images").iterdir()) == ["01", "02"]
    assert [p.name for p in (root / "images" / "01").iterdir()] == ["000000.jpg"]
    assert sorted(p.name for p in (root / "background").iterdir()) == ["01.jpg", "02.jpg"]
    assert read_ground_truth(root).sizes["frame"] == 1
    assert not (root / "heldout" / "intri.yml").exists()
