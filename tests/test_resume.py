"""Kill a real `dancestream run` subprocess with SIGKILL at several points, rerun, compare."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from dancestream.take.ingest import ingest

from conftest import write_tiny_take

TESTS = Path(__file__).resolve().parent
GRAPH = """
name = "t"
[volume]
voxel = 0.05
[engine]
block = 3
[[stage]]
plugin = "test.bright"
[[stage]]
plugin = "test.count"
"""

# Runs the CLI in a fresh process; with KILL=key:frame it dies by SIGKILL half-way through
# writing that frame of that variable (a torn region write), like a machine losing power.
SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {tests!r})
    import conftest  # registers the test stages
    from dancestream.engine import store as st
    kill = os.environ.get("KILL")
    if kill:
        key, frame = kill.rsplit(":", 1)
        orig = st.write_frame
        def torn(root, k, f, v):
            if k == key and f == int(frame):
                arr = root[k]
                if arr.ndim > 1 and arr.shape[1] > 1:
                    arr[f, : arr.shape[1] // 2] = v[: arr.shape[1] // 2]
                os.kill(os.getpid(), signal.SIGKILL)
            orig(root, k, f, v)
        st.write_frame = torn
    from dancestream.cli import main
    sys.exit(main(sys.argv[1:]))
    """
).format(tests=str(TESTS))


def _run(store: Path, graph: Path, kill: str | None = None) -> subprocess.CompletedProcess:
    env = {"KILL": kill} if kill else {}
    import os

    return subprocess.run(
        [sys.executable, "-c", SCRIPT, "run", str(store), "--graph", str(graph)],
        capture_output=True, text=True, env={**os.environ, **env}, timeout=120,
    )


def _arrays(store: Path) -> dict[str, np.ndarray]:
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    return {f"{g}/{v}": tree[g].ds[v].values for g in ("tmask", "tcount", "tmodel") for v in tree[g].ds.data_vars}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    take = write_tiny_take(tmp / "take", frames=10)
    (tmp / "g.toml").write_text(GRAPH)
    store = tmp / "ref.zarr"
    ingest(take, store)
    r = _run(store, tmp / "g.toml")
    assert r.returncode == 0, r.stderr
    return take, tmp / "g.toml", _arrays(store)


@pytest.mark.parametrize("kill", ["tmask/mask:4", "tcount/per_camera:0", "tcount/total:7", "tcount/per_camera:9"])
def test_killed_run_resumes_to_the_same_store(reference, tmp_path, kill):
    take, graph, ref = reference
    store = tmp_path / "s.zarr"
    ingest(take, store)
    r = _run(store, graph, kill)
    assert r.returncode == -9, (r.returncode, r.stderr)
    again = _run(store, graph)
    assert again.returncode == 0, again.stderr
    # it says how much it recomputes, and it recomputes less than everything
    todo = [int(line.split()[1]) for line in again.stdout.splitlines() if "frames to compute" in line]
    assert len(todo) == 2 and 0 < sum(todo) < 20, again.stdout
    got = _arrays(store)
    assert got.keys() == ref.keys()
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
