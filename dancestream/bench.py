"""``dancestream bench``: speed and memory of the per-frame stages against plain references.

Every measurement runs in a fresh Python subprocess with numpy/BLAS/OpenCV pinned to one thread
(``OMP_NUM_THREADS=1`` etc. and ``cv2.setNumThreads(1)``), so the figures are one-core figures
(wall clock, and the process's CPU time, which other processes on a shared machine disturb less)
and the peak memory of one stage is not polluted by another: peak memory is the subprocess's
``VmHWM`` (the kernel's peak resident set, as ``getrusage(ru_maxrss)``), reported with the
baseline (interpreter, libraries and the frame's inputs loaded) so the stage's own share is the
difference.

The inputs (images, silhouettes, hull) are prepared once in a temporary ``.npz`` that every
worker loads. Sections are plain functions in :data:`SECTIONS` (``name -> f(BenchContext) ->
dict``); add one there to extend the bench.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

ONE_THREAD = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")}


@dataclass
class BenchContext:
    """What sections get: the take, the prepared inputs and the number of frames."""

    take: Path
    inputs: Path  # .npz with images, background, masks, occupancy
    frames: int
    ref_frames: int
    echo: Callable[[str], None]
    grid: dict | None = None  # Grid.to_dict(); None = the default 200^3 grid

    def args(self, **kw: Any) -> dict:
        return {"take": str(self.take), "inputs": str(self.inputs), "grid": self.grid, **kw}


# --------------------------------------------------------------------------- worker side


def _peak_mb() -> float:
    """Peak resident set of this process (MB), from /proc (VmHWM) or getrusage."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover - non-Linux
        pass
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0


def _context(take: Path, background: np.ndarray, n_frames: int, grid: dict | None = None):
    from dancestream.engine.stage import Context
    from dancestream.grid import Grid
    from dancestream.take.layout import open_take

    t = open_take(take)
    return Context(t.cameras, Grid.from_dict(grid or {}), background, n_frames, t.fps, t.joints_t0)


def _stage_calls(stage: str, impl: str, ctx, data) -> tuple[Callable[[], Any], Callable[[int], Any]]:
    """``(setup, run_frame)`` of one stage implementation."""
    from dancestream.engine.stage import calibrate_in_memory
    from dancestream.stages.reference import plain_colour, plain_hull, plain_silhouettes
    from dancestream.stages.colour import ClosestToMeanColour
    from dancestream.stages.hull import CarveHull
    from dancestream.stages.silhouette import ChromaSilhouette

    imgs, masks, occ = data["images"], data["masks"], data["occupancy"]
    if impl == "fast":
        st = {"silhouette": ChromaSilhouette, "hull": CarveHull, "colour": ClosestToMeanColour}[stage]()
        holder: dict[str, Any] = {}

        def inputs_of(f):
            inputs = {"frames/image": imgs[f], "silhouettes/mask": masks[f], "hull/occupancy": occ[f]}
            return {k: inputs[k] for k in st.inputs}

        def setup():  # (with the per-take calibration, as the engine does before the frames)
            holder["s"] = calibrate_in_memory(st, st.setup(ctx), ctx, inputs_of)

        def run(f):
            return st.compute(holder["s"], inputs_of(f))

        return setup, run
    if stage == "silhouette":
        return (lambda: None), (lambda f: plain_silhouettes(imgs[f], ctx.background))
    if stage == "hull":
        return (lambda: None), (lambda f: plain_hull(masks[f], ctx.cameras, ctx.grid))
    return (lambda: None), (lambda f: plain_colour(imgs[f], masks[f], occ[f], ctx.cameras, ctx.grid))


def worker_stage(args: dict) -> dict:
    """Time one stage implementation over frames, in this (fresh) process."""
    import cv2

    cv2.setNumThreads(1)
    data = dict(np.load(args["inputs"]))
    ctx = _context(Path(args["take"]), data["background"], len(data["images"]), args.get("grid"))
    setup, run = _stage_calls(args["stage"], args["impl"], ctx, data)
    base = _peak_mb()
    t0 = time.perf_counter()
    setup()
    t_setup = time.perf_counter() - t0
    times, cpu = [], []
    n = int(args["frames"])
    for i in range(n):
        f = i % len(data["images"])
        t0, c0 = time.perf_counter(), time.process_time()
        run(f)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"setup_s": t_setup, "ms_per_frame": [1e3 * t for t in times], "median_ms": 1e3 * float(np.median(times)),
            "cpu_ms_per_frame": [1e3 * t for t in cpu], "median_cpu_ms": 1e3 * float(np.median(cpu)),
            "baseline_mb": base, "peak_mb": _peak_mb()}


_W: dict[str, Any] = {}


def _pool_init(take: str, inputs: str, grid: dict | None) -> None:
    import cv2

    from dancestream.engine.stage import calibrate_in_memory
    from dancestream.stages.colour import ClosestToMeanColour
    from dancestream.stages.hull import CarveHull
    from dancestream.stages.silhouette import ChromaSilhouette

    cv2.setNumThreads(1)
    data = dict(np.load(inputs))
    ctx = _context(Path(take), data["background"], len(data["images"]), grid)
    stages = [ChromaSilhouette(), CarveHull(), ClosestToMeanColour()]
    inputs = {"frames/image": data["images"], "silhouettes/mask": data["masks"], "hull/occupancy": data["occupancy"]}
    statics = [calibrate_in_memory(s, s.setup(ctx), ctx, lambda f, s=s: {k: inputs[k][f] for k in s.inputs}) for s in stages]
    _W.update(images=data["images"], stages=stages, statics=statics)


def _pool_frame(f: int) -> int:
    """All per-frame stages on one frame (silhouette -> hull -> colour)."""
    img = _W["images"][f % len(_W["images"])]
    vals: dict[str, Any] = {"frames/image": img}
    for st, static in zip(_W["stages"], _W["statics"]):
        vals.update(st.compute(static, {k: vals[k] for k in st.inputs}))
    return f


def _pool_ready(_: int) -> bool:
    return bool(_W)


def worker_scaling(args: dict) -> dict:
    """Throughput of the per-frame stages with 1 and 2 worker processes (set-up excluded).

    Both pools stay up and are timed in turn over ``rounds`` rounds (1, 2, 1, 2, ...), so that a
    change of the machine's load hits both alike; the rates and the speed-up are medians (the
    speed-up of each round's pair)."""
    import multiprocessing as mp

    n, rounds = int(args["frames"]), int(args.get("rounds", 5))
    ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    init = (args["take"], args["inputs"], args.get("grid"))
    rates: dict[int, list[float]] = {1: [], 2: []}
    with ctx.Pool(1, initializer=_pool_init, initargs=init) as one, ctx.Pool(2, initializer=_pool_init, initargs=init) as two:
        pools = {1: one, 2: two}
        for procs, pool in pools.items():
            pool.map(_pool_ready, range(procs * 4), chunksize=1)  # wait for every set-up
            pool.map(_pool_frame, range(procs), chunksize=1)  # warm-up
        for _ in range(rounds):
            for procs, pool in pools.items():  # (the idle pool's processes sleep in their queue)
                t0 = time.perf_counter()
                pool.map(_pool_frame, range(n), chunksize=1)
                rates[procs].append(n / (time.perf_counter() - t0))
    out: dict[str, Any] = {f"{p}_proc_frames_per_s": float(np.median(r)) for p, r in rates.items()}
    out["round_speedups"] = [b / a for a, b in zip(rates[1], rates[2])]
    out["speedup_2_vs_1"] = float(np.median(out["round_speedups"]))  # (each round's pair: the same load)
    out["frames"], out["rounds"] = n, rounds
    out["method"] = f"2 worker processes vs 1 (multiprocessing), each pinned to one thread; median of {rounds} interleaved rounds"
    return out


WORKERS = {"stage": worker_stage, "scaling": worker_scaling}


def _spawn(kind: str, args: dict) -> dict:
    """Run a worker in a fresh one-thread subprocess and return its JSON answer."""
    env = {**os.environ, **ONE_THREAD}
    cmd = [sys.executable, "-m", "dancestream.bench", kind, json.dumps(args)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"bench worker {kind} {args.get('stage', '')} {args.get('impl', '')} failed: {last}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- sections


def _stage_section(stage: str) -> Callable[[BenchContext], dict]:
    def section(bc: BenchContext) -> dict:
        fast = _spawn("stage", bc.args(stage=stage, impl="fast", frames=bc.frames))
        plain = _spawn("stage", bc.args(stage=stage, impl="plain", frames=bc.ref_frames))
        res = {
            "median_ms": fast["median_ms"], "plain_median_ms": plain["median_ms"],
            "speedup": plain["median_ms"] / max(fast["median_ms"], 1e-9),
            "median_cpu_ms": fast["median_cpu_ms"], "plain_median_cpu_ms": plain["median_cpu_ms"],
            "cpu_speedup": plain["median_cpu_ms"] / max(fast["median_cpu_ms"], 1e-9),
            "setup_s": fast["setup_s"],
            "peak_mb": fast["peak_mb"], "baseline_mb": fast["baseline_mb"],
            "plain_peak_mb": plain["peak_mb"], "plain_baseline_mb": plain["baseline_mb"],
            "frames": bc.frames, "plain_frames": bc.ref_frames,
        }
        bc.echo(f"{stage:<11} {res['median_ms']:9.2f} ms/frame (plain {res['plain_median_ms']:9.1f}, x{res['speedup']:.0f})"
                f"  CPU {res['median_cpu_ms']:.2f} ms (plain {res['plain_median_cpu_ms']:.1f}, x{res['cpu_speedup']:.0f})"
                f"  set-up {res['setup_s']:5.2f} s  peak {res['peak_mb']:6.0f} MB (baseline {res['baseline_mb']:.0f},"
                f" plain {res['plain_peak_mb']:.0f})")
        return res

    return section


def _scaling_section(bc: BenchContext) -> dict:
    res = _spawn("scaling", bc.args(frames=max(4 * bc.frames, 8)))
    spread = ", ".join(f"{x:.2f}" for x in res["round_speedups"])
    bc.echo(f"scaling     1 proc {res['1_proc_frames_per_s']:.1f} frames/s, 2 procs {res['2_proc_frames_per_s']:.1f}"
            f" frames/s: x{res['speedup_2_vs_1']:.2f} (rounds {spread}; {res['method']})")
    return res


#: name -> section; each returns a JSON-able dict
SECTIONS: dict[str, Callable[[BenchContext], dict]] = {
    "silhouette": _stage_section("silhouette"),
    "hull": _stage_section("hull"),
    "colour": _stage_section("colour"),
    "scaling": _scaling_section,
}


def prepare_inputs(take: Path, frames: int, out: Path, grid: dict | None = None) -> Path:
    """Read ``frames`` frames of a take and compute their silhouettes and hulls into ``out`` (npz)."""
    import cv2

    from dancestream.grid import Grid
    from dancestream.stages.hull import carve
    from dancestream.stages.hull_lut import build_lut
    from dancestream.stages.silhouette import ChromaSilhouette
    from dancestream.take.layout import open_take, read_background

    cv2.setNumThreads(1)
    t = open_take(take)
    n = min(frames, t.n_frames)
    streams = [t.frames(c.name) for c in t.cameras]
    images = np.stack([np.stack([next(s) for s in streams]) for _ in range(n)])
    background = read_background(t)
    from dancestream.engine.stage import Context

    g = Grid.from_dict(grid or {})
    ctx = Context(t.cameras, g, background, n, t.fps)
    sil = ChromaSilhouette()
    st = sil.setup(ctx)
    masks = np.stack([sil.compute(st, {"frames/image": im})["silhouettes/mask"] for im in images])
    lut = build_lut(t.cameras, g)
    occ = np.stack([carve(m, lut) for m in masks])
    np.savez(out, images=images, background=background, masks=masks, occupancy=occ)
    return out


def run_bench(take: Path | None, frames: int, json_path: Path | None, echo=print,
              sections: list[str] | None = None, ref_frames: int | None = None, grid=None) -> dict:
    """Run the bench sections and return (and optionally write) the figures.

    Parameters
    ----------
    take : Path or None
        Take folder; None synthesises the default take (8 cameras, 320x240, seed 0) in a
        temporary folder.
    frames : int
        Frames timed per stage (the plain references use ``ref_frames``, default ``min(frames, 2)``).
    json_path : Path or None
        Where to write the JSON.
    sections : list of str, optional
        Names from :data:`SECTIONS` (default: all).
    ref_frames : int, optional
        Frames timed for the plain references.
    grid : Grid, optional
        Voxel grid (default: 200^3 at 1 cm).
    """
    gd = None if grid is None else grid.to_dict()
    frames = max(int(frames), 1)
    ref_frames = max(1, min(frames, 2) if ref_frames is None else int(ref_frames))
    unknown = set(sections or []) - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown bench section(s) {sorted(unknown)}; known: {sorted(SECTIONS)}")
    with tempfile.TemporaryDirectory(prefix="dancestream-bench-") as tmp:
        tmp = Path(tmp)
        if take is None:
            from dancestream.synth import make_take

            echo(f"synthesising a {frames}-frame take (8 cameras, 320x240) ...")
            take = make_take(tmp / "take", frames=frames, cameras=8, seed=0, heldout=0)
        take = Path(take)
        echo(f"preparing inputs from {take} ...")
        inputs = prepare_inputs(take, frames, tmp / "inputs.npz", gd)
        bc = BenchContext(take, inputs, frames, ref_frames, echo, gd)
        result: dict[str, Any] = {"take": str(take), "frames": frames, "python": sys.version.split()[0],
                                  "grid": gd or {"lo": [-1.0, -1.0, 0.0], "hi": [1.0, 1.0, 2.0], "voxel": 0.01},
                                  "threads": "numpy/BLAS/OpenCV pinned to 1 thread per process",
                                  "memory": "peak resident set (VmHWM = ru_maxrss) of a fresh subprocess per measurement"}
        load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        for name in sections or list(SECTIONS):
            result[name] = SECTIONS[name](bc)
        setups = [result[k]["setup_s"] for k in ("silhouette", "hull", "colour") if k in result]
        if setups:
            result["setup_total_s"] = float(sum(setups))
            echo(f"set-up per take (all per-frame stages): {result['setup_total_s']:.2f} s")
        if load0 is not None:
            result["load_average"] = [load0, os.getloadavg()[0]]
            echo(f"machine load average {load0:.2f} -> {os.getloadavg()[0]:.2f} (other processes share the cores)")
    if json_path is not None:
        Path(json_path).write_text(json.dumps(result, indent=1))
        echo(f"wrote {json_path}")
    return result


if __name__ == "__main__":  # worker entry: python -m dancestream.bench <kind> <json>
    print(json.dumps(WORKERS[sys.argv[1]](json.loads(sys.argv[2]))))
