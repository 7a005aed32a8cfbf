"""Ingest: a good take makes a store; each bad input stops with one line and leaves no store."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import xarray as xr

from dancestream.errors import StoreError, TakeError
from dancestream.take.calibration import read_calibration, write_calibration
from dancestream.take.ingest import ingest

from conftest import write_tiny_take


def _no_store_left(store: Path) -> None:
    assert not store.exists()
    assert not list(store.parent.glob(store.name + ".tmp-*"))


def test_ingest_writes_frames_group(tiny_take, tmp_path):
    store = tmp_path / "s.zarr"
    assert ingest(tiny_take, store, fps=25) == "written"
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    fr = tree["frames"].ds
    assert fr["image"].dims == ("frame", "camera", "row", "col", "channel")
    assert fr["image"].shape == (4, 3, 24, 32, 3) and fr["image"].dtype == np.uint8
    assert list(fr["camera"].values) == ["01", "02", "03"]
    np.testing.assert_allclose(fr["time"].values, np.arange(4) / 25)
    assert fr["done"].values.all()
    img = cv2.imread(str(tiny_take / "images" / "02" / "000003.png"))[..., ::-1]
    np.testing.assert_array_equal(fr["image"].values[3, 1], img)
    cams = read_calibration(tiny_take)
    np.testing.assert_allclose(fr["R"].values[2], cams[2].R)
    assert fr["joints_t0"].shape == (16, 3)
    assert ingest(tiny_take, store) == "unchanged"


def _rewrite_extri(take: Path, mutate) -> None:
    cams = read_calibration(take)
    fs = cv2.FileStorage(str(take / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for c in cams:
        fs.write("", c.name)
    fs.endWriteStruct()
    for c in cams:
        for k, v in mutate(c).items():
            fs.write(k, v)
    fs.release()


def _extri(c, **over):
    d = {f"R_{c.name}": c.rvec.reshape(3, 1), f"Rot_{c.name}": c.R, f"T_{c.name}": c.T.reshape(3, 1)}
    d.update(over)
    return d


def bad_missing_image(t):
    (t / "images" / "02" / "000002.png").unlink()
    return r"images/02/000002\.png: image missing"


def bad_empty_image(t):
    (t / "images" / "01" / "000001.png").write_bytes(b"")
    return r"images/01/000001\.png: image file is empty"


def bad_unreadable_image(t):
    (t / "images" / "03" / "000003.png").write_bytes(b"not a png at all" * 10)
    return r"images/03/000003\.png: image could not be decoded"


def bad_frame_counts(t):
    shutil.copy(t / "images" / "01" / "000003.png", t / "images" / "01" / "000004.png")
    return r"different frame counts \(01: 5, 02: 4, 03: 4\)"


def bad_image_sizes(t):
    for f in sorted((t / "images" / "02").iterdir()):
        cv2.imwrite(str(f), np.zeros((20, 30, 3), np.uint8))
    return r"different image sizes"


def bad_missing_extrinsics(t):
    cams = read_calibration(t)
    full = t / "full"
    write_calibration(full, cams[:2])
    shutil.copy(full / "extri.yml", t / "extri.yml")
    return r"extri\.yml: camera 03 of intri\.yml is missing"


def bad_rotation(t):
    _rewrite_extri(t, lambda c: _extri(c, **{f"Rot_{c.name}": c.R * 1.5}))
    return r"Rot_01 is not a rotation"


def bad_rotation_disagrees(t):
    _rewrite_extri(t, lambda c: _extri(c, **{f"R_{c.name}": c.rvec.reshape(3, 1) + 0.2}))
    return r"Rot_01 disagrees with R_01"


def bad_nan(t):
    _rewrite_extri(t, lambda c: _extri(c, **{f"T_{c.name}": np.array([[np.nan], [0.0], [1.0]])}))
    return r"T_01 has NaN or infinite values"


def bad_inf_intrinsics(t):
    text = (t / "intri.yml").read_text()
    (t / "intri.yml").write_text(text.replace("data: [ 32.,", "data: [ .Inf,", 1))
    return r"K_01 has NaN or infinite values"


def bad_camera_name(t):
    for f in ("intri.yml", "extri.yml"):
        p = t / f
        p.write_text(p.read_text().replace('- "02"', '- "../02"', 1))
    return r"camera name '\.\./02' is not a plain name"


def bad_no_background(t):
    (t / "background" / "03.png").unlink()
    return r"no background image for camera 03"


BAD = [v for k, v in dict(globals()).items() if k.startswith("bad_")]


@pytest.mark.parametrize("spoil", BAD, ids=[f.__name__[4:] for f in BAD])
def test_bad_input_is_one_clear_line_and_leaves_no_store(tmp_path, spoil):
    take = write_tiny_take(tmp_path / "take")
    pattern = spoil(take)
    store = tmp_path / "s.zarr"
    with pytest.raises(TakeError) as err:
        ingest(take, store)
    msg = str(err.value)
    assert "\n" not in msg
    assert re.search(pattern, msg), msg
    _no_store_left(store)


def test_existing_store_of_another_take_is_refused_and_kept(tmp_path):
    a = write_tiny_take(tmp_path / "a", frames=3)
    b = write_tiny_take(tmp_path / "b", frames=5)
    store = tmp_path / "s.zarr"
    ingest(a, store)
    before = sorted(p.relative_to(store) for p in store.rglob("*"))
    with pytest.raises(StoreError, match="holds another take"):
        ingest(b, store)
    assert sorted(p.relative_to(store) for p in store.rglob("*")) == before
    assert xr.open_zarr(store, group="frames", consolidated=False)["image"].shape[0] == 3


def test_existing_folder_that_is_not_a_store_is_refused(tiny_take, tmp_path):
    store = tmp_path / "s.zarr"
    store.mkdir()
    (store / "keep.txt").write_text("mine")
    with pytest.raises(StoreError, match="not a dancestream store"):
        ingest(tiny_take, store)
    assert (store / "keep.txt").read_text() == "mine"


def test_video_take(tmp_path):
    take = write_tiny_take(tmp_path / "take", frames=5)
    (take / "videos").mkdir()
    for cam in ("01", "02", "03"):
        vw = cv2.VideoWriter(str(take / "videos" / f"{cam}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 12.0, (32, 24))
        assert vw.isOpened()
        for f in sorted((take / "images" / cam).iterdir()):
            vw.write(cv2.imread(str(f)))
        vw.release()
        shutil.rmtree(take / "images" / cam)
    store = tmp_path / "v.zarr"
    ingest(take, store)
    fr = xr.open_zarr(store, group="frames", consolidated=False)
    assert fr["image"].shape == (5, 3, 24, 32, 3)
    assert float(fr.attrs["fps"]) == pytest.approx(12.0)
