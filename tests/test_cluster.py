"""A LocalCluster with 2 worker processes gives the same store as the local run."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from dancestream.commands.pipeline import make_client
from dancestream.engine.graph import parse_graph
from dancestream.engine.runner import run_graph
from dancestream.take.ingest import ingest

from conftest import write_tiny_take

TESTS = str(Path(__file__).resolve().parent)


@pytest.fixture(scope="module")
def client():
    # the worker processes import the test stages from conftest
    os.environ["PYTHONPATH"] = os.pathsep.join([TESTS] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    c, cluster = make_client(None, 2)  # the cluster `dancestream run --workers 2` starts
    yield c
    c.close()
    cluster.close()


def _graph(sleep=0.0):
    params = {"sleep": sleep} if sleep else {}
    return parse_graph({"volume": {"voxel": 0.05}, "engine": {"block": 2}, "stage": [{"plugin": "test.bright", "params": params}, {"plugin": "test.count"}]})


def _same(a, b):
    ta = xr.open_datatree(a, engine="zarr", consolidated=False)
    tb = xr.open_datatree(b, engine="zarr", consolidated=False)
    for g in ("tmask", "tcount", "tmodel"):
        for v in ta[g].ds.data_vars:
            np.testing.assert_array_equal(ta[g].ds[v].values, tb[g].ds[v].values, err_msg=f"{g}/{v}")


def test_two_workers_equal_local_run(tmp_path, client):
    take = write_tiny_take(tmp_path / "take", frames=9)
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    ingest(take, a)
    ingest(take, b)
    run_graph(a, _graph())
    events = []
    from distributed import get_task_stream

    with get_task_stream(client) as ts:
        rep = run_graph(b, _graph(), scheduler=client, progress=events.append)
    assert rep.stage_frames == {"test.bright": 9, "test.count": 9}
    assert [e["done"] for e in events if e["stage"] == "test.count" and e["event"] == "advance"] == [2, 4, 6, 8, 9]
    _same(a, b)
    # the per-frame blocks really spread over both workers
    workers = {t["worker"] for t in ts.data if "frames" in str(t["key"])}
    assert len(workers) == 2, workers


def _profiling(dask_worker) -> tuple[bool, int]:
    return bool(dask_worker.profile_recent.get("count")), len(dask_worker.profile_history)


def test_workers_keep_no_profile_history(client):
    """distributed's profiler would keep a profile per second per worker (tens of MB per run)."""
    import time

    client.submit(time.sleep, 0.5, pure=False).result()
    assert all(n == 0 and not sampled for sampled, n in client.run(_profiling).values())


def test_a_killed_worker_loses_and_corrupts_no_frame(tmp_path, client):
    import signal
    import threading
    import time

    take = write_tiny_take(tmp_path / "take", frames=12)
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    ingest(take, a)
    ingest(take, b)
    run_graph(a, _graph(sleep=0.3))
    pids = list(client.run(os.getpid).values())
    killed = []

    def killer():
        time.sleep(1.5)  # some blocks done, others under way
        os.kill(pids[0], signal.SIGKILL)
        killed.append(pids[0])

    t = threading.Thread(target=killer)
    t.start()
    run_graph(b, _graph(sleep=0.3), scheduler=client)
    t.join()
    assert killed
    _same(a, b)
    assert xr.open_zarr(b, group="tcount", consolidated=False)["done"].values.all()
