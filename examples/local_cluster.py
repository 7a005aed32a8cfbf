"""Run the pipeline on a dask.distributed LocalCluster and read the result back.

    python examples/local_cluster.py TAKE STORE [--workers 2] [--graph graphs/paper.toml] [--voxel 0.03]

Per-frame stages run in parallel over blocks of frames on the workers; the tracking fold (if
the graph has one) runs block after block. Any scheduler works the same way: pass a
``distributed.Client`` as ``scheduler=`` (``dancestream run STORE --scheduler tcp://...`` from
the command line).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import dask
from distributed import Client, LocalCluster

import dancestream
from dancestream.engine.graph import load_graph
from dancestream.engine.runner import run_graph
from dancestream.grid import Grid
from dancestream.take.ingest import ingest


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("take")
    ap.add_argument("store")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--graph", default=None, help="graph file (default: graphs/paper.toml)")
    ap.add_argument("--voxel", type=float, default=None, help="override the graph's voxel size (m)")
    args = ap.parse_args(argv)

    graph = load_graph(args.graph)
    if args.voxel:
        graph = dataclasses.replace(graph, grid=Grid(graph.grid.lo, graph.grid.hi, args.voxel))
    ingest(args.take, args.store)

    # distributed's profiler keeps a profile per second in every worker (tens of MB per run)
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster, Client(cluster) as client:
        events = []
        t0 = time.perf_counter()
        report = run_graph(args.store, graph, scheduler=client, progress=events.append)
        print(f"{report.stage_frames} in {time.perf_counter() - t0:.1f} s on {args.workers} workers "
              f"({len(events)} progress events)")

    tree = dancestream.open(args.store)
    for g in ("silhouettes", "hull", "colour", "labels", "pose"):
        if g in tree.children:
            print(f"{g:12s} done {int(tree.dance.done(g).sum())}/{len(tree.dance.frames)} frames")


if __name__ == "__main__":
    main()
