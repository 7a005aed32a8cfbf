"""The sheet and the plots: drawn with OpenCV, work with whatever groups a store has."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from store_factory import make_store

import dancestream
from dancestream.cli import main
from dancestream.errors import StoreError
from dancestream.export.pictures import PART_COLOURS, nice_ticks, plots, sheet, write_plots, write_sheet


def _read(path):
    img = cv2.imread(str(path))
    assert img is not None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _count(img, rgb, tol=6):
    return int((np.abs(img.astype(int) - np.array(rgb)).max(axis=2) <= tol).sum())


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    path = tmp_path_factory.mktemp("p") / "s.zarr"
    make_store(path, n_frames=4, not_done={"labels": [3]})
    return dancestream.open(path)


def test_sheet_has_views_outlines_labels_and_legend(full, tmp_path):
    out = write_sheet(full, 1, tmp_path / "sheet.png")
    img = _read(out)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert _count(img, (255, 255, 0), 0) > 200  # silhouette outlines
    # every part colour shows up: in the label renders and the legend, beyond the legend's swatch (15x15)
    for p, c in PART_COLOURS.items():
        assert _count_shaded(img, c) > 225 + 30, p  # legend swatch is 225 pixels


def _count_shaded(img, rgb, tol=5.0):
    """Pixels that are a (Lambert-)shaded version k * rgb of a colour, k in [0.3, 1]."""
    c = np.asarray(rgb, float)
    px = img.reshape(-1, 3).astype(float)
    k = px @ c / (c @ c)
    res = np.abs(px - k[:, None] * c).max(axis=1)
    return int(((res <= tol) & (k >= 0.3) & (k <= 1.02)).sum())


def test_sheet_with_only_hull(tmp_path):
    path = tmp_path / "s.zarr"
    make_store(path, n_frames=2, groups=("frames", "silhouettes", "hull"))
    img = sheet(dancestream.open(path), 0)
    assert _count(img, (255, 255, 0), 0) > 200
    # the shaded hull is drawn (grey pixels in the render row), no part-coloured labels
    h = img.shape[0]
    render_row = img[h // 2: h - 80]
    grey = (np.ptp(render_row.astype(int), axis=2) < 4) & (render_row.mean(axis=2) > 60)
    assert grey.sum() > 1000
    assert _count(render_row, PART_COLOURS["Body"], 2) == 0


def test_sheet_frame_not_done_anywhere(tmp_path):
    path = tmp_path / "s.zarr"
    make_store(path, n_frames=2, groups=("frames", "hull"), not_done={"frames": [1], "hull": [1]})
    with pytest.raises(StoreError, match="frame 1 is not done for any group"):
        sheet(dancestream.open(path), 1)


def test_plots_mark_failures(full, tmp_path):
    out = write_plots(full, tmp_path / "plots.png", threshold=0.5)
    img = _read(out)
    assert img.shape[0] >= 900
    strict, lenient = plots(full, threshold=0.5), plots(full, threshold=0.2)
    red = (220, 30, 30)
    assert _count(strict, red, 10) > _count(lenient, red, 10) + 30  # the x mark and the failure band


def test_nice_ticks():
    t = nice_ticks(0.0, 0.93)
    assert t[0] <= 0.0 and t[-1] >= 0.93 and len(t) <= 8
    assert np.allclose(np.diff(t), t[1] - t[0])


def test_show_and_plot_cli(tmp_path, capsys):
    path = tmp_path / "s.zarr"
    make_store(path, n_frames=3)
    assert main(["show", str(path), "--frame", "2", "--out", str(tmp_path / "a.png")]) == 0
    assert main(["plot", str(path), "--out", str(tmp_path / "b.png")]) == 0
    out = capsys.readouterr().out
    assert "a.png" in out and "b.png" in out
    assert _read(tmp_path / "a.png").shape[2] == 3 and _read(tmp_path / "b.png").shape[2] == 3
    assert main(["show", str(path), "--frame", "7", "--out", str(tmp_path / "c.png")]) == 1
