"""Engine: outputs and done flags, no recompute on rerun, fingerprints, resume of a fold, lock."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import xarray as xr
import zarr

from dancestream.engine import store as st
from dancestream.engine.graph import parse_graph
from dancestream.engine.lock import lock_path
from dancestream.engine.registry import available, create, load, register
from dancestream.engine.runner import make_plan, run_graph
from dancestream.engine.stage import FrameStage, Var
from dancestream.errors import GraphError, StoreError
from dancestream.take.ingest import ingest

from conftest import write_tiny_take


def graph(offset=30, block=2, fold=True):
    doc = {"name": "t", "volume": {"voxel": 0.05}, "engine": {"block": block}, "stage": [{"plugin": "test.bright", "params": {"offset": offset}}]}
    if fold:
        doc["stage"].append({"plugin": "test.count"})
    return parse_graph(doc)


@pytest.fixture
def store(tmp_path):
    take = write_tiny_take(tmp_path / "take", frames=7)
    s = tmp_path / "s.zarr"
    ingest(take, s)
    return s


def test_outputs_done_flags_and_fold(store):
    rep = run_graph(store, graph())
    assert rep.stage_frames == {"test.bright": 7, "test.count": 7}
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    mask = tree["tmask"].ds["mask"].values
    img = tree["frames"].ds["image"].values
    bg = tree["frames"].ds["background"].values
    np.testing.assert_array_equal(mask, img.mean(-1) > bg.mean() + 30)
    assert tree["tmask"].ds["done"].values.all() and tree["tcount"].ds["done"].values.all()
    total = tree["tcount"].ds["total"].values
    np.testing.assert_array_equal(total, np.cumsum(mask.sum(axis=(1, 2, 3))))
    np.testing.assert_array_equal(tree["tmodel"].ds["first"].values, mask[0].sum(axis=(1, 2)))
    assert tree["tcount"].attrs["stage"] == "test.count"


def test_rerun_recomputes_nothing(store):
    run_graph(store, graph())
    stamp = {p: p.stat().st_mtime_ns for p in store.rglob("*") if p.is_file()}
    rep = run_graph(store, graph())
    assert rep.stage_frames == {}
    assert all(s["todo"] == 0 for s in rep.plan.summary())
    assert {p: p.stat().st_mtime_ns for p in store.rglob("*") if p.is_file()} == stamp


def test_resume_after_lost_frames_equals_uninterrupted(store, tmp_path):
    run_graph(store, graph())
    ref = xr.open_datatree(store, engine="zarr", consolidated=False)
    ref_total = ref["tcount"].ds["total"].values.copy()
    ref_mask = ref["tmask"].ds["mask"].values.copy()
    root = zarr.open_group(str(store), mode="r+")
    # as if killed: frame stage lost frames 2 and 5, fold stopped after frame 3
    for f in (2, 5):
        root["tmask/done"][f] = False
        root["tmask/mask"][f] = False
    for f in (4, 5, 6):
        root["tcount/done"][f] = False
        root["tcount/total"][f] = -1
    plan = make_plan(store, graph(), write=False)
    todo = {p.name: list(p.todo) for p in plan.stages}
    assert todo == {"test.bright": [2, 5], "test.count": [4, 5, 6]}
    rep = run_graph(store, graph())
    assert rep.stage_frames == {"test.bright": 2, "test.count": 3}
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    np.testing.assert_array_equal(tree["tcount"].ds["total"].values, ref_total)
    np.testing.assert_array_equal(tree["tmask"].ds["mask"].values, ref_mask)


def test_other_parameters_are_refused_unless_recomputed(store):
    run_graph(store, graph(offset=30))
    with pytest.raises(StoreError, match=r"other parameters.*--recompute test\.bright"):
        run_graph(store, graph(offset=10))
    rep = run_graph(store, graph(offset=10), recompute=["test.bright"])
    # the fold reads the recomputed masks, so it is recomputed too
    assert rep.stage_frames == {"test.bright": 7, "test.count": 7}
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    img, bg = tree["frames"].ds["image"].values, tree["frames"].ds["background"].values
    np.testing.assert_array_equal(tree["tmask"].ds["mask"].values, img.mean(-1) > bg.mean() + 10)


def test_graph_errors_are_one_line():
    with pytest.raises(GraphError, match="unknown stage 'nope'; available: .*hull.carve"):
        create("nope")
    with pytest.raises(GraphError, match="no \\[\\[stage\\]\\]"):
        parse_graph({"name": "x"})
    assert {"silhouette.chroma", "hull.carve", "colour.closest_to_mean"} <= set(available())


def test_stage_reading_an_unwritten_group_is_refused(store):
    g = parse_graph({"stage": [{"plugin": "test.count"}]})
    with pytest.raises(GraphError, match="reads 'tmask/mask', which no earlier stage"):
        make_plan(store, g, write=False)


class _AfterFold(FrameStage):
    """A frame stage that reads the fold's output (not schedulable: frames run before folds)."""

    name = "test.after_fold"
    inputs = ("tcount/total",)

    def outputs(self, ctx):
        return {"tafter/x": Var((), "int64")}

    def compute(self, static, inputs):
        return {"tafter/x": inputs["tcount/total"]}


def test_frame_stage_reading_a_fold_output_is_refused(store):
    register("test.after_fold", _AfterFold)
    g = parse_graph({"volume": {"voxel": 0.05}, "stage": [{"plugin": "test.bright"}, {"plugin": "test.count"}, {"plugin": "test.after_fold"}]})
    with pytest.raises(GraphError, match="frame stage 'test.after_fold' reads 'tcount/total', written by the fold 'test.count'"):
        make_plan(store, g, write=False)
    assert "tafter" not in zarr.open_group(str(store), mode="r")


def test_builtin_stages_load_through_entry_points():
    cls = load("hull.carve")
    assert cls.__module__ == "dancestream.stages.hull"


def test_lock_refuses_a_second_writer_and_a_killed_one_does_not_stick(store):
    code = textwrap.dedent(
        f"""
        import time
        from dancestream.engine.lock import store_lock
        with store_lock({str(store)!r}, "sleeper"):
            print("locked", flush=True)
            time.sleep(60)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(StoreError, match=rf"in use by another run \(pid {p.pid} .*sleeper"):
            run_graph(store, graph())
    finally:
        p.kill()
        p.wait()
    assert lock_path(store).exists()  # SIGKILL left it behind ...
    run_graph(store, graph())  # ... and it is taken over as stale
    assert not lock_path(store).exists()


def test_plain_open_datatree_sees_every_group_without_warnings(store):
    import warnings

    run_graph(store, graph())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tree = xr.open_datatree(store, engine="zarr")
    assert {"frames", "tmask", "tcount", "tmodel"} <= set(tree.children)
    assert tree["tcount"].ds["done"].values.all()


@pytest.mark.parametrize("scheduler", ["threads", "sync"])
def test_frames_stream_ahead_of_the_fold_in_a_bounded_window(store, scheduler):
    from dancestream.engine.runner import run_plan

    events = []
    plan = make_plan(store, graph(block=1))
    run_plan(plan, scheduler, workers=2, progress=events.append, window=2)
    done = {"test.bright": 0, "test.count": 0}
    order = []
    for e in events:
        if e["event"] == "advance":
            done[e["stage"]] = e["done"]
            order.append(e["stage"])
            # frame blocks start only within 2 blocks of the fold's next one
            assert done["test.bright"] - done["test.count"] <= 2, events
    assert done == {"test.bright": 7, "test.count": 7}
    # the fold did not wait for the whole take: it advanced before the last frame block
    assert order.index("test.count") < len(order) - 1 - order[::-1].index("test.bright")
    tree = xr.open_datatree(store, engine="zarr", consolidated=False)
    mask = tree["tmask"].ds["mask"].values
    np.testing.assert_array_equal(tree["tcount"].ds["total"].values, np.cumsum(mask.sum(axis=(1, 2, 3))))


def test_templates_do_not_grow_a_task_per_frame(store):
    """The lazy template is one Dask chunk per variable, whatever the take's length (its zarr
    chunks stay one frame): a task per chunk made the peak memory grow with the take."""
    from dancestream.engine.stage import Var

    ctx = st.context(store)
    var = {"occ": Var(("x", "y", "z"), "bool")}
    sizes = []
    for n in (7, 700):
        ctx.n_frames = n
        ds, enc = st.template(ctx, var)
        assert enc["occ"]["chunks"][0] == 1 and enc["done"]["chunks"] == (1,)
        sizes.append(sum(len(ds[v].data.__dask_graph__()) for v in ("occ", "done")))
    assert sizes[0] == sizes[1] <= 4, sizes


class _Levelled(FrameStage):
    """A frame stage calibrated once per take: each frame's mask count against the sample's mean."""

    name = "test.levelled"
    inputs = ("tmask/mask",)
    calls: list[list[int]] = []

    def outputs(self, ctx):
        return {"tlevel/excess": Var((), "float64")}

    def static_outputs(self, ctx):
        return {"tlevel_cal/mean": Var((), "float64")}

    def calibration_frames(self, ctx):
        return [0, 3, 6]

    def calibrate(self, static, samples):
        counts = [float(x["tmask/mask"].sum()) for x in samples]
        _Levelled.calls.append(counts)
        return {"tlevel_cal/mean": np.float64(np.mean(counts))}

    def calibrated(self, static, values):
        return float(values["tlevel_cal/mean"])

    def compute(self, static, inputs):
        assert isinstance(static, float), "the stored calibration is attached before compute"
        return {"tlevel/excess": np.float64(inputs["tmask/mask"].sum() - static)}


def test_frame_stage_calibrated_once_per_take_before_its_frames(store):
    register("test.levelled", _Levelled)
    g = parse_graph({"volume": {"voxel": 0.05}, "engine": {"block": 2},
                     "stage": [{"plugin": "test.bright"}, {"plugin": "test.levelled"}]})
    _Levelled.calls = []
    rep = run_graph(store, g)
    # the calibration ran the upstream stage on its frames; those were not computed twice
    assert rep.stage_frames["test.bright"] == 7 and rep.stage_frames["test.levelled"] == 7
    assert len(_Levelled.calls) == 1
    root = zarr.open_group(str(store), mode="r+")
    counts = np.asarray(root["tmask/mask"][:]).sum(axis=(1, 2, 3)).astype(float)
    assert float(root["tlevel_cal/mean"][...]) == pytest.approx(counts[[0, 3, 6]].mean())
    assert bool(root["tlevel_cal/calibrated"][...])
    excess = np.asarray(root["tlevel/excess"][:])
    np.testing.assert_allclose(excess, counts - counts[[0, 3, 6]].mean())
    # resume after lost frames: the stored calibration is used, not measured again
    for f in (1, 4):
        root["tlevel/done"][f] = False
        root["tlevel/excess"][f] = 0.0
    rep = run_graph(store, g)
    assert rep.stage_frames == {"test.levelled": 2} and len(_Levelled.calls) == 1
    np.testing.assert_array_equal(np.asarray(root["tlevel/excess"][:]), excess)
    # a calibration killed before its flag was set is made again
    root["tlevel_cal/calibrated"][...] = False
    root["tlevel/done"][2] = False
    run_graph(store, g)
    assert len(_Levelled.calls) == 2
    # recomputing upstream recalibrates on the new masks
    g10 = parse_graph({"volume": {"voxel": 0.05}, "engine": {"block": 2},
                       "stage": [{"plugin": "test.bright", "params": {"offset": 10}}, {"plugin": "test.levelled"}]})
    run_graph(store, g10, recompute=["test.bright"])
    assert len(_Levelled.calls) == 3
    counts10 = np.asarray(root["tmask/mask"][:]).sum(axis=(1, 2, 3)).astype(float)
    assert float(root["tlevel_cal/mean"][...]) == pytest.approx(counts10[[0, 3, 6]].mean())
