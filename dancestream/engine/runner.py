"""Plan a graph file over a store and stream its frames through the stages.

Plan (pure bookkeeping, then templates):
  * each stage's fingerprint = plugin, version, parameters, voxel grid and its inputs'
    fingerprints, so changing a stage invalidates what depends on it;
  * a group made with another fingerprint is refused unless its stage is recomputed;
  * per stage, the frames whose ``done`` flag is not set are to do.

Tasks (a list linear in the number of frames, run by :func:`run_plan`):
  * each stage's one-time setup, shared by its tasks (on a cluster: once per worker);
  * ``calibrate:<stage>``: a frame stage's per-take calibration (its ``static_outputs``), before
    any frame block: the frame stages before it run on its sample frames, then the values are
    stored and flagged ``<group>/calibrated``; frame blocks read them back from the store;
  * ``frames-b``: all frame stages over block ``b`` of frames, in graph order, each frame's
    outputs written and flagged done before the next; blocks run in parallel;
  * ``fold:<stage>-b``: the fold over block ``b``, after block ``b - 1`` of the same fold and
    after ``frames-b``: a sequential chain of blocks, each carrying nothing but what it wrote
    (the next block reads frame ``t - 1`` back from the store).

Streaming: tasks are submitted window by window (local threads and a distributed Client
alike), so nothing proportional to the take's length is in flight at once.
"""
from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from dancestream.engine import store as st
from dancestream.engine.graph import Graph
from dancestream.engine.registry import create
from dancestream.engine.stage import Context, FoldStage, FrameStage, Stage, Var
from dancestream.errors import DanceError, GraphError, StoreError

Progress = Callable[[dict], None]

#: The flag the engine adds to a frame stage's static groups: its calibration is stored.
CALIBRATED = Var((), "bool", attrs={"long_name": "calibration complete"})


class StageFailed(DanceError):
    """A stage raised while computing a frame."""


@dataclass
class StagePlan:
    stage: Stage
    fingerprint: str
    groups: list[str]
    todo: np.ndarray  # frame indices to compute
    recreated: bool = False
    static_groups: list[str] = field(default_factory=list)
    calibrate: list[int] | None = None  # a frame stage's calibration frames, when it is to do

    @property
    def name(self) -> str:
        return self.stage.name


@dataclass
class Plan:
    store: str
    ctx: Context
    stages: list[StagePlan]
    block: int

    def summary(self) -> list[dict]:
        n = self.ctx.n_frames
        return [
            {"stage": p.name, "kind": p.stage.kind, "todo": int(len(p.todo)), "done": n - int(len(p.todo)), "total": n, "recreated": p.recreated}
            for p in self.stages
        ]


@dataclass
class RunReport:
    plan: Plan
    seconds: float
    stage_seconds: dict[str, float] = field(default_factory=dict)
    stage_frames: dict[str, int] = field(default_factory=dict)
    setup_seconds: dict[str, float] = field(default_factory=dict)


def _group(key: str) -> str:
    if "/" not in key:
        raise GraphError(f"variable {key!r} must be named 'group/var'")
    return key.split("/", 1)[0]


def make_plan(store: Any, graph: Graph, recompute: Iterable[str] = (), write: bool = True) -> Plan:
    """Fingerprint the stages, check the store, write missing templates, list frames to do.

    Parameters
    ----------
    store : path or URL
    graph : Graph
    recompute : iterable of str
        Stage names to recompute from scratch (``"all"`` for every stage); their downstream
        stages are recomputed too.
    write : bool
        When False, nothing is written (for ``status``): the plan says what a run would do.
    """
    store = st.store_path(store)
    ctx = st.context(store, graph.grid)
    root = st.open_root(store, mode="r+" if write else "r")
    stages = [create(s.plugin, s.params) for s in graph.stages]
    recompute = set(recompute)
    if "all" in recompute:
        recompute = {s.name for s in stages}
    unknown = recompute - {s.name for s in stages}
    if unknown:
        raise GraphError(f"--recompute: no stage {', '.join(sorted(unknown))} in the graph; stages: {', '.join(s.name for s in stages)}")
    producer: dict[str, tuple[str, str]] = {}  # group -> (stage, fingerprint)
    producer["frames"] = ("ingest", str(root.attrs.get("take_fingerprint")))
    plans, recreated_names = [], set()
    fold_groups: set[str] = set()  # groups a fold writes (frame stages run before folds: may not read them)
    for stage in stages:
        outs = dict(stage.outputs(ctx))
        if not isinstance(stage, (FrameStage, FoldStage)):
            raise GraphError(f"stage {stage.name!r} is neither a FrameStage nor a FoldStage")
        statics = dict(stage.static_outputs(ctx))
        if isinstance(stage, FrameStage):  # a calibration is complete when its flag is set
            statics.update({f"{g}/calibrated": CALIBRATED for g in {_group(k) for k in statics}})
        upstream = []
        for key in stage.inputs:
            g = _group(key)
            if g not in producer:
                raise GraphError(f"stage {stage.name!r} reads {key!r}, which no earlier stage of the graph writes")
            if isinstance(stage, FrameStage) and g in fold_groups:
                raise GraphError(f"frame stage {stage.name!r} reads {key!r}, written by the fold {producer[g][0]!r}: "
                                 "frame stages run before the folds; make it a fold stage or run it in a second graph")
            upstream.append(producer[g])
        fp = st.fingerprint(
            {"plugin": stage.name, "version": stage.version, "params": stage.params, "grid": ctx.grid.to_dict(), "upstream": sorted(set(upstream))}
        )
        groups = sorted({_group(k) for k in outs})
        static_groups = sorted({_group(k) for k in statics})
        for g in groups + static_groups:
            if g in producer or g == "frames":
                raise GraphError(f"stage {stage.name!r} writes group {g!r}, which {producer.get(g, ('ingest',))[0]} already writes")
            producer[g] = (stage.name, fp)
            if isinstance(stage, FoldStage):
                fold_groups.add(g)
        want = stage.name in recompute or any(u[0] in recreated_names for u in upstream)
        existing = [g for g in groups + static_groups if g in root]
        stale = [g for g in existing if root[g].attrs.get("fingerprint") != fp]
        if stale and not want:
            old = root[stale[0]].attrs.get("stage", "?")
            raise StoreError(
                f"{store}: group '{stale[0]}' was made by {old} with other parameters (fingerprint "
                f"{root[stale[0]].attrs.get('fingerprint')} != {fp}); rerun with --recompute {stage.name}"
            )
        # a template is complete when every declared variable (and done flag) exists: a run
        # killed while writing templates leaves an incomplete group, which is simply rewritten
        declared: dict[str, set[str]] = defaultdict(set)
        for k in list(outs) + list(statics):
            declared[_group(k)].add(k.split("/", 1)[1])
        for g in groups:
            declared[g].add("done")
        complete = all(g in root and declared[g] <= set(root[g].array_keys()) for g in groups + static_groups)
        recreate = want or not complete
        attrs = {"stage": stage.name, "fingerprint": fp, "params": json.dumps(stage.params, sort_keys=True, default=str), "version": stage.version}
        if recreate and write:
            for g in groups:
                ds, enc = st.template(ctx, {k.split("/", 1)[1]: v for k, v in outs.items() if _group(k) == g})
                st.write_template(store, g, ds, enc, attrs)
            for g in static_groups:
                ds, enc = st.template(ctx, {k.split("/", 1)[1]: v for k, v in statics.items() if _group(k) == g}, per_frame=False)
                st.write_template(store, g, ds, enc, attrs)
        if recreate and (want or stale):
            recreated_names.add(stage.name)
        if recreate:
            todo = np.arange(ctx.n_frames)
        else:
            ok = np.logical_and.reduce([st.done(root, g) for g in groups])
            if isinstance(stage, FoldStage):  # a fold resumes after its last contiguous done frame
                first = int(np.argmin(ok)) if not ok.all() else ctx.n_frames
                todo = np.arange(first, ctx.n_frames)
            else:
                todo = np.flatnonzero(~ok)
        calibrate = None
        if isinstance(stage, FrameStage) and static_groups and len(todo):
            if recreate or not all(bool(root[f"{g}/calibrated"][...]) for g in static_groups):
                calibrate = sorted({int(f) for f in stage.calibration_frames(ctx)})
                if not calibrate or not 0 <= calibrate[0] <= calibrate[-1] < ctx.n_frames:
                    raise GraphError(f"stage {stage.name!r}: calibration frames {calibrate[:3]}... not in 0..{ctx.n_frames - 1}")
        plans.append(StagePlan(stage, fp, groups, todo, recreate and (want or bool(stale)), static_groups, calibrate))
    if write and any(p.recreated or len(p.todo) == ctx.n_frames for p in plans):
        st.consolidate(store)
    return Plan(store, ctx, plans, graph.block)


# --------------------------------------------------------------------------- tasks


def _setup(stage: Stage, ctx: Context) -> Any:
    t0 = time.perf_counter()
    static = stage.setup(ctx)
    _SETUP_SECONDS[stage.name] = time.perf_counter() - t0  # read by local runs only
    return static


_SETUP_SECONDS: dict[str, float] = {}


def _check_outputs(stage: Stage, out: dict, declared: Iterable[str], frame: int) -> None:
    missing = set(declared) - set(out)
    extra = set(out) - set(declared)
    if missing or extra:
        raise StageFailed(f"stage {stage.name!r} frame {frame}: returned {sorted(out)}, declared {sorted(declared)}")


def frame_block(store: str, stages: list[Stage], statics: list[Any], frames: list[int], todo: dict[str, set[int]], ctx: Context) -> dict:
    """Run the frame stages over ``frames``; returns per-stage seconds and frame counts."""
    root = st.ArrayCache(st.open_group(store, mode="r+"))
    secs: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    declared = {s.name: list(s.outputs(ctx)) for s in stages}
    statics = [_with_calibration(s, static, root, ctx) if todo[s.name].intersection(frames) else static
               for s, static in zip(stages, statics)]
    for f in frames:
        cache: dict[str, np.ndarray] = {}
        for stage, static in zip(stages, statics):
            if f not in todo[stage.name]:
                continue
            inputs = {k: cache[k] if k in cache else st.read_frame(root, k, f) for k in stage.inputs}
            t0 = time.perf_counter()
            try:
                out = stage.compute(static, inputs)
            except DanceError:
                raise
            except Exception as e:  # noqa: BLE001 - name the stage and frame
                raise StageFailed(f"stage {stage.name!r} failed on frame {f}: {type(e).__name__}: {e}") from e
            secs[stage.name] += time.perf_counter() - t0
            count[stage.name] += 1
            _check_outputs(stage, out, declared[stage.name], f)
            for k, v in out.items():
                st.write_frame(root, k, f, v)
            for g in sorted({_group(k) for k in out}):
                st.mark_done(root, g, f)
            cache.update(out)
    return {"secs": dict(secs), "count": dict(count), "frames": list(frames)}


def _with_calibration(stage: Stage, static: Any, root: Any, ctx: Context) -> Any:
    """A frame stage's setup with its stored calibration attached (unchanged without one)."""
    keys = list(stage.static_outputs(ctx)) if isinstance(stage, FrameStage) else []
    if not keys:
        return static
    for g in sorted({_group(k) for k in keys}):
        if not bool(root[f"{g}/calibrated"][...]):
            raise StageFailed(f"stage {stage.name!r}: its calibration ('{g}') is not in the store; run the graph again")
    return stage.calibrated(static, {k: np.asarray(root[k][...]) for k in keys})


def calibrate_block(store: str, stages: list[FrameStage], statics: list[Any], frames: list[int], todo: dict[str, set[int]], ctx: Context) -> dict:
    """Calibrate the last of ``stages`` on ``frames`` and store the result.

    The stages before it first run on those frames what they have to do there (written and
    flagged done, as in a frame block); then the last stage's ``calibrate`` reads its inputs
    frame by frame; its values are written, then its static groups flagged ``calibrated``.
    """
    stage, static = stages[-1], statics[-1]
    result = frame_block(store, stages[:-1], statics[:-1], frames, todo, ctx)
    root = st.ArrayCache(st.open_group(store, mode="r+"))
    samples = ({k: st.read_frame(root, k, f) for k in stage.inputs} for f in frames)
    t0 = time.perf_counter()
    try:
        values = stage.calibrate(static, samples)
    except DanceError:
        raise
    except Exception as e:  # noqa: BLE001 - name the stage
        raise StageFailed(f"stage {stage.name!r} failed to calibrate on frames {frames[0]}..{frames[-1]}: {type(e).__name__}: {e}") from e
    result["secs"][stage.name] = result["secs"].get(stage.name, 0.0) + time.perf_counter() - t0
    keys = list(stage.static_outputs(ctx))
    _check_outputs(stage, values, keys, frames[0])
    for k in keys:
        arr, v = root[k], np.asarray(values[k])
        if v.shape != arr.shape or v.dtype != arr.dtype:
            raise StoreError(f"{k}: calibration has shape {v.shape} {v.dtype}, store expects {arr.shape} {arr.dtype}")
        arr[...] = v
    for g in sorted({_group(k) for k in keys}):
        root[f"{g}/calibrated"][...] = True
    return result


def fold_block(store: str, stage: FoldStage, static: Any, frames: list[int], ctx: Context) -> dict:
    """Run a fold stage over consecutive ``frames`` (after the previous block finished)."""
    root = st.ArrayCache(st.open_group(store, mode="r+"))
    outs = list(stage.outputs(ctx))
    statics = list(stage.static_outputs(ctx))
    model: dict[str, np.ndarray] | None = None
    prev: dict[str, np.ndarray] | None = None
    secs, n = 0.0, 0
    for f in frames:
        inputs = {k: st.read_frame(root, k, f) for k in stage.inputs}
        t0 = time.perf_counter()
        try:
            if f == 0:
                model, out = stage.init(static, inputs)
                _check_outputs(stage, model, statics, 0)
            else:
                if model is None:
                    model = {k: np.asarray(root[k][...]) for k in statics}
                if prev is None:
                    prev = {k: st.read_frame(root, k, f - 1) for k in outs}
                out = stage.step(static, model, prev, inputs)
        except DanceError:
            raise
        except Exception as e:  # noqa: BLE001
            raise StageFailed(f"stage {stage.name!r} failed on frame {f}: {type(e).__name__}: {e}") from e
        secs += time.perf_counter() - t0
        n += 1
        _check_outputs(stage, out, outs, f)
        if f == 0:
            for k, v in model.items():
                arr = root[k]
                v = np.asarray(v)
                if v.shape != arr.shape or v.dtype != arr.dtype:
                    raise StoreError(f"{k}: model has shape {v.shape} {v.dtype}, store expects {arr.shape} {arr.dtype}")
                arr[...] = v
        for k, v in out.items():
            st.write_frame(root, k, f, v)
        for g in sorted({_group(k) for k in out}):
            st.mark_done(root, g, f)
        prev = out
    return {"secs": {stage.name: secs}, "count": {stage.name: n}, "frames": list(frames)}


@dataclass
class BlockTask:
    """One task: the frame stages or one fold over a block of frames.

    ``deps`` are the keys of the tasks that must have finished first (a fold block waits for
    its frames and for the previous block of the same fold, and of the fold before it).
    """

    key: str
    block: int
    fn: Callable[..., dict]
    args: tuple
    setups: tuple[str, ...]  # stage names whose setup result is passed after ``args``
    deps: tuple[str, ...] = ()

    @property
    def is_fold(self) -> bool:
        return self.key.startswith("fold:")


def build_tasks(plan: Plan) -> list[BlockTask]:
    """The block tasks of a plan, frame blocks first, each fold's blocks in order.

    The list is linear in the number of frames, but nothing holds more than a window of it in
    flight (see :func:`run_plan`).
    """
    B, n, ctx = plan.block, plan.ctx.n_frames, plan.ctx
    frame_plans = [p for p in plan.stages if isinstance(p.stage, FrameStage)]
    fold_plans = [p for p in plan.stages if isinstance(p.stage, FoldStage)]
    tasks: list[BlockTask] = []
    frame_keys: dict[int, str] = {}
    todo = {p.name: set(int(f) for f in p.todo) for p in frame_plans}
    for b0 in range(0, n, B):
        frames = list(range(b0, min(n, b0 + B)))
        active = [p for p in frame_plans if todo[p.name].intersection(frames)]
        if not active:
            continue
        key = f"frames-{b0 // B}"
        sub = {p.name: todo[p.name].intersection(frames) for p in active}
        # the frame stages' setups are passed as one list (frame_block's ``statics``)
        tasks.append(BlockTask(key, b0 // B, _frame_task, (plan.store, [p.stage for p in active], frames, sub, ctx), tuple(p.name for p in active)))
        frame_keys[b0 // B] = key
    previous_fold: dict[int, str] = {}
    for p in fold_plans:
        if not len(p.todo):
            continue
        first, prev_key, this_fold = int(p.todo[0]), None, {}
        for b0 in range((first // B) * B, n, B):
            frames = [f for f in range(b0, min(n, b0 + B)) if f >= first]
            key = f"fold:{p.name}-{b0 // B}"
            deps = tuple(d for d in (prev_key, frame_keys.get(b0 // B), previous_fold.get(b0 // B)) if d is not None)
            tasks.append(BlockTask(key, b0 // B, _fold_task, (plan.store, p.stage, frames, ctx), (p.name,), deps))
            this_fold[b0 // B] = prev_key = key
        previous_fold = this_fold
    return tasks


def _frame_task(store: str, stages: list[Stage], frames: list[int], todo: dict[str, set[int]], ctx: Context, *statics: Any) -> dict:
    return frame_block(store, stages, [_resolve(s) for s in statics], frames, todo, ctx)


def _calibrate_task(store: str, stages: list[FrameStage], frames: list[int], todo: dict[str, set[int]], ctx: Context, *statics: Any) -> dict:
    return calibrate_block(store, stages, [_resolve(s) for s in statics], frames, todo, ctx)


def _calibrate(plan: Plan, statics: dict[str, Any], pool: "_Pool", finished: Callable[[dict], None]) -> None:
    """Run the frame stages' calibrations, in graph order, before any frame block.

    A calibration runs the frame stages before it on its sample frames; those frames are then
    done for them and leave their lists of frames to do.
    """
    frame_plans = [p for p in plan.stages if isinstance(p.stage, FrameStage)]
    for i, p in enumerate(frame_plans):
        if not p.calibrate:
            continue
        chain = frame_plans[: i + 1]
        todo = {q.name: set(int(f) for f in q.todo).intersection(p.calibrate) for q in chain[:-1]}
        todo[p.name] = set()
        fut = pool.submit(f"calibrate:{p.name}", _calibrate_task, plan.store, [q.stage for q in chain], list(p.calibrate),
                          todo, plan.ctx, *(statics.get(q.name) for q in chain))
        finished(pool.result(pool.wait_any([fut])[0]))
        for q in chain[:-1]:
            q.todo = np.setdiff1d(q.todo, p.calibrate)
        p.calibrate = None


def _fold_task(store: str, stage: FoldStage, frames: list[int], ctx: Context, static: Any) -> dict:
    return fold_block(store, stage, _resolve(static), frames, ctx)


def run_plan(plan: Plan, scheduler: Any = None, workers: int | None = None, progress: Progress | None = None, window: int | None = None) -> RunReport:
    """Execute a plan on local threads, in this thread (``"sync"``) or on a ``distributed.Client``.

    Frames stream through in a bounded window: at most one task per worker thread is in flight,
    a ready fold block always goes first, and a frame block is started only when it is fewer
    than ``window`` blocks ahead of the slowest fold's next block (without a fold, only the
    in-flight bound applies). Memory therefore does not grow with the take's length, per-frame
    stages run ahead of the fold, and the fold never waits for frames it does not need yet.

    Parameters
    ----------
    scheduler : None, "threads", "sync" or a distributed.Client
    workers : int, optional
        Threads for the local scheduler (default: the CPUs this process may use).
    progress : callable, optional
        Receives events ``{"event": "start"|"advance"|"end", "stage", "done", "total"}``.
    window : int, optional
        How many blocks the per-frame stages may run ahead of the fold (default: twice the
        worker threads, at least 2).
    """
    n = plan.ctx.n_frames
    done_count = {p.name: n - len(p.todo) for p in plan.stages}
    report = RunReport(plan, 0.0)
    emit = progress or (lambda e: None)
    for p in plan.stages:
        emit({"event": "start", "stage": p.name, "done": done_count[p.name], "total": n})
    t0 = time.perf_counter()

    def finished(result: dict) -> None:
        for name, c in result["count"].items():
            done_count[name] += c
            report.stage_frames[name] = report.stage_frames.get(name, 0) + c
            report.stage_seconds[name] = report.stage_seconds.get(name, 0.0) + result["secs"].get(name, 0.0)
            emit({"event": "advance", "stage": name, "done": done_count[name], "total": n})

    if any(len(p.todo) for p in plan.stages):
        if scheduler is None or isinstance(scheduler, str):
            if scheduler not in (None, "threads", "sync"):
                raise GraphError(f"unknown scheduler {scheduler!r}; use 'threads', 'sync' or a distributed Client")
            pool: _Pool = _SyncPool() if scheduler == "sync" else _ThreadPool(workers or _cpus())
        else:
            pool = _ClientPool(scheduler)
        try:
            statics = {p.name: pool.setup(p.stage, plan.ctx) for p in plan.stages if len(p.todo)}
            _calibrate(plan, statics, pool, finished)
            tasks = build_tasks(plan)
            if tasks:
                _stream(tasks, statics, pool, window or max(2, 2 * pool.slots), finished)
        finally:
            pool.close()
    report.seconds = time.perf_counter() - t0
    report.setup_seconds = {p.name: _SETUP_SECONDS.pop(p.name) for p in plan.stages if p.name in _SETUP_SECONDS}
    for p in plan.stages:
        emit({"event": "end", "stage": p.name, "done": done_count[p.name], "total": n})
    return report


def _stream(tasks: list[BlockTask], statics: dict[str, Any], pool: "_Pool", window: int, finished: Callable[[dict], None]) -> None:
    """Run ``tasks`` with at most ``pool.slots`` in flight, folds first, frames within ``window``."""
    frames = [t for t in tasks if not t.is_fold]  # in block order
    folds = [t for t in tasks if t.is_fold]
    fold_blocks: dict[str, list[int]] = defaultdict(list)  # fold stage -> its blocks not yet finished
    for t in folds:
        fold_blocks[t.setups[0]].append(t.block)
    complete: set[str] = set()
    running: dict[Any, BlockTask] = {}
    next_frame = 0

    def front() -> float:
        """The slowest fold's next block (infinite when no fold is left)."""
        return min((b[0] for b in fold_blocks.values() if b), default=float("inf"))

    def start(t: BlockTask) -> None:
        running[pool.submit(t.key, t.fn, *t.args, *(statics[s] for s in t.setups))] = t

    while frames[next_frame:] or folds or running:
        while len(running) < pool.slots:
            ready = next((t for t in folds if all(d in complete for d in t.deps)), None)
            if ready is not None:
                folds.remove(ready)
                start(ready)
            elif next_frame < len(frames) and frames[next_frame].block < front() + window:
                start(frames[next_frame])
                next_frame += 1
            else:
                break
        if not running:
            raise StageFailed(f"internal: no task can start ({len(folds)} fold blocks wait for {sorted({d for t in folds for d in t.deps} - complete)[:3]})")
        for fut in pool.wait_any(list(running)):
            t = running.pop(fut)
            try:
                result = pool.result(fut)
            except BaseException:
                pool.cancel(list(running))
                raise
            complete.add(t.key)
            if t.is_fold:
                fold_blocks[t.setups[0]].remove(t.block)
            finished(result)


def _cpus() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class _Pool:
    """Where block tasks run: ``submit`` returns a future, ``wait_any`` the finished ones."""

    slots: int = 1

    def setup(self, stage: Stage, ctx: Context) -> Any:
        return _setup(stage, ctx)

    def submit(self, key: str, fn: Callable, *args: Any) -> Any:
        raise NotImplementedError

    def wait_any(self, futures: list) -> list:
        raise NotImplementedError

    def result(self, fut: Any) -> Any:
        return fut.result()

    def cancel(self, futures: list) -> None:
        for f in futures:
            f.cancel()

    def close(self) -> None:
        pass


class _SyncPool(_Pool):
    """Everything in the calling thread, in order (for debugging and profiling)."""

    def submit(self, key: str, fn: Callable, *args: Any) -> Any:
        from concurrent.futures import Future

        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - re-raised by result()
            fut.set_exception(e)
        return fut

    def wait_any(self, futures: list) -> list:
        return futures


class _ThreadPool(_Pool):
    """Local threads; the stage setups run in parallel too."""

    def __init__(self, workers: int) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.slots = max(1, int(workers))
        self.executor = ThreadPoolExecutor(self.slots, thread_name_prefix="dancestream")

    def setup(self, stage: Stage, ctx: Context) -> Any:
        return self.executor.submit(_setup, stage, ctx)  # resolved before the first block

    def submit(self, key: str, fn: Callable, *args: Any) -> Any:
        from concurrent.futures import Future

        args = tuple(a.result() if isinstance(a, Future) else a for a in args)
        return self.executor.submit(fn, *args)

    def wait_any(self, futures: list) -> list:
        from concurrent.futures import FIRST_COMPLETED, wait

        return list(wait(futures, return_when=FIRST_COMPLETED).done)

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)


@dataclass(frozen=True)
class _WorkerSetup:
    """A stage's setup computed where the task runs, once per worker process and run."""

    token: str
    stage: Stage
    ctx: Context


_WORKER_STATICS: dict[str, Any] = {}
_WORKER_LOCK = threading.Lock()


def _resolve(static: Any) -> Any:
    if not isinstance(static, _WorkerSetup):
        return static
    with _WORKER_LOCK:  # the worker's other threads wait for the one setup
        if static.token not in _WORKER_STATICS:
            _WORKER_STATICS[static.token] = _setup(static.stage, static.ctx)
        return _WORKER_STATICS[static.token]


def _forget(prefix: str) -> None:
    with _WORKER_LOCK:
        for k in [k for k in _WORKER_STATICS if k.startswith(prefix)]:
            del _WORKER_STATICS[k]


class _ClientPool(_Pool):
    """A ``distributed.Client``; each worker computes the setups it needs itself.

    Blocks carry no dependency, so the scheduler spreads them over all workers (a setup held
    as a future would pin every block to the worker holding it), workers that join or restart
    mid-run take blocks too, and the setups are dropped from the workers when the run ends.
    """

    def __init__(self, client: Any) -> None:
        import uuid

        self.client = client
        self.token = uuid.uuid4().hex[:8]
        self.slots = max(1, sum(client.nthreads().values()))

    def setup(self, stage: Stage, ctx: Context) -> Any:
        return _WorkerSetup(f"{self.token}:{stage.name}", stage, ctx)

    def submit(self, key: str, fn: Callable, *args: Any) -> Any:
        # a fold block is never queued behind frames: it goes first wherever it lands
        return self.client.submit(fn, *args, key=f"{key}-{self.token}", pure=False, priority=1 if key.startswith("fold:") else 0)

    def wait_any(self, futures: list) -> list:
        from distributed import wait

        return list(wait(futures, return_when="FIRST_COMPLETED").done)

    def close(self) -> None:
        try:
            self.client.run(_forget, f"{self.token}:")
        except Exception:  # noqa: BLE001 - a lost worker has nothing left to forget
            pass


def run_graph(store: Any, graph: Graph, recompute: Iterable[str] = (), scheduler: Any = None, workers: int | None = None, progress: Progress | None = None, command: str = "") -> RunReport:
    """Plan and run ``graph`` over ``store`` under the store's writer lock."""
    from dancestream.engine.lock import store_lock

    with store_lock(st.store_path(store), command or f"run {graph.name}"):
        plan = make_plan(store, graph, recompute)
        return run_plan(plan, scheduler, workers, progress)
