import cv2
import numpy as np
import pytest

from dancestream.take.calibration import Camera, look_at, read_calibration, write_calibration


def _cam(dist=(0.05, -0.02, 0.001, -0.001, 0.003)):
    return look_at("01", (3.0, 0.5, 1.6), (0, 0, 1), fx=300.0, dist=np.array(dist))


def test_project_agrees_with_cv2():
    cam = _cam()
    pts = np.random.default_rng(1).uniform([-1, -1, 0], [1, 1, 2], (500, 3))
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(cam.R)[0], cam.T, cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(pts), ref.reshape(-1, 2), atol=1e-9)


def test_known_point_lands_on_its_pixel_and_rays_invert_projection():
    cam = _cam()
    target = np.array([[0.0, 0.0, 1.0]])  # look_at's target: the principal point
    np.testing.assert_allclose(cam.project(target)[0], cam.K[:2, 2], atol=1e-6)
    px = np.array([[10.0, 20.0], [300.0, 200.0], [160.0, 120.0]])
    d = cam.rays(px)
    pts = cam.centre + 2.5 * d
    np.testing.assert_allclose(cam.project(pts), px, atol=1e-4)


def test_points_behind_camera_are_nan():
    cam = _cam()
    behind = cam.centre + (cam.centre - np.array([0, 0, 1.0]))
    assert np.isnan(cam.project(behind[None])).all()


def test_calibration_round_trip(tmp_path):
    cams = [_cam(), look_at("02", (-3, 0, 1.0), (0, 0, 1), fx=280.0)]
    write_calibration(tmp_path, cams)
    back = read_calibration(tmp_path)
    assert [c.name for c in back] == ["01", "02"]
    for a, b in zip(cams, back):
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.T, b.T, atol=1e-9)
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.dist, b.dist)


def test_none_names_are_skipped_and_D_accepted(tmp_path):
    cam = _cam()
    fs = cv2.FileStorage(str(tmp_path / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for n in ("01", "none"):
        fs.write("", n)
    fs.endWriteStruct()
    fs.write("K_01", cam.K)
    fs.write("D_01", cam.dist.reshape(1, 5))
    fs.release()
    write_calibration(tmp_path / "x", [cam])
    (tmp_path / "extri.yml").write_text((tmp_path / "x" / "extri.yml").read_text())
    back = read_calibration(tmp_path)
    assert [c.name for c in back] == ["01"]
    np.testing.assert_allclose(back[0].dist, cam.dist)


def test_camera_rejects_bad_shapes():
    with pytest.raises(ValueError):
        Camera("a", np.eye(2), np.zeros(5), np.eye(3), np.zeros(3))
