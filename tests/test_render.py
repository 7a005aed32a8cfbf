"""The z-buffer splat renderer, the MP4 writer and the left-out-camera comparison."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from store_factory import make_store

import dancestream
from dancestream.cli import main
from dancestream.errors import TakeError
from dancestream.export.render import FOURCC, fit_camera, frame_points, heldout_error, orbit, render_video, splat
from dancestream.take.calibration import look_at


def _cam():
    return look_at("v", (0.0, -3.0, 1.0), (0.0, 0.0, 1.0), fx=200.0, width=160, height=120)


def test_splat_size_position_and_nearest_wins():
    cam = _cam()
    voxel = 0.03
    near = np.array([[0.0, -1.0, 1.0]])  # depth 2 m: 200 * 0.03 / 2 = 3 px square
    far = np.array([[0.0, 0.0, 1.0]])  # depth 3 m, same pixel centre
    for order in ([near, far], [far, near]):
        pts = np.concatenate(order)
        cols = np.array([[255, 0, 0], [0, 0, 255]] if order[0] is near else [[0, 0, 255], [255, 0, 0]], np.uint8)
        r = splat(pts, cols, voxel, cam)
        u, v = cam.project(near)[0]
        assert r.mask.sum() == 9  # the 3x3 near square covers the 2x2 far one
        rows, colsx = np.nonzero(r.mask)
        assert abs(colsx.mean() - u) <= 0.5 and abs(rows.mean() - v) <= 0.5
        assert (r.image[r.mask] == [255, 0, 0]).all()
        np.testing.assert_allclose(r.depth[r.mask], 2.0)
    behind = splat(np.array([[0.0, -4.0, 1.0]]), np.array([[9, 9, 9]], np.uint8), voxel, cam)
    assert not behind.mask.any()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("r")
    gt = make_store(root / "s.zarr", n_frames=3, take_dir=root / "take", not_done={"colour": [2]})
    return root, gt


def test_render_from_an_input_camera_matches_its_image(built):
    root, gt = built
    tree = dancestream.open(root / "s.zarr")
    cam = tree.dance.cameras()[1]
    pts, cols, voxel = frame_points(tree, 1)
    r = splat(pts, cols, voxel, cam)
    mask = gt["masks"][1, 1]
    iou = (r.mask & mask).sum() / (r.mask | mask).sum()
    assert iou > 0.8
    both = r.mask & mask
    mae = np.abs(r.image.astype(int) - gt["images"][1, 1].astype(int))[both].mean()
    assert mae < 20


def test_heldout_error(built):
    root, _ = built
    tree = dancestream.open(root / "s.zarr")
    res = heldout_error(tree, root / "take")
    assert res["camera"] == "held" and res["frames"] == 2  # frame 2 has no colour
    assert res["mae_rgb"] < 20 and res["mask_iou"] > 0.8 and res["coverage"] > 0.8
    # a wrong calibration shows up in the error
    from dancestream.take.calibration import read_calibration, write_calibration

    bad = root / "badtake"
    cam = read_calibration(root / "take" / "heldout")[0]
    shifted = look_at("held", cam.centre + np.array([0.4, 0.0, 0.3]), (0.0, 0.0, 0.9), fx=cam.K[0, 0])
    write_calibration(bad / "heldout", [shifted])
    import shutil

    shutil.copytree(root / "take" / "heldout" / "images", bad / "heldout" / "images")
    shutil.copytree(root / "take" / "heldout" / "background", bad / "heldout" / "background")
    worse = heldout_error(tree, bad)
    assert worse["mask_iou"] < res["mask_iou"] - 0.2
    with pytest.raises(TakeError, match="no heldout"):
        heldout_error(tree, root / "s.zarr")


def test_orbit_video(built, tmp_path):
    root, _ = built
    tree = dancestream.open(root / "s.zarr")
    out = tmp_path / "dance.mp4"
    n = render_video(tree, out, size=(160, 120))
    assert n == 3 and FOURCC == "mp4v"
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 3 and frames[0].shape == (120, 160, 3)
    assert all((f.max(axis=2) > 40).mean() > 0.02 for f in frames)  # the dancer is in every frame
    pts = frame_points(tree, 0)[0]
    cams = orbit(pts, 4, 160, 120)
    assert len({tuple(np.round(c.centre, 3)) for c in cams}) == 4
    c = fit_camera(pts, 0.0, 160, 120)
    uv = c.project(pts)
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] < 160).all() and (uv[:, 1] >= 0).all() and (uv[:, 1] < 120).all()


def test_render_cli(built, tmp_path):
    root, _ = built
    store = str(root / "s.zarr")
    assert main(["render", store, "--out", str(tmp_path / "o.mp4"), "--size", "96x80", "--frames", "0:2"]) == 0
    assert (tmp_path / "o.mp4").stat().st_size > 1000
    assert main(["render", store, "--out", str(tmp_path / "h.mp4"), "--camera", str(root / "take" / "heldout")]) == 0
    cap = cv2.VideoCapture(str(tmp_path / "h.mp4"))
    ok, f = cap.read()
    cap.release()
    assert ok and f.shape == (240, 320, 3)
    assert main(["render", store, "--out", str(tmp_path / "x.mp4"), "--camera", str(root / "take"), "--name", "nope"]) == 1


def test_end_to_end_synthetic_take_through_the_engine(tmp_path):
    """synth -> ingest -> run (silhouettes, hull, colour) -> left-out camera error, pictures, exports."""
    from dancestream.engine.graph import parse_graph
    from dancestream.engine.runner import run_graph
    from dancestream.grid import Grid
    from dancestream.synth import make_take
    from dancestream.take.ingest import ingest

    take, store = tmp_path / "take", tmp_path / "s.zarr"
    make_take(take, frames=2, cameras=8, seed=3, heldout=1, width=160, height=120, grid=Grid(voxel=0.02))
    ingest(take, store)
    graph = parse_graph({"volume": {"voxel": 0.02}, "stage": [{"plugin": "silhouette.chroma"}, {"plugin": "hull.carve"},
                                                            {"plugin": "colour.closest_to_mean"}]})
    run_graph(store, graph)
    tree = dancestream.open(store)
    res = heldout_error(tree, take)
    assert res["person_pixels"] == "ground truth" and res["frames"] == 2
    # thresholds for 160x120 images and 2 cm voxels (the hull misses what the silhouettes miss)
    assert res["mask_iou"] > 0.45 and res["coverage"] > 0.5
    assert res["mae_rgb"] < 35
    # the engine's store feeds the pictures and the exports too
    from dancestream.export.pictures import plots, sheet

    assert sheet(tree, 1).shape[0] > 300 and plots(tree).shape[0] > 300
    assert main(["export", str(store), "--format", "ply", "--out", str(tmp_path / "ply")]) == 0
    assert len(list((tmp_path / "ply").glob("*.ply"))) == 2
