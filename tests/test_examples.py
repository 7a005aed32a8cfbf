"""Every script in examples/ runs on a tiny take/store, as a user would run it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from store_factory import make_store, write_take

import dancestream

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args: str) -> str:
    res = subprocess.run([sys.executable, str(EXAMPLES / script), *map(str, args)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    return write_take(tmp_path_factory.mktemp("ex") / "take", n_frames=3, n_cameras=4)


def test_part_centroid(tmp_path):
    store = tmp_path / "s.zarr"
    make_store(store, n_frames=3)
    out = _run("part_centroid.py", store, "--part", "L-ForeArm", "--frames", "0:3", "--out", tmp_path / "c.png")
    assert sum(l.startswith("frame ") for l in out.splitlines()) == 3
    img = cv2.imread(str(tmp_path / "c.png"))
    assert img is not None and img.shape[1] > 1000


def test_custom_stage(take, tmp_path):
    store = tmp_path / "s.zarr"
    out = _run("custom_stage.py", take, store, "--voxel", "0.04")
    assert "silhouette.rgbdiff': 3" in out
    tree = dancestream.open(store)
    assert tree.dance.done("hull").all() and tree.dance.done("colour").all()
    # the custom silhouettes found the dancer: a few percent of each image, and a solid hull
    share = float(tree["silhouettes"]["mask"].isel(frame=0).mean())
    assert 0.01 < share < 0.2
    assert 300 < len(tree.dance.voxels(0).points) < 20000


def test_local_cluster(take, tmp_path):
    store = tmp_path / "s.zarr"
    out = _run("local_cluster.py", take, store, "--workers", "2", "--voxel", "0.04")
    assert "on 2 workers" in out
    tree = dancestream.open(store)
    assert tree.dance.done("colour").all()
    assert np.asarray(tree["colour"]["surface"].isel(frame=2).values).sum() > 100
