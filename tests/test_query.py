"""dancestream.open, the .dance accessor and `dancestream query` against a contract-conforming store."""
from __future__ import annotations


import numpy as np
import pytest
from plyfile import PlyData
from store_factory import GRID, make_store

import dancestream
from dancestream.cli import main
from dancestream.errors import StoreError
from dancestream.model.skeleton import PARTS, label_of


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    path = tmp_path_factory.mktemp("q") / "s.zarr"
    gt = make_store(path, n_frames=4, not_done={"labels": [3], "colour": [2]})
    return path, gt


def _centres(gt_labels: np.ndarray, lv: int) -> np.ndarray:
    return GRID.centres(np.argwhere(gt_labels == lv))


def test_open_returns_datatree_with_accessor(built):
    path, _ = built
    tree = dancestream.open(path)
    assert {"frames", "silhouettes", "hull", "colour", "labels", "pose"} <= set(tree.children)
    assert list(tree.dance.frames) == [0, 1, 2, 3]
    assert tree.dance.fps == pytest.approx(10.0)
    assert list(tree.dance.done_frames("labels")) == [0, 1, 2]
    cams = tree.dance.cameras()
    assert [c.name for c in cams] == ["cam00", "cam01", "cam02"]
    assert (cams[0].width, cams[0].height) == (320, 240)


def test_part_points_and_colours_match_truth(built):
    path, gt = built
    tree = dancestream.open(path)
    pv = tree.dance.part("L-ForeArm", frame=1)
    want = _centres(gt["labels"][1], label_of("L-ForeArm"))
    assert len(pv.points) == len(want) > 20
    got = {tuple(np.round(p, 4)) for p in pv.points}
    assert got == {tuple(np.round(p, 4)) for p in want}
    # surface voxels carry the stored colours; interior ones a surface colour of the same part
    idx = GRID.index(pv.points)
    truth = gt["rgb"][1][tuple(idx.T)]
    surf = gt["surface"][1][tuple(idx.T)]
    assert np.array_equal(pv.surface, surf)
    assert np.array_equal(pv.colours[surf], truth[surf])
    assert (pv.colours.sum(axis=1) > 0).all()
    assert pv.volume == pytest.approx(len(want) * GRID.voxel**3)


def test_part_without_colour_frame_gives_points_and_no_colours(built):
    path, gt = built
    tree = dancestream.open(path)
    pv = tree.dance.part("Head", frame=2)  # colour not done at frame 2
    assert len(pv.points) == int((gt["labels"][2] == 1).sum())
    assert not pv.colours.any()


def test_volume_and_centroid_over_time_honour_done(built):
    path, gt = built
    tree = dancestream.open(path)
    vol = tree.dance.volume()
    cen = tree.dance.centroid()
    assert vol.dims == ("frame", "part") and cen.dims == ("frame", "part", "xyz")
    for f in range(3):
        counts = np.bincount(gt["labels"][f].ravel(), minlength=12)[1:]
        np.testing.assert_allclose(vol.isel(frame=f).values, counts * GRID.voxel**3)
        for k, p in enumerate(PARTS, start=1):
            np.testing.assert_allclose(cen.isel(frame=f).sel(part=p).values, _centres(gt["labels"][f], k).mean(axis=0), atol=1e-9)
    # frame 3 holds real-looking (shifted) labels but is not done: NaN, not data
    assert np.isnan(vol.isel(frame=3).values).all() and np.isnan(cen.isel(frame=3).values).all()
    ratio = tree.dance.volume_ratio()
    np.testing.assert_allclose(ratio.isel(frame=0).values, 1.0)


def test_clear_errors(built):
    path, _ = built
    tree = dancestream.open(path)
    with pytest.raises(StoreError, match="parts are: Head, Body"):
        tree.dance.part("LeftArm", frame=0)
    with pytest.raises(StoreError, match=r"out of range; the store has frames 0\.\.3"):
        tree.dance.part("Head", frame=40)
    with pytest.raises(StoreError, match=r"not done for 'labels' \(done frames: 0-2\)"):
        tree.dance.part("Head", frame=3)
    with pytest.raises(StoreError, match="no such store"):
        dancestream.open(path.parent / "missing.zarr")


def test_reading_one_frame_reads_only_that_frame(tmp_path):
    """Corrupt every chunk of the other frames: reading frame 0 must not touch them."""
    path = tmp_path / "s.zarr"
    make_store(path, n_frames=3)
    broken = 0
    for var in ("labels/part", "colour/rgb", "colour/surface", "hull/occupancy"):
        for chunk in (path / var / "c").glob("[12]/**/*"):
            if chunk.is_file():
                chunk.write_bytes(b"not a zstd chunk")
                broken += 1
    assert broken > 10
    tree = dancestream.open(path)
    assert len(tree.dance.part("Body", frame=0).points) > 100
    assert len(tree.dance.voxels(0).points) > 100
    with pytest.raises(Exception):
        tree.dance.part("Body", frame=1)


def test_query_cli_writes_ply_and_csv(built, tmp_path, capsys):
    path, gt = built
    out = tmp_path / "part.ply"
    assert main(["query", str(path), "--frame", "1", "--part", "R-ForeArm", "--out", str(out)]) == 0
    assert "R-ForeArm at frame 1" in capsys.readouterr().out
    ply = PlyData.read(str(out))["vertex"]
    n = int((gt["labels"][1] == label_of("R-ForeArm")).sum())
    assert ply.count == n and set(ply["label"]) == {label_of("R-ForeArm")}
    csv = tmp_path / "part.csv"
    assert main(["query", str(path), "--frame", "1", "--part", "R-ForeArm", "--out", str(csv)]) == 0
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert rows.shape == (n, 8)
    np.testing.assert_allclose(np.sort(rows[:, 2]), np.sort(np.asarray(ply["z"], float)), atol=1e-4)


def test_query_cli_errors_are_one_line(built, capsys):
    path, _ = built
    assert main(["query", str(path), "--frame", "99", "--part", "Head"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "frames 0..3" in err
    assert main(["query", str(path), "--frame", "0", "--part", "Tail"]) == 1
    assert "L-ForeArm" in capsys.readouterr().err


def test_over_time_on_a_frame_selection_and_as_dataset(built):
    path, gt = built
    tree = dancestream.open(path)
    whole = tree.dance.centroid()
    part = tree.dance.centroid(frames="1:3")
    assert list(part["frame"].values) == [1, 2]
    np.testing.assert_allclose(part.values, whole.sel(frame=[1, 2]).values)
    assert list(tree.dance.volume(frames=[0, 3])["frame"].values) == [0, 3]
    with pytest.raises(StoreError, match="out of range"):
        tree.dance.volume(frames=[7])
    ds = tree.dance.part("Body", frame=0).to_dataset()
    assert ds.sizes["voxel"] == int((gt["labels"][0] == label_of("Body")).sum()) and ds.attrs["part"] == "Body"
