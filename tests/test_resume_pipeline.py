"""The real pipeline killed by SIGKILL at random moments resumes to a bit-identical store."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from dancestream.engine.graph import default_graph_path
from dancestream.grid import Grid
from dancestream.synth import make_take
from dancestream.take.ingest import ingest

FRAMES = 10  # enough fold frames after the kill point that the kill lands before the end, even under load
GROUPS = ("silhouettes", "hull", "colour", "labels", "pose", "model")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("resume")
    take = make_take(tmp / "take", frames=FRAMES, cameras=6, seed=33, heldout=0, width=160, height=120, grid=Grid(voxel=0.02))
    graph = tmp / "graph.toml"
    graph.write_text(default_graph_path().read_text().replace("voxel = 0.01", "voxel = 0.02").replace("block = 16", "block = 2"))
    ref = tmp / "ref.zarr"
    ingest(take, ref)
    p = _cli(ref, graph)
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out
    return take, graph, _arrays(ref)


def _cli(store: Path, graph: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dancestream.cli", "run", str(store), "--graph", str(graph)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _arrays(store: Path) -> dict[str, np.ndarray]:
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    return {f"{g}/{v}": tree[g].ds[v].values for g in GROUPS for v in tree[g].ds.data_vars}


def _done(store: Path, group: str) -> int:
    """Frames done in ``group`` (the done array alone is opened: fast polling)."""
    try:
        return int(np.asarray(zarr.open_array(str(store / group / "done"), mode="r")[:]).sum())
    except (KeyError, FileNotFoundError, ValueError):
        return 0


@pytest.mark.parametrize("group,when", [("hull", 3), ("labels", 2), ("labels", 5)])
def test_sigkill_then_rerun_equals_uninterrupted(setup, tmp_path, group, when):
    take, graph, ref = setup
    store = tmp_path / "s.zarr"
    ingest(take, store)
    p = _cli(store, graph)
    t0 = time.time()
    while _done(store, group) < when and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.005)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert _done(store, "labels") < FRAMES, "the run finished before it could be killed"
    again = _cli(store, graph)
    out, _ = again.communicate(timeout=600)
    assert again.returncode == 0, out
    assert "frames to compute" in out
    got = _arrays(store)
    assert set(got) == set(ref), set(got) ^ set(ref)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
