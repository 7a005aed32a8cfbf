"""``dancestream bench --long``: peak memory must not grow with the take's length.

A short synthetic take is made once; longer takes replay its frames forwards and backwards
(hard links, so the motion stays continuous and the disk cost is nil). Each take is ingested
and run through the graph in a fresh process whose peak resident memory is measured.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from dancestream.engine.graph import default_graph_path

_CHILD = """
import json, resource, sys, time
from dancestream.take.ingest import ingest
from dancestream.engine.graph import load_graph
from dancestream.engine.runner import run_graph
take, store, graph = sys.argv[1:4]
t0 = time.perf_counter(); ingest(take, store); t1 = time.perf_counter()
rep = run_graph(store, load_graph(graph))
t2 = time.perf_counter()
print(json.dumps({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "ingest_s": t1 - t0, "run_s": t2 - t1,
                  "stage_ms_per_frame": {k: 1000 * v / max(rep.stage_frames.get(k, 1), 1) for k, v in rep.stage_seconds.items()}}))
"""


def replay_take(base: Path, out: Path, frames: int) -> Path:
    """A take of ``frames`` frames replaying ``base``'s frames back and forth (hard links)."""
    out.mkdir(parents=True, exist_ok=True)
    for f in ("intri.yml", "extri.yml"):
        shutil.copy(base / f, out / f)
    shutil.copytree(base / "background", out / "background", dirs_exist_ok=True)
    if (base / "init").exists():
        shutil.copytree(base / "init", out / "init", dirs_exist_ok=True)
    for cam_dir in sorted((base / "images").iterdir()):
        src = sorted(cam_dir.iterdir())
        n = len(src)
        period = max(2 * n - 2, 1)
        dst = out / "images" / cam_dir.name
        dst.mkdir(parents=True, exist_ok=True)
        for i in range(frames):
            k = i % period
            k = k if k < n else period - k
            target = dst / f"{i:06d}{src[k].suffix}"
            if not target.exists():
                os.link(src[k], target)
    return out


def _graph_with_voxel(path: Path, voxel: float, out: Path) -> Path:
    text = path.read_text()
    lines = [f"voxel = {voxel}" if line.strip().startswith("voxel") else line for line in text.splitlines()]
    out.write_text("\n".join(lines) + "\n")
    return out


def run_long(
    frames_long: int = 2000,
    frames_short: int = 200,
    cameras: int = 4,
    size: tuple[int, int] = (160, 120),
    voxel: float = 0.02,
    graph: Path | None = None,
    workdir: Path | None = None,
    echo: Callable[[str], None] = print,
) -> dict:
    """Measure peak memory and time of a long and a short take through the same graph."""
    from dancestream.grid import Grid
    from dancestream.synth import make_take

    tmp = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="dancestream-bench-long-"))
    tmp.mkdir(parents=True, exist_ok=True)
    base = tmp / "base-take"
    if not (base / "intri.yml").exists():
        echo(f"synthesising a {frames_short}-frame base take ({cameras} cameras, {size[0]}x{size[1]}) ...")
        make_take(base, frames=frames_short, cameras=cameras, seed=5, width=size[0], height=size[1], heldout=0, grid=Grid(voxel=voxel))
    gpath = _graph_with_voxel(Path(graph) if graph else default_graph_path(), voxel, tmp / "graph.toml")
    result: dict = {"cameras": cameras, "image_size": list(size), "voxel_m": voxel}
    for n in (frames_short, frames_long):
        take = replay_take(base, tmp / f"take-{n}", n)
        store = tmp / f"store-{n}.zarr"
        shutil.rmtree(store, ignore_errors=True)
        echo(f"running {n} frames in a fresh process ...")
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", _CHILD, str(take), str(store), str(gpath)], capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"bench --long child failed on {n} frames: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["wall_s"] = time.perf_counter() - t0
        result[str(n)] = r
        shutil.rmtree(store, ignore_errors=True)
    short, long_ = result[str(frames_short)], result[str(frames_long)]
    result["peak_ratio_long_vs_short"] = long_["peak_rss_mb"] / short["peak_rss_mb"]
    echo(
        f"peak memory: {frames_short} frames {short['peak_rss_mb']:.0f} MB, {frames_long} frames {long_['peak_rss_mb']:.0f} MB "
        f"(ratio {result['peak_ratio_long_vs_short']:.3f}; target <= 1.10)"
    )
    echo(f"run time per frame: {1000 * short['run_s'] / frames_short:.1f} ms ({frames_short}), {1000 * long_['run_s'] / frames_long:.1f} ms ({frames_long})")
    if not workdir:
        shutil.rmtree(tmp, ignore_errors=True)
    return result
