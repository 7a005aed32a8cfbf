"""End to end on a tiny synthetic take: synth -> ingest -> run graphs/paper.toml -> evaluate."""
from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from dancestream.cli import main
from dancestream.engine.graph import default_graph_path
from dancestream.grid import Grid
from dancestream.model.skeleton import JOINTS, PARTS
from dancestream.synth import make_take

FRAMES = 6


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    take = make_take(tmp / "take", frames=FRAMES, cameras=8, seed=21, heldout=1, grid=Grid(voxel=0.02))
    graph = tmp / "graph.toml"
    text = default_graph_path().read_text().replace("voxel = 0.01", "voxel = 0.02")
    graph.write_text(text)
    store = tmp / "store.zarr"
    assert main(["ingest", str(take), str(store)]) == 0
    assert main(["run", str(store), "--graph", str(graph), "--quiet"]) == 0
    return take, store, graph


def test_store_follows_the_contract(pipeline):
    _, store, _ = pipeline
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    expect = {
        "frames": {"image", "background", "K", "dist", "R", "T", "done"},
        "silhouettes": {"mask", "done"},
        "hull": {"occupancy", "done"},
        "colour": {"rgb", "surface", "done"},
    }
    for g, names in expect.items():
        assert names <= set(tree[g].ds.data_vars), (g, set(tree[g].ds.data_vars))
        assert tree[g].ds["done"].values.all() if "done" in names else True
    assert tree["silhouettes"].ds["mask"].dims == ("frame", "camera", "row", "col")
    assert tree["hull"].ds["occupancy"].dims == ("frame", "x", "y", "z")
    assert tree["colour"].ds["rgb"].dims == ("frame", "x", "y", "z", "channel")
    assert tree["hull"].ds["occupancy"].dtype == bool and tree["colour"].ds["rgb"].dtype == np.uint8
    np.testing.assert_allclose(tree["hull"].ds["x"].values[:2], [-0.99, -0.97])
    assert list(tree["colour"].ds["channel"].values) == ["r", "g", "b"]
    assert tree["hull"].ds["time"].attrs["units"] == "s"
    if "labels" in tree:
        lab = tree["labels"].ds["part"]
        assert lab.dtype == np.uint8 and lab.attrs["flag_meanings"].split() == list(PARTS)
        assert list(tree["pose"].ds["joint"].values) == list(JOINTS)
        assert tree["pose"].ds["joint_position"].dims == ("frame", "joint", "xyz")
        assert tree["pose"].ds["fit_score"].dims == ("frame", "part")


def test_scores_against_ground_truth(pipeline, tmp_path):
    take, store, _ = pipeline
    out = tmp_path / "scores.json"
    assert main(["evaluate", str(store), str(take), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["frames"] == FRAMES
    assert res["silhouette"]["iou_mean"] > 0.85
    assert res["hull"]["recall"] > 0.95
    assert 0.8 < res["hull"]["volume_ratio"] < 2.5
    assert res["colour"]["greenish_share_mean"] < 0.05


def test_status_after_run_shows_every_stage_done(pipeline, capsys):
    _, store, graph = pipeline
    assert main(["status", str(store), "--graph", str(graph)]) == 0
    out = capsys.readouterr().out
    assert "a rerun would compute nothing" in out
    for g in ("silhouettes", "hull", "colour"):
        assert f"{FRAMES}/{FRAMES} done" in [l for l in out.splitlines() if l.strip().startswith(g)][0]
